"""The policy factory, the evaluation harness and its episode log, on-policy state collection,
perturbations, result tables and plots (episodes run through :mod:`qdp.rollout.runner`)."""
