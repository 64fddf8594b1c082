# Gymnasium's MuJoCo InvertedDoublePendulum-v5 as a plant nobody tuned (no conf/tuning file): a cart on a rail
# balancing two links by a force. Its observation is 9-D, its state (qpos, qvel) 6-D: system.observation maps them.
defaults:
  - override /expert@_global_.expert: [sb3_sac, sb3_td3]   # two Stable-Baselines3 actors trained on the env's resets

name: inverted_double_pendulum
gym: {id: InvertedDoublePendulum-v5}
observation: cocktail.systems.inverted_double_pendulum.observation
state_names: [x, theta1, theta2, x_dot, theta1_dot, theta2_dot]
tau: 0.05   # the env's dt: 5 MuJoCo steps of 0.01 s
horizon: 200   # 10 s
# X: off the rail's limit (|x| = 1), and links within 0.3 rad, where the tip stays above the env's termination
# height (y > 1: 0.6 cos(theta1) + 0.6 cos(theta1 + theta2) >= 1.07 on the whole box)
safe: {low: [-0.9, -0.3, -0.3, -.inf, -.inf, -.inf], high: [0.9, 0.3, 0.3, .inf, .inf, .inf]}
init: {low: [-0.3, -0.15, -0.15, -0.5, -0.5, -0.5], high: [0.3, 0.15, 0.15, 0.5, 0.5, 0.5]}
control: {low: [-1.0], high: [1.0]}
disturbance: [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
# the attack perturbs the observed position and angles (sin by X's half-widths, cos by 1 - cos 0.3), not the rates
attack_scale: [0.9, 0.3, 0.3, 0.045, 0.045, 0.0, 0.0, 0.0, 0.0]
