# @package _global_
# CMA-ES's cost without the attack (refine.gradient_free.attack, PGD by default): here the means it finds under
# attack spend more energy for no more safety, so the selection keeps kappa_D's weights on seeds 0-2 (seed 2 at
# 7.6 % more energy), while the means found without it pass refine's robustness test (docs/results.md, "Gymnasium
# plants")
refine:
  gradient_free:
    attack: null
