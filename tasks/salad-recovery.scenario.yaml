# yaml-language-server: $schema=../schema/scenario.schema.json
#
# Salad packing where right-arm items slip from the gripper: each slip takes the recovery
# branch (regrasp), and the item is packed on its next attempt.
task: salad-recovery.yaml
seeds: [5]
sim:
  fail_rate: 0.3
  fail_on: [right_items]
expect:
  outcome: success
  no_sequence_error: true
  truly_done: true
  visits: [right_items/meatball/regrasp, right_items/sauce/regrasp]
  transitions:
    - right_items/meatball -> right_items/meatball/regrasp
    - right_items/meatball/regrasp -> right_items/meatball
