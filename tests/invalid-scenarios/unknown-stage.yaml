task: ../../tasks/candy.yaml
sim:
  stalls: ["kinder#9:1"]
expect:
  stages: [gummies, kinderr#1]
  visits: [snikers#1]
  transitions: ["gummies -> kinder"]
  max_inferences: {lolipop: 10}
