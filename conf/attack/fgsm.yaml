# @package attack.fgsm
# FGSM on the controller's own output deviation |k(s+d)-k(s)|^2, one step from a small random start (the paper's).
kind: fgsm
eps: [0.1, 0.15]
