# yaml-language-server: $schema=../schema/task.schema.json
#
# Candy packing with both arms at once: the left arm packs the gummies and two Kinder bars
# while the right arm packs two Snickers bars and the lollipop. Each branch keeps its own
# order; the robot gets one command per control step, each arm's dimensions from its branch.
# Branches are named after their arms: `left`, `right`.
version: 1
task: candy-dual
description: Pack the sweets of candy.yaml with both arms at the same time, each arm in order.

defaults:
  threshold: 0.2          # τ of the paper: complete when p < 0.2
  debounce: 1             # a single low p is enough
  timeout_s: 60
  actions_per_chunk: 25   # of openpi's 50-step ALOHA chunks
  on_timeout: abort
  on_failure: abort

robot:
  name: aloha
  dof: 14
  arms:
    # ALOHA action layout: left arm 0-6, right arm 7-13; the gripper is the 7th value of each.
    # Joint order: waist, shoulder, elbow, forearm roll, wrist angle, wrist rotate, gripper.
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
  - parallel:
      id: pack
      join: all            # the region is done when both arms are
      on_failure: halt     # a branch that fails halts the other (its arm stops and goes home)
      branches:
        - - id: gummies
            prompt: Pick up the gummies
            arm: left
          - id: kinder
            prompt: Pick up the kinder
            arm: left
            repeat: 2
        - - id: snickers
            prompt: Pick up the snickers
            arm: right
            repeat: 2
          - id: lollipop
            prompt: Pick up the lollipop
            arm: right
