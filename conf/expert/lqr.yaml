# @package expert.lqr
# Discrete-time LQR of the plant linearised at the origin; empty q / r mean identity matrices.
kind: lqr
q: []
r: []
