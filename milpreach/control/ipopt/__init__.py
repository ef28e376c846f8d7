"""Robust MPC steps solved by IPOPT through CasADi (the paper's method and its baselines)."""
