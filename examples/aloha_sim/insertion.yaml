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
  # What the driver reports (scene.py, STATE_NAMES): each gripper's pose and opening as
  # measured, in the action space's quantities, then gym-aloha's `agent_pos` (per arm six joint
  # angles and the gripper's opening). The measured opening of a gripper closed on a part stops
  # short of 0, so the step limit measures from the commands seqrun sent.
  state: [left_x, left_y, left_z, left_qw, left_qx, left_qy, left_qz, left_opening,
          right_x, right_y, right_z, right_qw, right_qx, right_qy, right_qz, right_opening,
          left_waist, left_shoulder, left_elbow, left_forearm_roll, left_wrist_angle,
          left_wrist_rotate, left_gripper,
          right_waist, right_shoulder, right_elbow, right_forearm_roll, right_wrist_angle,
          right_wrist_rotate, right_gripper]
  step_from: command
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

# After the insertion the robot stays where it is, both grippers holding the assembly: homing
# would pull the arms apart and the peg out of the socket.
end: stay

subtasks:
  - parallel:
      id: grasp
      join: all           # the insertion needs both parts in hand
      on_failure: halt
      branches:
        - - id: socket
            prompt: Pick up the socket with the left arm
            arm: left
            # The expert's grasp takes about 5 s of simulated time, and up to 12.5 s on the
            # tuning seeds when it hesitates and grasps again; the detector says done up to
            # 3.4 s after the goal first stands. At 15 s such a grasp timed out with the part in hand
            # (seeds 34 and 41, timing stream 2), and the retry's way home left the part
            # hanging otherwise in the gripper for the insertion.
            timeout_s: 20
            on_timeout: {retry: 2}
        - - id: peg
            prompt: Pick up the peg with the right arm
            arm: right
            timeout_s: 20
            on_timeout: {retry: 2}
  - id: insert
    prompt: Insert the peg into the socket
    arm: both
    # The expert corrects the peg's path from the scene at every inference: 10 a second.
    actions_per_chunk: 5
    # The threshold, 0.25: chosen for the insertion's detector (fitted with shifted images,
    # whose `p` once done lies about 0.1-0.5) on the tuning seeds 30-49 over timing streams 2,
    # 8 and 9, from 0.2, 0.25 and 0.3. Of the 60 runs, 59 succeed at 0.25, none early but
    # seed 48 on stream 2 (early at each threshold); 58 at 0.2, which misses an insertion whose
    # `p` hovered at 0.21-0.31 (seed 34, stream 8); 58 at 0.3 (measured with the grasps' earlier
    # 15 s timeouts), which leaves one more early.
    threshold: 0.25
    timeout_s: 20       # the expert's insertion takes about 10 s of simulated time
    on_timeout: {retry: 1}
