# yaml-language-server: $schema=../../schema/task.schema.json
#
# Two arms at once between two stages of both arms: the region's join and failure handling
# are filled in by the tests (JOIN, ON_FAILURE, TIMEOUT); stalls come from the simulator.
task: dual
defaults:
  threshold: 0.2
  timeout_s: 12
  actions_per_chunk: 25
robot:
  dof: 4
  arms:
    left: {joints: [0, 1], gripper: 1, limits: [[-3, 3], [0, 1]]}
    right: {joints: [2, 3], gripper: 3, limits: [[-3, 3], [0, 1]]}
  home: [0, 0.5, 0, 0.5]
subtasks:
  - id: look
    prompt: Look at the table
    arm: both
  - parallel:
      id: pack
      join: JOIN
      on_failure: ON_FAILURE
      branches:
        - - id: reach
            prompt: Reach the block
            arm: left
          - id: lift
            prompt: Lift the block
            arm: left
          - id: place
            prompt: Place the block
            arm: left
        - - id: grasp
            prompt: Grasp the cup
            arm: right
            repeat: 2
            timeout_s: TIMEOUT
  - id: close
    prompt: Close the box
    arm: both
