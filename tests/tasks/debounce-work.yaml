# yaml-language-server: $schema=../../schema/task.schema.json
#
# debounce.yaml with `hold: work`: the chunks of the replies that debounce holds are executed.
task: debounce-work
defaults:
  threshold: 0.2
  debounce: 2
  hold: work
  timeout_s: 10
  actions_per_chunk: 25
  on_failure: {retry: 3, then: skip}
robot:
  dof: 4
  arms:
    left: {joints: [0, 1], gripper: 1, limits: [[-3, 3], [0, 1]]}
    right: {joints: [2, 3], gripper: 3, limits: [[-3, 3], [0, 1]]}
  home: [0, 0.5, 0, 0.5]
subtasks:
  - id: reach
    prompt: Reach the block
    arm: left
  - id: grasp
    prompt: Grasp the block
    arm: right
    on_timeout: {retry: 2, then: abort}
    on_failure: {retry: 2, then: abort}
  - id: place
    prompt: Place the block
    arm: both
    hold: still   # a stage's own setting overrides the defaults'
    on_timeout: skip
