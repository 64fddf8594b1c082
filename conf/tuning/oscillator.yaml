# @package _global_
verifier:
  reach:
    init: {low: [0.5, 0.5], high: [0.55, 0.55]}
    steps: 30
# The 2x64 tanh direct baseline: energy weight 2 is the one the selection rule keeps among 1, 2, 3, 10 and 30, on the
# validation states of seed 0 (docs/results.md, "An honest direct on the oscillator")
direct:
  energy_weight: 2.0
