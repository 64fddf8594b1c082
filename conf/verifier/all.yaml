# Verifiers run by stage=verify on verifier.controllers (default kappa_D, kappa_star, direct); settings in cocktail/config.py.
# certified: the certified safe rate over all of X0, clean and under observation attack (verifier.certified.eps)
kinds: [lipschitz, bernstein, reach, invariant, certified]
