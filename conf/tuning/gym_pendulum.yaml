# @package _global_
# Hyper-parameters that differ for gym_pendulum (selected automatically: conf/config.yaml lists `optional tuning: ${system}`).
# The LQR teacher is at the edge of what 2 N m can hold; the default robust distillation (delta 5 %, l2 1e-3) loses
# S_r. Validation, seed 0 (S_r % / e): default 64.0 / 68.3; delta 2 % 61.6 / 25.3; delta 1 % 62.4 / 18.4;
# l2 1e-5 62.8 / 71.0, with delta 2 % 65.2 / 36.6; these 65.6 / 21.0 (kappa_D, plain MSE: 66.4 / 14.6).
distill:
  delta_frac: 0.01
  l2: 1.0e-4
