task: ../../tasks/candy.yaml
expect: {outcome: success
