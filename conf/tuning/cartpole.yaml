# @package _global_
# Hyper-parameters that differ for cartpole (selected automatically: conf/config.yaml lists `optional tuning: ${system}`).
# The cartpole teacher needs high gains near the boundary; a 25-unit student cannot follow it without losing S_r.
distill:
  hidden: [64]
  l2: 3.0e-4
verifier:
  certified:   # 6^4 cells of X0, as verifier.certified.max_cells allows in 4-D
    # no split round: a split cell of X0 is no easier to certify here, and a round costs as much as the first one
    max_splits: 0
    # the slow cart mode keeps every attack symbol for ~200 steps: fewer generators box them and certify nothing
    attack_generators: 400
  reach:
    steps: 20
# Each closed-loop iteration costs 200 steps here: fewer iterations, and a stronger energy term (chosen on validation).
refine:
  iterations: 150
  energy_weight: 3.0
  # a ReLU kappa* lets the cart drift as A_W does (no return box to prove); a linear kappa* from the plant's LQR is
  # the candidate the verifier can certify (docs/verification.md)
  linear:
    enabled: true
  # a ReLU network started at the LQR (every neuron active where the LQR goes) and bent by the energy term while the
  # stability term keeps its neurons stable: a neural kappa* the verifier certifies (docs/verification.md)
  lqr_network:
    enabled: true
  # certified shares within 5 points of the most certified candidate's count as equal, so energy decides between the
  # neural candidate (96 % certified at 39 N-steps on validation, seed 0) and the linear one (100 % at 52)
  certified_tolerance: 0.05
# The 2x64 tanh direct baseline: more iterations at a higher rate and a strong energy term, each chosen on the
# validation states by the selection rule; a smaller batch gives the same controller in half the time.
direct:
  iterations: 500
  lr: 1.0e-2
  energy_weight: 50.0
  batch_size: 256
