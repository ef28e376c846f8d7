"""Emitters that hand a :class:`~milpreach.milp.model.MILPModel` to scipy and cvxpy.

The HiGHS emitter lives in :mod:`milpreach.solvers.highs` (it owns a live solver).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import scipy.sparse as sp

from milpreach.core.errors import ValidationError
from milpreach.milp.model import MILPModel

__all__ = ["cvxpy_constraints", "scipy_milp_arguments"]


def scipy_milp_arguments(model: MILPModel) -> dict[str, Any]:
    """Keyword arguments for ``scipy.optimize.milp``: ``c, constraints, integrality, bounds``.

    ``scipy.optimize.milp(**args)`` solves the model (the objective offset is not part of
    scipy's problem: add ``model.offset`` to its ``fun``).

    Raises
    ------
    ValidationError
        For a model with a quadratic objective (scipy's ``milp`` is linear only).
    """
    from scipy.optimize import Bounds, LinearConstraint

    if model.is_quadratic:
        raise ValidationError(
            "scipy.optimize.milp takes linear objectives only; this model has a quadratic part `P`. "
            "Use milpreach.solvers.quadratic.solve_miqp or the SCIP backend."
        )
    constraints = [LinearConstraint(model.A, model.row_lower, model.row_upper)] if model.n_rows else []
    return {
        "c": np.array(model.c),
        "constraints": constraints,
        "integrality": np.array(model.integrality, dtype=np.int64),
        "bounds": Bounds(np.array(model.col_lower), np.array(model.col_upper)),
    }


def cvxpy_constraints(model: MILPModel) -> tuple[Any, list[Any]]:
    """The model's feasible set as cvxpy objects.

    Returns
    -------
    x : cvxpy.Expression, shape ``(n,)``
        Column ``j`` of the model is ``x[j]``. It is assembled from a continuous and an
        integer cvxpy variable (cvxpy marks integrality per variable), so it is an
        expression, not a leaf; read values with ``x.value``.
    constraints : list of cvxpy.Constraint
        Rows (equalities where ``row_lower == row_upper``, one-sided rows where a side is
        infinite) and the finite column bounds.

    Notes
    -----
    Add an objective, e.g. ``cp.Problem(cp.Minimize(model.c @ x), constraints)``, and
    solve with a MILP-capable solver (``solver="HIGHS"`` for a linear objective).
    """
    import cvxpy as cp

    n = model.n_cols
    is_int = model.integrality.astype(bool)
    cont_idx, int_idx = np.flatnonzero(~is_int), np.flatnonzero(is_int)
    parts: list[Any] = []
    if cont_idx.size:
        xc = cp.Variable(cont_idx.size, name="x_continuous")
        S = sp.csr_array((np.ones(cont_idx.size), (cont_idx, np.arange(cont_idx.size))), shape=(n, cont_idx.size))
        parts.append(S @ xc)
    if int_idx.size:
        xi = cp.Variable(int_idx.size, name="x_integer", integer=True)
        S = sp.csr_array((np.ones(int_idx.size), (int_idx, np.arange(int_idx.size))), shape=(n, int_idx.size))
        parts.append(S @ xi)
    x = parts[0] if len(parts) == 1 else parts[0] + parts[1]

    constraints: list[Any] = []
    lo, hi = model.col_lower, model.col_upper
    fin_lo, fin_hi = np.flatnonzero(np.isfinite(lo)), np.flatnonzero(np.isfinite(hi))
    if fin_lo.size:
        constraints.append(x[fin_lo] >= lo[fin_lo])
    if fin_hi.size:
        constraints.append(x[fin_hi] <= hi[fin_hi])
    if model.n_rows:
        rl, ru = model.row_lower, model.row_upper
        eq = np.flatnonzero(rl == ru)
        low = np.flatnonzero(np.isfinite(rl) & (rl != ru))
        up = np.flatnonzero(np.isfinite(ru) & (rl != ru))
        A = model.A
        if eq.size:
            constraints.append(A[eq] @ x == rl[eq])
        if low.size:
            constraints.append(A[low] @ x >= rl[low])
        if up.size:
            constraints.append(A[up] @ x <= ru[up])
    return x, constraints
