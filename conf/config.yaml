defaults:
  - base_config
  - expert: []       # each system's YAML names its default pair
  - system: oscillator
  - optional tuning: ${system}   # per-system hyper-parameters, conf/tuning/<system>.yaml
  - attack: [noise, fgsm, pgd, safety]   # every method is also evaluated clean
  - verifier: all      # lipschitz, bernstein, reach, invariant on kappa_D and kappa*; verifier=none skips
  - budget: default
  - override hydra/help: cocktail
  - _self_

seed: 0
stage: all
num_threads: 1
fresh: false   # stage=all into an existing run dir: start afresh instead of resuming
