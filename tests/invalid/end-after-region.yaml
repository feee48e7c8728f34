# yaml-language-server: $schema=../../schema/task.schema.json
# A region's arms go home as their branches finish: a task that ends with one has no last
# stage whose home `end` could replace.
task: demo
robot:
  dof: 4
  arms:
    left: {joints: [0, 1], gripper: 1, limits: [[-3, 3], [0, 1]]}
    right: {joints: [2, 3], gripper: 3, limits: [[-3, 3], [0, 1]]}
  home: [0, 0.5, 0, 0.5]
end: stay
subtasks:
  - parallel:
      id: both
      branches:
        - - id: gummies
            prompt: Pick up the gummies
            arm: left
        - - id: kinder
            prompt: Pick up the kinder
            arm: right
