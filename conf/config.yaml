defaults:
  - base_config
  - expert: []       # each system's YAML names its default pair
  - system: oscillator
  - attack: none
  - verifier: none
  - _self_

seed: 0
stage: all
num_threads: 1
