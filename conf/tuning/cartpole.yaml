# @package _global_
# Hyper-parameters that differ for cartpole (selected automatically: conf/config.yaml lists `optional tuning: ${system}`).
# The cartpole teacher needs high gains near the boundary; a 25-unit student cannot follow it without losing S_r.
distill:
  hidden: [64]
  l2: 3.0e-4
verifier:
  certified:   # 6^n cells of X0: the 16^n default is too many boxes in 4-D
    cells: 6
    # no split round: on cartpole it certified no further cell for any controller (kappa* is certified in the first
    # round, kappa_D and direct in neither), and it doubled the 2x64 tanh direct's 107 s
    max_splits: 0
    # the slow cart mode keeps every attack symbol for ~200 steps: 40 generators box them and certify nothing at
    # eps 0.05, 200 certify all of X0; 400 keep 92 % of it at eps 0.1 against 86 %, for 7 s more (docs/verification.md)
    attack_generators: 400
  reach:
    steps: 20
  bernstein:
    max_partitions: 1024   # 4096 takes 40 s per controller and still misses the 5% target
# Each closed-loop iteration costs 200 steps here (0.3 s at batch 1024, 2 cores): fewer iterations, a stronger
# energy term (chosen on validation, seed 0: energy 1.90 vs 2.01 per 30 N at 100% safe).
refine:
  iterations: 150
  energy_weight: 3.0
  # the ReLU kappa* is as safe as A_W but certified from none of X0 (its loop, like A_W's, lets the cart drift: no
  # return box); a linear kappa* from the plant's LQR is certified from all of it (docs/verification.md)
  linear:
    enabled: true
# The 2x64 tanh direct baseline, seed 0, validation: 250 iterations at lr 3e-3 100 % / 85 N-steps; 500 at lr 1e-2 with
# energy weight 3 / 10 / 30: 100 % / 41.1 / 34.3 / 32.5; batch 256 instead of 1,024: 32.0 against 31.9 N-steps, in
# 53-62 % of the time (docs/results.md, "An honest direct on cartpole"). Weight 50: 100 % at 2.9 % less energy on the
# validation states of every seed 0-2; 100 is not lower on every seed, 300 loses safety ("direct's energy weight")
direct:
  iterations: 500
  lr: 1.0e-2
  energy_weight: 50.0
  batch_size: 256
