"""Self-labelled training data (``kpam data``): a tool over the simulator and planner cores, not a service."""
