# The task file has errors: they are reported in the task file.
task: ../invalid/unknown-arm.yaml
