# yaml-language-server: $schema=../../schema/task.schema.json
task: demo
robot:
  dof: 4
  arms:
    left: {joints: [0, 1], gripper: 1, limits: [[-3, 3], [0, 1]]}
    right: {joints: [2, 3], gripper: 3, limits: [[-3, 3], [0, 1]]}
  home: [0, 0.5, 0, 0.5]
# A loop inside a recovery with no bound: the recovery might never end.
subtasks:
  - id: meatball
    prompt: Pick up the meatball
    arm: right
    recover:
      on: [failure]
      retries: 2
      with:
        - id: regrasp
          prompt: Pick the dropped meatball up from the table
          arm: right
        - id: check
          prompt: Check the meatball is in the gripper
          arm: right
          next:
            - goto: regrasp
