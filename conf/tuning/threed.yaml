# @package _global_
# The paper's reachability case (Fig. 5): 15 steps from a small box in the upper left of X.
verifier:
  certified:   # 8^3 cells of X0, where max_cells would allow 10^3: split rounds refine them
    cells: 8
    # the last split rounds, under attack, cost the most for the least: a cap on the boxes of a round
    max_boxes: 8000
  reach:
    init: {low: [-0.11, 0.205, 0.1], high: [-0.105, 0.21, 0.11]}
    steps: 15
  invariant:
    cells: 24   # a 3-D grid: 24^3 cells
# kappa*'s refinement and the direct baseline train on X0 less its proved-unsaveable states (cocktail/systems/
# threed.py's LP): a gradient spent on a state no controller saves is lost to the others (docs/results.md)
refine:
  saveable_only: true
direct:
  saveable_only: true
  # a trajectory that leaves X pays its exit step's penalty for every step lost, so that leaving later is better
  exit_weight: 1.0
