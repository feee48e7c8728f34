# yaml-language-server: $schema=../schema/task.schema.json
#
# Three salads: the salad packing task as a group, repeated three times (`dish#1`, `dish#2`,
# `dish#3`), each dish filled in order and closed with both arms.
version: 1
task: three-salads
description: Pack three salads, one after the other.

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
  - group: dish
    repeat: 3
    subtasks:
      - id: spinach
        prompt: Pick up the spinach
        arm: left
      - id: coleslaw
        prompt: Pick up the coleslaw
        arm: left
      - id: meatball
        prompt: Pick up the meatball
        arm: right
      - id: chicken
        prompt: Pick up the chicken
        arm: right
      - id: tomato
        prompt: Pick up the tomato
        arm: right
      - id: sauce
        prompt: Pick up the sauce cup
        arm: right
      - id: container
        prompt: Close the container
        arm: both
        timeout_s: 90     # closing the lid takes both arms and longer
