defaults:
  - base_config
  - system: oscillator
  - attack: none
  - verifier: none
  - _self_

seed: 0
stage: all
num_threads: 1
