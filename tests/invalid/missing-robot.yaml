task: demo
subtasks:
  - id: gummies
    prompt: Pick up the gummies
    arm: left
  - id: kinder
    prompt: Pick up the kinder
    arm: right
    repeat: 2
