# yaml-language-server: $schema=../../schema/task.schema.json
task: demo
robot:
  dof: 4
  arms:
    left: {joints: [0, 1], gripper: 1, limits: [[-3, 3], [0, 1]]}
    right: {joints: [2, 3], gripper: 3, limits: [[-3, 3], [0, 1]]}
  home: [0, 0.5, 0, 0.5]
# A stage and a group beside it with the same name: `dish` would be both.
subtasks:
  - id: dish
    prompt: Pick up the dish
    arm: left
  - group: dish
    subtasks:
      - id: spinach
        prompt: Pick up the spinach
        arm: left
