# yaml-language-server: $schema=../../schema/task.schema.json
#
# gym-aloha's insertion task as seqrun stages, on its MuJoCo ALOHA with end-effector control
# (examples/aloha_sim/driver.py --task insertion): both arms at once pick up their part — the
# socket on the left, the peg on the right — then together they put the peg into the socket.
# The action space is the scene's, as in transfer.yaml: per arm the gripper's target position
# (metres), orientation (a unit quaternion w, x, y, z) and opening (0 closed, 1 open).
version: 1
task: aloha-insertion
description: Pick up the socket with the left arm and the peg with the right, then insert the peg (gym-aloha, MuJoCo).

defaults:
  threshold: 0.2
  timeout_s: 60
  actions_per_chunk: 25

robot:
  name: aloha-sim-ee
  dof: 16
  max_step: 0.05        # metres (or quaternion units) per 20 ms step
  arms:
    left:
      joints: [0, 1, 2, 3, 4, 5, 6, 7]
      gripper: 7
      limits: &ee
        - [-0.5, 0.5]   # x
        - [0.2, 0.8]    # y
        - [0.0, 0.6]    # z
        - [-1.0, 1.0]   # qw
        - [-1.0, 1.0]   # qx
        - [-1.0, 1.0]   # qy
        - [-1.0, 1.0]   # qz
        - [0.0, 1.0]    # gripper
    right:
      joints: [8, 9, 10, 11, 12, 13, 14, 15]
      gripper: 15
      limits: *ee
  # Between the stages: each gripper tilted down and closed on either side of the meeting
  # point, 17 cm from it (so a part it holds stays held, clear of the other, ready for the
  # insertion).
  home: [-0.17, 0.5, 0.15, 0.8660254, 0.0, 0.5, 0.0, 0.0,
         0.17, 0.5, 0.15715, 0.8660254, 0.0, -0.5, 0.0, 0.0]

subtasks:
  - parallel:
      id: grasp
      join: all           # the insertion needs both parts in hand
      on_failure: halt
      branches:
        - - id: socket
            prompt: Pick up the socket with the left arm
            arm: left
            timeout_s: 15    # the expert's grasp takes 4 s of simulated time
            on_timeout: {retry: 2}
        - - id: peg
            prompt: Pick up the peg with the right arm
            arm: right
            timeout_s: 15
            on_timeout: {retry: 2}
  - id: insert
    prompt: Insert the peg into the socket
    arm: both
    # The expert corrects the peg's path from the scene at every inference: 10 a second.
    actions_per_chunk: 5
    timeout_s: 20       # the expert's insertion takes 5 s of simulated time
    on_timeout: {retry: 1}
