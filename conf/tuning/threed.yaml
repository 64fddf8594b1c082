# @package _global_
# The paper's reachability case (Fig. 5): 15 steps from a small box in the upper left of X.
verifier:
  certified:   # 8^n cells of X0: the 16^n default is too many boxes in 3-D
    cells: 8
    # the last split rounds of the 2x64 tanh direct, under attack, took 80-120 s each for 0.3-0.4 points: at most
    # 8,000 boxes a round cuts the verify stage to 170 s at no loss to kappa* (docs/verification.md, "Halving where")
    max_boxes: 8000
  reach:
    init: {low: [-0.11, 0.205, 0.1], high: [-0.105, 0.21, 0.11]}
    steps: 15
  invariant:
    cells: 24   # a 3-D grid: 24^3 cells
# kappa*'s refinement and the direct baseline train on X0 less its proved-unsaveable states (12 % of it,
# cocktail/systems/threed.py's LP), seeds 0-2 on fresh states: kappa* 85.69 -> 86.0 %, direct 85.7 -> 86.5 %
# (docs/results.md, "The most any controller can reach on threed", "direct on the saveable states")
refine:
  saveable_only: true
direct:
  saveable_only: true
  # a trajectory that leaves X pays its exit step's penalty for every step lost: seeds 0-2, 4 % less energy at the
  # same S_r (fresh 86.51 / 13.0 -> 86.51 / 12.47); on cartpole up to 17 % more (docs/results.md, "exit_weight")
  exit_weight: 1.0
