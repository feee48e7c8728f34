# yaml-language-server: $schema=../schema/scenario.schema.json
#
# Three salads: the salad as a group repeated three times, on small images.
task: three-salads.yaml
seeds: [1]
sim:
  image: 8x8
expect:
  outcome: success
  no_sequence_error: true
  truly_done: true
