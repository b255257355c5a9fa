"""The kPAM optimisation (thesis ch. 3, sec. 5.4): terms on keypoints, TOML task specs, an SLSQP solver."""
