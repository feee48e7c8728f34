# `hold` is `still` or `work`; a near miss gets a suggestion.
task: hold-bad
defaults:
  debounce: 3
  hold: wrok
robot:
  dof: 2
  arms:
    left: {joints: [0, 1], gripper: 1, limits: [[-1, 1], [0, 1]]}
  home: [0, 0.5]
subtasks:
  - id: reach
    prompt: Reach the block
    arm: left
    hold: moving
