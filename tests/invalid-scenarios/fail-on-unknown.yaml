task: ../../tasks/salad-recovery.yaml
sim:
  fail_rate: 0.3
  fail_on: [right_itmes]
