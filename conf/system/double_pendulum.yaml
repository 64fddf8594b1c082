# Double pendulum (ARCH-COMP AINNCS, Double_Pendulum, the "more robust" specification): two links, torques t1, t2 at
# the joints, continuous time (cocktail/verify/archcomp.py's double_pendulum, from the suite's dynamics_dp.m). Stay in
# [-1.5, 1.5]^4 for 20 steps of 0.02 s from [1.0, 1.3]^4. The suite's published network for it is falsified there
# (about 40 % of X0 stays safe in simulation); put it beside the LQR as an expert with
#   python -m cocktail.main system=double_pendulum "expert=[onnx,lqr]" \
#       expert.onnx.path=SUITE/benchmarks/Double_Pendulum/controller_double_pendulum_more_robust.onnx
# No conf/tuning file: every setting is the default.
defaults:
  - override /expert@_global_.expert: [ddpg_a, lqr]   # the zoo's DDPG actor, the plant's LQR

name: double_pendulum
ode: cocktail.verify.archcomp.double_pendulum
substeps: 5
state_names: [th1, th2, w1, w2]
tau: 0.02
horizon: 20
safe: {low: [-1.5, -1.5, -1.5, -1.5], high: [1.5, 1.5, 1.5, 1.5]}
init: {low: [1.0, 1.0, 1.0, 1.0], high: [1.3, 1.3, 1.3, 1.3]}
control: {low: [-8.0, -8.0], high: [8.0, 8.0]}   # the suite bounds no torque; the published network stays within 6.2
disturbance: [0.0, 0.0, 0.0, 0.0]
