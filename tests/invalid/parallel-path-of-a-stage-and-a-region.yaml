# yaml-language-server: $schema=../../schema/task.schema.json
task: demo
robot:
  dof: 4
  arms:
    left: {joints: [0, 1], gripper: 1, limits: [[-3, 3], [0, 1]]}
    right: {joints: [2, 3], gripper: 3, limits: [[-3, 3], [0, 1]]}
  home: [0, 0.5, 0, 0.5]
# A stage and a region beside it with the same id.
subtasks:
  - id: pack
    prompt: Pick up the box
    arm: left
  - parallel:
      id: pack
      join: all
      branches:
        - - id: spinach
            prompt: Pick up the spinach
            arm: left
        - - id: sauce
            prompt: Pick up the sauce
            arm: right
