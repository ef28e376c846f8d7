"""Robust MPC steps solved globally: the cell search with QP leaves, its MILP variant and the adversary MILP."""
