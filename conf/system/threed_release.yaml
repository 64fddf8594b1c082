# The 3D system as stepped by the authors' released code (3d_ppo/env_test.py): the variant the paper's 3D rows
# (Table I/II, Fig. 5) hold for. The printed equations are system=threed.
# Default pair: the release's polynomial controller (88.6% safe here, the paper's expert 2 exactly) and LQR, the two
# experts that need no training on this plant.
defaults:
  - override /expert@_global_.expert: [lqr, polynomial_threed]

name: threed_release
dynamics: cocktail.systems.threed_release.dynamics
state_names: [x, y, z]
tau: 0.05
horizon: 100
safe: {low: [-0.5, -0.5, -0.5], high: [0.5, 0.5, 0.5]}
init: {low: [-0.5, -0.5, -0.5], high: [0.5, 0.5, 0.5]}
control: {low: [-10.0], high: [10.0]}
disturbance: [0.0, 0.0, 0.0]
# The paper's Table I expert S_r: the targets of expert=[paper_a,paper_b]
paper_experts: [0.91, 0.886]
