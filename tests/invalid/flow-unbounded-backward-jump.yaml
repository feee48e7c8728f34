# yaml-language-server: $schema=../../schema/task.schema.json
task: demo
robot:
  dof: 4
  arms:
    left: {joints: [0, 1], gripper: 1, limits: [[-3, 3], [0, 1]]}
    right: {joints: [2, 3], gripper: 3, limits: [[-3, 3], [0, 1]]}
  home: [0, 0.5, 0, 0.5]
subtasks:
  - id: meatball
    prompt: Pick up the meatball
    arm: right
  - id: check
    prompt: Check the meatball is in the bowl
    arm: both
    outputs: [missing]
    next:
      - when: {output: missing, above: 0.5}
        goto: meatball
