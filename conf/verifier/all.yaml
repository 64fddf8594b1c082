# Verifiers run by stage=verify on verifier.controllers (default kappa_D, kappa_star); settings in cocktail/config.py
kinds: [lipschitz, bernstein, reach, invariant]
