# yaml-language-server: $schema=../schema/scenario.schema.json
#
# Both arms at once: the left arm's sweets and the right arm's in two branches of one region.
task: candy-dual.yaml
seeds: [1]
expect:
  outcome: success
  no_sequence_error: true
  truly_done: true
