# @package _global_
# The paper's reachability case (Fig. 5): 15 steps from a small box in the upper left of X.
verifier:
  certified:   # 8^3 cells of X0, where max_cells would allow 10^3: split rounds refine them
    cells: 8
  reach:
    init: {low: [-0.11, 0.205, 0.1], high: [-0.105, 0.21, 0.11]}
    steps: 15
  invariant:
    cells: 24   # a 3-D grid: 24^3 cells
