"""Learning from demonstrations (§4) and Bayesian inference of the graspable part (§5)."""
