"""Hidden-type hypotheses, the Bayesian belief update f_L, and the inferred bound Û(z)."""
