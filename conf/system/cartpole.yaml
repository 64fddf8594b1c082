# Cartpole as printed in the paper (Section IV). The paper gives no force bound;
# 30 N is the authors' released setting.
defaults:
  - override /expert@_global_.expert: [ddpg_a, ddpg_b]   # the paper's expert pair

name: cartpole
dynamics: cocktail.systems.cartpole.dynamics
state_names: [x, x_dot, theta, theta_dot]
tau: 0.02
horizon: 200
safe: {low: [-2.4, -.inf, -0.209, -.inf], high: [2.4, .inf, 0.209, .inf]}
init: {low: [-0.2, -0.2, -0.2, -0.2], high: [0.2, 0.2, 0.2, 0.2]}
control: {low: [-30.0], high: [30.0]}
disturbance: [0.0, 0.0, 0.0, 0.0]
params: {m_p: 0.1, m_t: 1.1, g: 9.8, l: 1.0}
# Attacks perturb x and theta only (as in the authors' release), by a fraction of X's half-width.
attack_scale: [2.4, 0.0, 0.209, 0.0]
energy_unit: 30.0   # the paper's cartpole table reports energy / 30
# The paper's Table I expert S_r: the targets of expert=[paper_a,paper_b]
paper_experts: [0.816, 0.84]
