# yaml-language-server: $schema=../schema/scenario.schema.json
#
# Candy packing with a noisy head (σ = 0.15, 5 % spurious dips) and a VLA that sometimes does
# not answer: the single-inference gate may leave a stage early, so the expectations are the
# ones that survive the noise.
task: candy.yaml
seeds: [1, 2]
sim:
  noise: 0.15
  dip_rate: 0.05
  fault_rate: 0.02
  image: 8x8
expect:
  outcome: success
  max_inferences: {"*": 40}
