# @package _global_
verifier:
  reach:
    init: {low: [0.5, 0.5], high: [0.55, 0.55]}
    steps: 30
# The 2x64 tanh direct baseline: energy weight 2 is the one the selection rule keeps among 1, 2, 3, 10 and 30, on the
# validation states of seed 0 (docs/results.md, "An honest direct on the oscillator")
# It trains on X0 less the 1.4 % that intervals prove unsaveable (0.1-0.2 s): seeds 0-2, fresh states, 98.30 / 98.26 /
# 98.32 -> 98.30 / 98.30 / 98.36 % at the same energy (docs/results.md, "The direct baseline on the saveable states")
direct:
  energy_weight: 2.0
  saveable_only: true
