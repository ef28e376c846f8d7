"""Robust tracking MPC for NNDMs: problems, formulations, tube sets, controllers and closed-loop simulation."""
