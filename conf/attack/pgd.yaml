# @package attack.pgd
# PGD on the same objective: k projected sign-gradient steps from a random start.
kind: pgd
eps: [0.1, 0.15]
steps: 5
