# yaml-language-server: $schema=../schema/scenario.schema.json
#
# Candy packing in the order the scene allows, with half of the sweets blocked at the start:
# the any-order group picks a sweet that can be done now.
task: candy-any-order.yaml
seeds: [1]
sim:
  block_rate: 0.5
expect:
  outcome: success
  no_sequence_error: true
  truly_done: true
