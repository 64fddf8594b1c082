# 3D polynomial system (paper Section IV; Sassi et al. 2017, example 15), forward Euler.
defaults:
  - override /expert@_global_.expert: [ddpg_a, polynomial_threed]   # the paper's expert pair

name: threed
dynamics: cocktail.systems.threed.dynamics
unsaveable: cocktail.systems.threed.unsaveable   # an LP per state: tighter than intervals (docs/results.md)
state_names: [x, y, z]
tau: 0.05
horizon: 100
safe: {low: [-0.5, -0.5, -0.5], high: [0.5, 0.5, 0.5]}
init: {low: [-0.5, -0.5, -0.5], high: [0.5, 0.5, 0.5]}
control: {low: [-10.0], high: [10.0]}
disturbance: [0.0, 0.0, 0.0]
# The paper's Table I expert S_r: the targets of expert=[paper_a,paper_b]
paper_experts: [0.78, 0.75]
