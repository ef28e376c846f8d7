"""The same :class:`~milpreach.milp.model.MILPModel` solved by scipy, cvxpy or SCIP.

HiGHS through highspy (:mod:`milpreach.solvers.highs`) is the default; these backends
exist to cross-check it and to let users bring their own solver.
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping
from typing import Any

import numpy as np

from milpreach.core.errors import ValidationError
from milpreach.core.validation import check_nonneg_float, check_positive_float, check_positive_int
from milpreach.milp.emit import scipy_milp_arguments
from milpreach.milp.model import MILPModel
from milpreach.milp.result import MILPResult, relative_gap
from milpreach.milp.status import SolveStatus, from_cvxpy, from_scip, from_scipy
from milpreach.solvers._optional import require_pyscipopt

__all__ = ["BACKENDS", "solve", "solve_cvxpy", "solve_scip", "solve_scipy"]


def _check_model(model: Any) -> MILPModel:
    if not isinstance(model, MILPModel):
        raise TypeError(f"`model` must be a MILPModel; got {type(model).__name__}.")
    return model


def _basis(status: SolveStatus) -> Any:
    return "incumbent" if status is SolveStatus.OPTIMAL else "dual_bound"


def solve_scipy(
    model: MILPModel,
    *,
    time_limit: float | None = None,
    mip_rel_gap: float | None = None,
    node_limit: int | None = None,
) -> MILPResult:
    """Solve a MILP (linear objective) with ``scipy.optimize.milp`` (HiGHS bundled with scipy).

    Returns
    -------
    MILPResult
        ``backend="scipy"``. scipy reports the MIP dual bound of MILPs; for an LP the
        dual bound is the optimum when optimal.
    """
    from scipy.optimize import milp

    model = _check_model(model)
    args = scipy_milp_arguments(model)
    opts: dict[str, Any] = {"disp": False}
    if time_limit is not None:
        opts["time_limit"] = check_positive_float("time_limit", time_limit)
    if mip_rel_gap is not None:
        opts["mip_rel_gap"] = check_nonneg_float("mip_rel_gap", mip_rel_gap)
    if node_limit is not None:
        opts["node_limit"] = check_positive_int("node_limit", node_limit)
    t0 = time.perf_counter()
    res = milp(**args, options=opts)
    elapsed = time.perf_counter() - t0
    status = from_scipy(int(res.status), str(res.message), node_limit_set=node_limit is not None)
    x = None if res.x is None else np.asarray(res.x, dtype=np.float64)
    objective = None if x is None else float(res.fun) + model.offset
    dual = getattr(res, "mip_dual_bound", None)
    if status is SolveStatus.INFEASIBLE:
        x, objective, dual = None, None, math.inf
    elif status is SolveStatus.UNBOUNDED:
        objective, dual = None, -math.inf
    elif model.is_mip and dual is not None and math.isfinite(dual):
        dual = float(dual) + model.offset
        if status is SolveStatus.OPTIMAL and objective is not None:
            dual = min(dual, objective)
    else:
        dual = objective if status is SolveStatus.OPTIMAL and objective is not None else -math.inf
    if status is SolveStatus.OPTIMAL and x is None:
        status = SolveStatus.UNKNOWN
    return MILPResult(
        status=status,
        x=x,
        objective=objective,
        dual_bound=float(dual),
        gap=relative_gap(objective, float(dual)),
        nodes=int(getattr(res, "mip_node_count", 0) or 0),
        time=elapsed,
        basis=_basis(status),
        backend="scipy",
        message=str(res.message),
    )


def solve_cvxpy(model: MILPModel, *, solver: str | None = None, **solver_options: Any) -> MILPResult:
    """Solve through cvxpy: the model's constraints (:meth:`MILPModel.to_cvxpy`) and objective.

    Parameters
    ----------
    solver : str, optional
        A cvxpy solver name; default ``"HIGHS"`` for a linear objective and ``"SCIP"``
        for a quadratic one with integers (cvxpy's HiGHS takes no MIQP).
    **solver_options
        Passed to ``Problem.solve``.

    Returns
    -------
    MILPResult
        ``backend="cvxpy"``. cvxpy reports no dual bound for a MILP: it is ``-inf``
        unless the status is optimal (then the optimum).
    """
    import cvxpy as cp

    model = _check_model(model)
    x, constraints = model.to_cvxpy()
    obj = model.c @ x + model.offset
    if model.P is not None:
        obj = obj + cp.quad_form(x, cp.psd_wrap(model.P.toarray()))
    if solver is None:
        solver = "SCIP" if (model.is_quadratic and model.is_mip) else "HIGHS"
        if solver == "SCIP":
            require_pyscipopt()
    prob = cp.Problem(cp.Minimize(obj), constraints)
    t0 = time.perf_counter()
    try:
        prob.solve(solver=solver, **solver_options)
    except cp.error.SolverError as exc:
        raise ValidationError(f"cvxpy's {solver} could not solve this model: {exc}") from None
    elapsed = time.perf_counter() - t0
    status = from_cvxpy(str(prob.status))
    xv = None if x.value is None else np.asarray(x.value, dtype=np.float64).reshape(-1)
    objective = None if xv is None or status is not SolveStatus.OPTIMAL else model.objective_value(xv)
    if status is SolveStatus.INFEASIBLE:
        dual = math.inf
    elif status is SolveStatus.OPTIMAL and objective is not None:
        dual = objective
    else:
        dual = -math.inf
    return MILPResult(
        status=status,
        x=xv if status is SolveStatus.OPTIMAL else None,
        objective=objective,
        dual_bound=dual,
        gap=relative_gap(objective, dual),
        nodes=0,
        time=elapsed,
        basis=_basis(status),
        backend="cvxpy",
        message=str(prob.status),
    )


def solve_scip(
    model: MILPModel,
    *,
    time_limit: float | None = None,
    mip_rel_gap: float | None = None,
    node_limit: int | None = None,
    params: Mapping[str, Any] | None = None,
) -> MILPResult:
    r"""Solve with SCIP (pyscipopt), which takes a convex MIQP natively.

    A quadratic objective is written as :math:`\min c^\top x + t` with the convex
    constraint :math:`t \ge x^\top P x`.

    Raises
    ------
    MissingDependencyError
        When pyscipopt is not installed (extra ``scip``).
    """
    ps = require_pyscipopt()
    model = _check_model(model)
    m = ps.Model()
    m.hideOutput()
    n = model.n_cols

    def bound(v: float) -> float | None:
        return None if not math.isfinite(v) else float(v)

    xs = [
        m.addVar(
            name=f"x{j}",
            vtype="I" if model.integrality[j] else "C",
            lb=bound(model.col_lower[j]),
            ub=bound(model.col_upper[j]),
        )
        for j in range(n)
    ]
    A = model.A
    for i in range(model.n_rows):
        lo, hi = model.row_lower[i], model.row_upper[i]
        sl = slice(A.indptr[i], A.indptr[i + 1])
        expr = ps.quicksum(float(a) * xs[j] for j, a in zip(A.indices[sl], A.data[sl], strict=True))
        if lo == hi:
            m.addCons(expr == float(lo))
            continue
        if math.isfinite(lo):
            m.addCons(expr >= float(lo))
        if math.isfinite(hi):
            m.addCons(expr <= float(hi))
    objective = ps.quicksum(float(model.c[j]) * xs[j] for j in np.flatnonzero(model.c))
    if model.P is not None:
        t = m.addVar(name="t_quadratic", lb=None, ub=None)
        P = model.P.tocoo()
        quad = ps.quicksum(float(v) * xs[i] * xs[j] for i, j, v in zip(P.row, P.col, P.data, strict=True))
        m.addCons(t >= quad)
        objective = objective + t
    m.setObjective(objective + float(model.offset), "minimize")
    if time_limit is not None:
        m.setParam("limits/time", check_positive_float("time_limit", time_limit))
    if mip_rel_gap is not None:
        m.setParam("limits/gap", check_nonneg_float("mip_rel_gap", mip_rel_gap))
    if node_limit is not None:
        m.setParam("limits/nodes", check_positive_int("node_limit", node_limit))
    for key, value in (params or {}).items():
        try:
            m.setParam(key, value)
        except (KeyError, LookupError, ValueError, TypeError) as exc:
            raise ValidationError(f"`params` holds {key!r} = {value!r}, which SCIP refuses: {exc}") from None
    t0 = time.perf_counter()
    m.optimize()
    elapsed = time.perf_counter() - t0
    status = from_scip(m.getStatus())
    x = None
    obj = None
    if m.getNSols() > 0 and status not in (SolveStatus.INFEASIBLE, SolveStatus.UNBOUNDED):
        sol = m.getBestSol()
        x = np.array([m.getSolVal(sol, v) for v in xs])
        obj = model.objective_value(x)
    if status is SolveStatus.INFEASIBLE:
        dual = math.inf
    elif status in (SolveStatus.UNBOUNDED, SolveStatus.INFEASIBLE_OR_UNBOUNDED):
        dual = -math.inf
    else:
        dual = float(m.getDualbound())
        if status is SolveStatus.OPTIMAL and obj is not None:
            dual = min(dual, obj)
    if status is SolveStatus.OPTIMAL and x is None:
        status = SolveStatus.UNKNOWN
    return MILPResult(
        status=status,
        x=x,
        objective=obj,
        dual_bound=dual,
        gap=relative_gap(obj, dual),
        nodes=int(m.getNNodes()),
        time=elapsed,
        basis=_basis(status),
        backend="scip",
        message=str(m.getStatus()),
    )


def _solve_highs(model: MILPModel, **kw: Any) -> MILPResult:
    from milpreach.solvers.highs import solve_milp
    from milpreach.solvers.quadratic import solve_miqp

    return solve_miqp(model, **kw) if model.is_quadratic else solve_milp(model, **kw)


#: name -> solve(model, **options) -> MILPResult.
BACKENDS = {
    "highs": _solve_highs,
    "scipy": solve_scipy,
    "cvxpy": solve_cvxpy,
    "scip": solve_scip,
}


def solve(model: MILPModel, backend: str = "highs", **options: Any) -> MILPResult:
    """Solve ``model`` with one of :data:`BACKENDS` (``"highs"``, ``"scipy"``, ``"cvxpy"``, ``"scip"``)."""
    if backend not in BACKENDS:
        raise ValidationError(f"`backend` must be one of {sorted(BACKENDS)}; got {backend!r}.")
    return BACKENDS[backend](model, **options)
