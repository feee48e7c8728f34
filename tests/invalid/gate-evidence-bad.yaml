# yaml-language-server: $schema=../../schema/task.schema.json
task: demo
defaults:
  gate:
    kind: evidence
    early: 0
    progress: [0.5, 0.5, -0.1]
    done: []
robot:
  dof: 2
  arms:
    left: {joints: [0, 1], gripper: 1, limits: [[-3, 3], [0, 1]]}
  home: [0, 0.5]
subtasks:
  - id: reach
    prompt: Reach the block
    arm: left
    gate: {kind: threshold, early: 0.01}
