# yaml-language-server: $schema=../../schema/task.schema.json
#
# Candy packing (tasks/candy.yaml), ending at a pose of its own: after the last stage the robot
# goes to a rest pose with both grippers closed instead of going home (`end: {pose: ...}`).
version: 1
task: candy-end-pose
description: Pack gummies, two Kinder bars, two Snickers bars and a lollipop, in that order.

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

end:
  pose: [0.0, -1.2, 1.4, 0.0, -0.2, 0.0, 0.0,
         0.0, -1.2, 1.4, 0.0, -0.2, 0.0, 0.0]

subtasks:
  - id: gummies
    prompt: Pick up the gummies
    arm: left
  - id: kinder
    prompt: Pick up the kinder
    arm: left
    repeat: 2
  - id: snickers
    prompt: Pick up the snickers
    arm: right
    repeat: 2
  - id: lollipop
    prompt: Pick up the lollipop
    arm: right
