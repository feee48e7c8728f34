task: ../../tasks/candy.yaml
seeds: [1, 1, -2]
sim:
  noise: -1
  dip_rate: 2
  image: 8by8
  preset: seqvla
  stalls: ["gummies:often"]
expect:
  outcome: sucess
  transitions: ["gummies"]
  truly_done: maybe
