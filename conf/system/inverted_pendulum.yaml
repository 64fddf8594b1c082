# Gymnasium's MuJoCo InvertedPendulum-v5 as a plant: a cart on a rail ([-1, 1] m) balancing a pole by a force.
# The state is MuJoCo's (qpos, qvel) = the env's observation; X is the rail and the env's own termination angle.
defaults:
  - override /expert@_global_.expert: [sb3_sac, lqr]   # a Stable-Baselines3 SAC actor and the LQR

name: inverted_pendulum
gym: {id: InvertedPendulum-v5}
state_names: [x, theta, x_dot, theta_dot]
tau: 0.04   # the env's dt: 2 MuJoCo steps of 0.02 s
horizon: 200   # 8 s
safe: {low: [-1.0, -0.2, -.inf, -.inf], high: [1.0, 0.2, .inf, .inf]}
init: {low: [-0.5, -0.18, -1.0, -1.0], high: [0.5, 0.18, 1.0, 1.0]}   # LQR fails from 12 %, SAC from 63 %
control: {low: [-3.0], high: [3.0]}
disturbance: [0.0, 0.0, 0.0, 0.0]
attack_scale: [1.0, 0.2, 0.0, 0.0]   # position and angle, as cartpole's
