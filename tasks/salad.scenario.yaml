# yaml-language-server: $schema=../schema/scenario.schema.json
#
# Salad packing on the default simulator.
task: salad.yaml
seeds: [1]
expect:
  outcome: success
  stages: [spinach, coleslaw, meatball, chicken, tomato, sauce, container]
  no_sequence_error: true
  truly_done: true
