# @package attack.safety
# Closed-loop attack through the differentiable plant: pushes the next H states toward the boundary of X.
kind: safety
eps: [0.1, 0.15]
steps: 3
horizon: 5
start: 0.5
