# yaml-language-server: $schema=../../schema/task.schema.json
task: demo
robot:
  dof: 4
  arms:
    left: {joints: [0, 1], gripper: 1, limits: [[-3, 3], [0, 1]]}
    right: {joints: [2, 3], gripper: 3, limits: [[-3, 3], [0, 1]]}
  home: [0, 0.5, 0, 0.5]
subtasks:
  - id: bowl
    prompt: Fill the bowl
    arm: left
    next:
      - when: {output: full, above: 0.5}
        goto: sael
      - when: {outcome: timeout}
        goto: bowl
  - group: sweets
    order: any
    subtasks:
      - id: gummies
        prompt: Pick up the gummies
        arm: left
        next:
          - goto: bowl
            max: 1
      - id: lollipop
        prompt: Pick up the lollipop
        arm: right
