# yaml-language-server: $schema=../../schema/task.schema.json
#
# gym-aloha's transfer-cube task as seqrun stages, on its MuJoCo ALOHA with end-effector
# control (examples/aloha_sim/driver.py): the right arm picks the cube up, then hands it to the
# left arm. The action space is the scene's: per arm the gripper's target position (metres),
# orientation (a unit quaternion w, x, y, z) and opening (0 closed, 1 open).
version: 1
task: aloha-transfer-cube
description: Pick the cube up with the right arm and hand it over to the left arm (gym-aloha, MuJoCo).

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
  # Between the stages: the left gripper where the scene starts it, the right one at the
  # meeting point, tilted down, closed (so a cube it holds stays held, ready to hand over).
  home: [-0.31718881, 0.5, 0.29525084, 1.0, 0.0, 0.0, 0.0, 0.0,
         0.0, 0.5, 0.25, 0.8660254, 0.0, -0.5, 0.0, 0.0]

# After the handover the robot stays where it is, the left gripper holding the cube: homing
# would bring the right gripper, closing, back to the meeting point, where the cube is.
end: stay

subtasks:
  - id: pick
    prompt: Pick up the cube with the right arm
    arm: right
    timeout_s: 20       # the expert's pick takes 6 s of simulated time
    on_timeout: {retry: 2}
  - id: handover
    prompt: Hand the cube to the left arm
    arm: both
    timeout_s: 20       # the expert's handover takes 5 to 9 s
    # A cube knocked out of the right gripper is picked up again from the table (a recovery),
    # then handed over again.
    recover:
      on: [timeout]
      retries: 1
      with:
        - id: repick
          prompt: Pick up the cube with the right arm
          arm: right
          timeout_s: 20
