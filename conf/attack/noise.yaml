# @package attack.noise
# Measurement noise, uniform in the box, fresh every step (the paper's).
kind: noise
eps: [0.1, 0.15]
