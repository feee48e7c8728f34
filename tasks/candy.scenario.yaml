# yaml-language-server: $schema=../schema/scenario.schema.json
#
# Candy packing on the default simulator: every sweet packed, in order, for three seeds.
task: candy.yaml
seeds: [1, 2, 3]
expect:
  outcome: success
  stages: [gummies, kinder#1, kinder#2, snickers#1, snickers#2, lollipop]
  no_sequence_error: true
  truly_done: true
  max_inferences: {"*": 20}
