# @package _global_
verifier:
  reach:
    init: {low: [0.5, 0.5], high: [0.55, 0.55]}
    steps: 30
# The 2x64 tanh direct baseline: the energy weight the selection rule keeps on the validation states; it trains on X0
# less the states intervals prove unsaveable, where no controller can gain anything (docs/results.md)
direct:
  energy_weight: 2.0
  saveable_only: true
