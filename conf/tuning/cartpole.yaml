# @package _global_
# Hyper-parameters that differ for cartpole (selected automatically: conf/config.yaml lists `optional tuning: ${system}`).
# The cartpole teacher needs high gains near the boundary; a 25-unit student cannot follow it without losing S_r.
distill:
  hidden: [64]
  l2: 3.0e-4
verifier:
  reach:
    steps: 20
