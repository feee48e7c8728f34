# yaml-language-server: $schema=../../schema/task.schema.json
# The stage inside the recovery of an item of its own recovery: refused as one level up is.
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
    recover:
      with:
        - id: regrasp
          prompt: Pick the meatball up from the table
          arm: right
          recover:
            with:
              - id: meatball
                prompt: Pick up the meatball
                arm: right
