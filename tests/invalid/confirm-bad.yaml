# yaml-language-server: $schema=../../schema/task.schema.json
task: demo
defaults:
  confirm: human
  confirm_timeout_s: -5
robot:
  dof: 2
  arms:
    left: {joints: [0, 1], gripper: 1, limits: [[-3, 3], [0, 1]]}
  home: [0, 0.5]
subtasks:
  - id: reach
    prompt: Reach the block
    arm: left
    if_no_operator: wait
    next:
      - {goto: end, confirm: operator, if_no_operator: procede}
