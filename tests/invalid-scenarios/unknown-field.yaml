task: ../../tasks/candy.yaml
seed: 1
sim:
  nosie: 0.1
