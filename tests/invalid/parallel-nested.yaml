# yaml-language-server: $schema=../../schema/task.schema.json
task: demo
robot:
  dof: 4
  arms:
    left: {joints: [0, 1], gripper: 1, limits: [[-3, 3], [0, 1]]}
    right: {joints: [2, 3], gripper: 3, limits: [[-3, 3], [0, 1]]}
  home: [0, 0.5, 0, 0.5]
subtasks:
  - parallel:
      branches:
        - - parallel:
              branches:
                - - {id: a, prompt: Pick up a, arm: left}
                - - {id: b, prompt: Pick up b, arm: right}
        - - {id: c, prompt: Pick up c, arm: right}
