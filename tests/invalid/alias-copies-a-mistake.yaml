# yaml-language-server: $schema=../../schema/task.schema.json
task: demo
robot:
  dof: 4
  arms:
    left: {joints: [0, 1], gripper: 1, limits: [[-3, 3], [0, 1]]}
    right: {joints: [2, 3], gripper: 3, limits: [[-3, 3], [0, 1]]}
  home: [0, 0.5, 0, 0.5]
# A list written once (the anchor) and copied (the alias): its mistake is reported at both,
# the copy's at the alias with the anchor's text as a second label.
subtasks:
  - group: first
    subtasks: &items
      - id: spinach
        prompt: Pick up the spinach
        arm: lefty
  - group: second
    subtasks: *items
