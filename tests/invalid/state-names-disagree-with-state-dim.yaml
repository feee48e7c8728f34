# yaml-language-server: $schema=../../schema/task.schema.json
task: demo
robot:
  dof: 2
  arms:
    left: {joints: [0, 1], gripper: 1, limits: [[-3, 3], [0, 1]]}
  home: [0, 0.5]
  state_dim: 3
  state: [left_x, left_gripper, left_gripper_measured, left_force]
  step_from: commands
subtasks:
  - id: gummies
    prompt: Pick up the gummies
    arm: left
