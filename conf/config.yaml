defaults:
  - base_config
  - expert: []       # each system's YAML names its default pair
  - system: oscillator
  - attack: [noise, fgsm, pgd, safety]   # every method is also evaluated clean
  - verifier: none
  - budget: default
  - _self_

seed: 0
stage: all
num_threads: 1
