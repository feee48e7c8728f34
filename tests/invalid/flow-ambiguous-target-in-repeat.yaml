# yaml-language-server: $schema=../../schema/task.schema.json
task: demo
robot:
  dof: 4
  arms:
    left: {joints: [0, 1], gripper: 1, limits: [[-3, 3], [0, 1]]}
    right: {joints: [2, 3], gripper: 3, limits: [[-3, 3], [0, 1]]}
  home: [0, 0.5, 0, 0.5]
subtasks:
  - group: dish
    repeat: 2
    subtasks:
      - id: spinach
        prompt: Pick up the spinach
        arm: left
      - id: tomato
        prompt: Pick up the tomato
        arm: right
  - id: check
    prompt: Check both dishes
    arm: both
    outputs: [missing]
    next:
      - when: {output: missing, above: 0.5}
        goto: dish/spinach
        max: 1
