# @package _global_
verifier:
  reach:
    init: {low: [0.5, 0.5], high: [0.55, 0.55]}
    steps: 30
