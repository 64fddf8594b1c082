# Your own Gymnasium env as a plant: the class by "module:Class" (importable from where you run), no registration.
defaults:
  - override /expert@_global_.expert: [td3, lqr]   # your SB3 expert and the LQR of the env's linearisation

name: segway
gym:
  id: my_envs.segway:Segway
  kwargs: {tilt_limit: 0.6}
state_names: [theta, omega]
tau: 0.05            # the env's dt
horizon: 100         # 5 s
safe: {low: [-0.6, -4.0], high: [0.6, 4.0]}     # X: the env's own tilt limit, and a rate bound
init: {low: [-0.4, -1.0], high: [0.4, 1.0]}     # X0: wider than the env's resets, so the experts fail on part
control: {low: [-1.0], high: [1.0]}             # U
disturbance: [0.0, 0.0]
