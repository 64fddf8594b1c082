# Van der Pol oscillator (paper Section IV, Eq. 4).
defaults:
  - override /expert@_global_.expert: [ddpg_a, ddpg_b]   # the paper's expert pair

name: oscillator
dynamics: cocktail.systems.oscillator.dynamics
state_names: [s1, s2]
tau: 0.05
horizon: 100
safe: {low: [-2.0, -2.0], high: [2.0, 2.0]}
init: {low: [-2.0, -2.0], high: [2.0, 2.0]}
control: {low: [-20.0], high: [20.0]}
disturbance: [0.0, 0.05]   # w ~ U[-0.05, 0.05] added to s2
# The paper's Table I expert S_r: the targets of expert=[paper_a,paper_b]
paper_experts: [0.85, 0.794]
