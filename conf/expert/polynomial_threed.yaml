# @package expert.polynomial_threed
# The 3D system's model-based polynomial controller from the authors' release:
# u = 10 (0.634 x - 0.296 y - 0.153 z + 0.053 x^2 - 1.215 x^3), the scale its mixing code applies (the release's
# actors output u / 10). On system=threed_release (the release's own step) it keeps 88.6% of the evaluation states
# safe, the paper's Table I figure; on the printed equations (system=threed), 0.8%.
kind: polynomial
scale: 10.0
coefficients: [0.634, -0.296, -0.153, 0.053, -1.215]
powers: [[1, 0, 0], [0, 1, 0], [0, 0, 1], [2, 0, 0], [3, 0, 0]]
