# Gymnasium's classic-control Pendulum-v1 as a plant: keep the pendulum upright with at most 2 N m. Its observation
# is (cos theta, sin theta, theta_dot), not its state: system.observation maps one to the other.
defaults:
  - override /expert@_global_.expert: [sb3_sac, lqr]   # a Stable-Baselines3 SAC actor and the LQR

name: gym_pendulum
gym: {id: Pendulum-v1}
observation: cocktail.systems.gym_pendulum.observation
state_names: [theta, theta_dot]
tau: 0.05   # the env's dt
horizon: 100   # 5 s
safe: {low: [-1.0, -8.0], high: [1.0, 8.0]}
init: {low: [-0.6, -1.0], high: [0.6, 1.0]}
control: {low: [-2.0], high: [2.0]}
disturbance: [0.0, 0.0]
# the attack perturbs the observed angle (half the range of cos and sin over X), not the rate: as cartpole's and
# inverted_pendulum's. X's rate bound, 8 rad/s, is the env's own speed clip, so half of it (the scale before)
# made eps 0.1 an error of 0.8 rad/s that no controller survived, and robust distillation cost kappa* 1 point
attack_scale: [0.23, 0.84, 0.0]
