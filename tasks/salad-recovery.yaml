# yaml-language-server: $schema=../schema/task.schema.json
#
# Salad packing with recovery: a right-arm item that slips from the gripper is picked up again
# (Nav2-style recovery, up to twice per item), and a check before closing the lid goes back
# once over the right-arm items when one is missing.
version: 1
task: salad-recovery
description: The salad, with a recovery for each right-arm item and a final check that loops back once when an item is missing.

defaults:
  threshold: 0.2          # τ of the paper: complete when p < 0.2
  debounce: 1
  timeout_s: 60
  actions_per_chunk: 25
  on_timeout: abort
  on_failure: abort

robot:
  name: aloha
  dof: 14
  arms:
    # ALOHA action layout: left arm 0-6, right arm 7-13; the gripper is the 7th value of each.
    left:
      joints: [0, 1, 2, 3, 4, 5, 6]
      gripper: 6
      limits: &vx300s
        - [-3.14, 3.14]
        - [-1.85, 1.26]
        - [-1.76, 1.61]
        - [-3.14, 3.14]
        - [-1.87, 2.23]
        - [-3.14, 3.14]
        - [0.0, 1.0]
    right:
      joints: [7, 8, 9, 10, 11, 12, 13]
      gripper: 13
      limits: *vx300s
  home: [0.0, -0.96, 1.16, 0.0, -0.3, 0.0, 0.5,
         0.0, -0.96, 1.16, 0.0, -0.3, 0.0, 0.5]

subtasks:
  - id: spinach
    prompt: Pick up the spinach
    arm: left
  - id: coleslaw
    prompt: Pick up the coleslaw
    arm: left
  - group: right_items
    defaults:             # an item still failing after its recoveries is left for the check
      on_failure: skip
      on_timeout: skip
    subtasks:
      - id: meatball
        prompt: Pick up the meatball
        arm: right
        recover:
          on: [failure, timeout]
          retries: 2
          with:
            - id: regrasp
              prompt: Pick the dropped meatball up from the table
              arm: right
      - id: chicken
        prompt: Pick up the chicken
        arm: right
        recover:
          on: [failure, timeout]
          retries: 2
          with:
            - id: regrasp
              prompt: Pick the dropped chicken up from the table
              arm: right
      - id: tomato
        prompt: Pick up the tomato
        arm: right
        recover:
          on: [failure, timeout]
          retries: 2
          with:
            - id: regrasp
              prompt: Pick the dropped tomato up from the table
              arm: right
      - id: sauce
        prompt: Pick up the sauce cup
        arm: right
        recover:
          on: [failure, timeout]
          retries: 2
          with:
            - id: regrasp
              prompt: Pick the dropped sauce cup up from the table
              arm: right
  - id: check
    prompt: Check that every item is in the container
    arm: both
    outputs: [missing]    # the VLA's (or the head's) estimate that an item is not in place
    next:
      - when: {output: missing, above: 0.5}
        goto: right_items
        max: 1
  - id: container
    prompt: Close the container
    arm: both
    timeout_s: 90         # closing the lid takes both arms and longer
