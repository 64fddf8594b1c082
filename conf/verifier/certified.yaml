# The certified safe rate over all of X0 (docs/verification.md); settings in cocktail/config.py (CertifiedConfig)
kinds: [certified]
