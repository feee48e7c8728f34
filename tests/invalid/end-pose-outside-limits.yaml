# yaml-language-server: $schema=../../schema/task.schema.json
task: demo
robot:
  dof: 4
  arms:
    left: {joints: [0, 1], gripper: 1, limits: [[-3, 3], [0, 1]]}
    right: {joints: [2, 3], gripper: 3, limits: [[-3, 3], [0, 1]]}
  home: [0, 0.5, 0, 0.5]
end: {pose: [0, 0.5, 0, 1.5]}
subtasks:
  - id: gummies
    prompt: Pick up the gummies
    arm: left
