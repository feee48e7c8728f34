seeds: [1]
expect:
  outcome: success
