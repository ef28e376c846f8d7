r"""Quadratic objectives on HiGHS: convex QPs, and MIQPs by outer approximation.

HiGHS refuses a Hessian with integer columns. :func:`solve_miqp_oa` replaces the convex
quadratic objective by epigraph variables, one per block of its factor, and adds tangent
cuts to one :class:`~milpreach.solvers.highs.HighsSolver` model until the upper and lower
bounds meet; the result carries both.
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping
from dataclasses import replace
from typing import Any

import highspy
import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

from milpreach.core import tolerances as tol
from milpreach.core.errors import SolverError, ValidationError
from milpreach.core.validation import FloatArray, check_nonneg_float, check_positive_float, check_positive_int
from milpreach.milp.model import MILPModel
from milpreach.milp.result import MILPResult, relative_gap
from milpreach.milp.status import SolveStatus
from milpreach.solvers.highs import HighsSolver, solve_milp

__all__ = ["QuadraticFactor", "factor_quadratic", "solve_miqp", "solve_miqp_oa", "solve_qp"]

_INF = highspy.kHighsInf


# ---------------------------------------------------------------------- MIQP: outer approximation
class QuadraticFactor:
    r"""A block-wise factorization :math:`x^\top P x = \sum_j (L_j x)^2 = \|L x\|^2`.

    ``P``'s columns are split into the connected components of its sparsity graph
    (the blocks: stages of an MPC cost, for instance); each block is factorized by its
    eigendecomposition, :math:`P_B = V \Lambda V^\top`, :math:`L_B = \Lambda^{1/2} V^\top`
    (rows with a zero eigenvalue dropped).

    Attributes
    ----------
    L : scipy.sparse.csr_array, shape ``(r, n)``
    blocks : tuple of ndarray
        Column indices of each block.
    min_eigenvalue : float
        Smallest eigenvalue over all blocks.
    """

    def __init__(self, L: sp.csr_array, blocks: tuple[NDArray[np.intp], ...], min_eigenvalue: float) -> None:
        self.L = L
        self.blocks = blocks
        self.min_eigenvalue = min_eigenvalue

    @property
    def n_rows(self) -> int:
        """Number of factor rows (one epigraph variable each)."""
        return int(self.L.shape[0])


def factor_quadratic(P: Any, psd_tol: float = tol.PSD) -> QuadraticFactor:
    """Factor a symmetric PSD ``P`` block by block; refuse one that is not PSD.

    Parameters
    ----------
    P : sparse or dense, shape ``(n, n)``, symmetric
    psd_tol : float
        Eigenvalues down to ``-psd_tol * max(1, largest |eigenvalue|)`` count as 0.

    Raises
    ------
    ValidationError
        When ``P`` has a clearly negative eigenvalue, naming it and its block.
    """
    from scipy.sparse.csgraph import connected_components

    Ps = sp.csr_array(P, dtype=np.float64)
    n = Ps.shape[0]
    pattern = (Ps != 0).astype(np.int8)
    n_comp, labels = connected_components(pattern, directed=False)
    rows: list[NDArray[np.float64]] = []
    cols: list[NDArray[np.intp]] = []
    vals: list[NDArray[np.float64]] = []
    blocks: list[NDArray[np.intp]] = []
    min_eig = math.inf
    r = 0
    for comp in range(n_comp):
        idx = np.flatnonzero(labels == comp)
        block = Ps[idx][:, idx].toarray()
        if not np.any(block):
            continue  # a column outside the quadratic
        blocks.append(idx)
        lam, V = np.linalg.eigh((block + block.T) / 2.0)
        scale = max(1.0, float(np.abs(lam).max()))
        min_eig = min(min_eig, float(lam.min()))
        if lam.min() < -psd_tol * scale:
            shown = idx[:8].tolist()
            more = ", ..." if idx.size > 8 else ""
            raise ValidationError(
                f"`P` must be positive semidefinite; its block on columns {shown}{more} has the eigenvalue "
                f"{lam.min():.6g}. The outer approximation (and HiGHS) needs a convex quadratic objective."
            )
        keep = lam > psd_tol * scale
        F = np.sqrt(lam[keep])[:, None] * V[:, keep].T  # (k, |idx|): block = F' F
        F[np.abs(F) < 1e-3 * tol.ROUNDING * scale] = 0.0
        for row in F:
            nz = np.flatnonzero(row)
            rows.append(np.full(nz.size, r, dtype=np.float64))
            cols.append(idx[nz])
            vals.append(row[nz])
            r += 1
    if r:
        L = sp.csr_array(
            (np.concatenate(vals), (np.concatenate(rows).astype(np.intp), np.concatenate(cols))), shape=(r, n)
        )
    else:
        L = sp.csr_array((0, n))
    return QuadraticFactor(L, tuple(blocks), min_eig if math.isfinite(min_eig) else 0.0)


def _tangent_rows(L: sp.csr_array, rows: NDArray[np.intp], points: FloatArray) -> tuple[sp.csr_array, FloatArray]:
    r"""Cuts :math:`t_j - 2 s_j L_j x \ge -s_j^2`: tangents of :math:`t_j \ge (L_j x)^2` at :math:`L_j x = s_j`.

    Columns are ``[x (n) | t (r)]``, epigraph ``t_j`` of factor row ``j`` at column ``n + j``.
    """
    k, r = rows.size, L.shape[0]
    left = sp.csr_array(L[rows].multiply(-2.0 * points[:, None]))
    right = sp.csr_array((np.ones(k), (np.arange(k), rows)), shape=(k, r))
    return sp.csr_array(sp.hstack([left, right], format="csr")), -(points**2)


def _row_ranges(L: sp.csr_array, lower: FloatArray, upper: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Interval range of each ``L_j x`` over the column box (``±inf`` where unbounded)."""
    pos, neg = sp.csr_array(L.maximum(0)), sp.csr_array(L.minimum(0))
    # Sparse products touch stored entries only, so no 0 * inf; inf - inf gives NaN, meaning unbounded.
    with np.errstate(invalid="ignore"):
        lo = pos @ lower + neg @ upper
        hi = pos @ upper + neg @ lower
    return lo, hi


def solve_miqp_oa(
    model: MILPModel,
    *,
    tol: float = 1e-6,
    rel_tol: float = 1e-6,
    max_iter: int = 100,
    time_limit: float | None = None,
    node_limit: int | None = None,
    psd_tol: float = tol.PSD,
    options: Mapping[str, Any] | None = None,
) -> MILPResult:
    r"""Solve a convex MIQP :math:`\min c^\top x + x^\top P x` by outer approximation on HiGHS.

    With the block-wise factorization :math:`x^\top P x = \sum_j (L_j x)^2`
    (:func:`factor_quadratic`), the master problem has one epigraph variable per factor
    row,

    .. math::
        \min_{x, t}\; c^\top x + \sum_j t_j \quad \text{s.t.}\quad
        t_j \ge 2 s L_j x - s^2 \;\; \forall s \in S_j, \quad x \in \mathcal X,

    the tangent cuts of the convex :math:`t_j \ge (L_j x)^2` at the points :math:`S_j`
    (initially the ends and middle of :math:`L_j x`'s range over the column bounds). It
    is a MILP, kept in ONE HiGHS model across iterations. Each iteration (Duran and
    Grossmann's outer approximation):

    1. solves the master MILP: solution :math:`\bar x`, dual bound :math:`D` (the cuts
       only relax the objective, so :math:`D` bounds the MIQP optimum from below);
    2. fixes the integer columns at :math:`\bar x` and solves the remaining continuous
       convex QP (HiGHS's QP solver, on a second HiGHS model with no integer columns,
       built once): its optimum :math:`\hat x` is feasible for the MIQP, so the best
       objective so far is an upper bound :math:`U`;
    3. adds the tangents at :math:`\bar x` and :math:`\hat x`;

    until :math:`U - D \le \max(\text{tol}, \text{rel\_tol}\,|U|)`. The tangents at each
    QP optimum make the master exact on that integer assignment, so no assignment is
    revisited without closing the gap: the loop ends after finitely many iterations.

    Parameters
    ----------
    model : MILPModel
        With ``P`` symmetric PSD (checked). A model without ``P`` is solved as a MILP.
    tol, rel_tol : float
        Absolute and relative tolerance on ``U - D``.
    max_iter : int
        Iteration cap; reaching it returns ``ITERATION_LIMIT`` with both bounds.
    time_limit : float, optional
        Seconds for the whole loop.
    node_limit : int, optional
        Node limit of each master MILP.
    psd_tol : float
        Tolerance of the PSD check.
    options : mapping, optional
        Raw HiGHS options (both HiGHS models).

    Returns
    -------
    MILPResult
        ``backend="highs-oa"``; ``objective`` = :math:`U` (the quadratic objective at
        ``x``), ``dual_bound`` = :math:`D`, ``iterations``; ``info`` holds the bound
        history (``"upper_bounds"``, ``"lower_bounds"``) and the number of cuts.

    Notes
    -----
    The master MILP never has a Hessian; the QP subproblem has one and no integer
    columns (HiGHS solves continuous QPs, not MIQPs).

    References
    ----------
    Duran, Grossmann, "An outer-approximation algorithm for a class of mixed-integer
    nonlinear programs", Math. Programming 36 (1986); Fletcher, Leyffer, "Solving mixed
    integer nonlinear programs by outer approximation", Math. Programming 66 (1994).
    """
    if not isinstance(model, MILPModel):
        raise TypeError(f"`model` must be a MILPModel; got {type(model).__name__}.")
    tol = check_nonneg_float("tol", tol)
    rel_tol = check_nonneg_float("rel_tol", rel_tol)
    max_iter = check_positive_int("max_iter", max_iter)
    budget = math.inf if time_limit is None else check_positive_float("time_limit", time_limit)
    if model.P is None:
        res = solve_milp(
            model, time_limit=time_limit, node_limit=node_limit, options=options, mip_rel_gap=rel_tol, mip_abs_gap=tol
        )
        return replace(res, backend="highs-oa", iterations=1)
    factor = factor_quadratic(model.P, psd_tol)
    n, L, r = model.n_cols, factor.L, factor.n_rows
    ints = model.integer_columns
    master = HighsSolver(model.with_objective(model.c, None, model.offset), options)
    assert not master._has_hessian  # the MILP never sees the quadratic
    master.add_cols(np.zeros(r), np.full(r, _INF), cost=1.0)  # t_j at column n + j
    # The QP subproblem: integers fixed by column bounds, so it has no integer columns.
    sub = HighsSolver(model.relax(), options) if ints.size else None

    def add_cuts(rows: NDArray[np.intp], points: FloatArray) -> int:
        if rows.size == 0:
            return 0
        A_cut, lo = _tangent_rows(L, rows, points)
        master.add_rows(A_cut, lo, np.full(rows.size, _INF))
        return int(rows.size)

    # Initial tangents at the ends and the middle of each L_j x's range over the column
    # bounds, so the first master is already bounded; rows with an unbounded range start
    # from tangents at +-1 and widen while the master comes back unbounded.
    y_lo, y_hi = _row_ranges(L, np.asarray(model.col_lower), np.asarray(model.col_upper))
    finite = np.flatnonzero(np.isfinite(y_lo) & np.isfinite(y_hi))
    unbounded_rows = np.setdiff1d(np.arange(r), finite)
    n_cuts = 0
    for pts in (y_lo[finite], y_hi[finite], (y_lo[finite] + y_hi[finite]) / 2.0):
        n_cuts += add_cuts(finite, pts)
    scale = 1.0
    n_cuts += add_cuts(unbounded_rows, np.full(unbounded_rows.size, scale))
    n_cuts += add_cuts(unbounded_rows, np.full(unbounded_rows.size, -scale))

    best_x: FloatArray | None = None
    upper, lower = math.inf, -math.inf
    uppers: list[float] = []
    lowers: list[float] = []
    total_nodes = 0
    t_start = time.perf_counter()
    status, message = SolveStatus.ITERATION_LIMIT, f"iteration limit ({max_iter}) reached"
    it = 0

    def remaining() -> float:
        return budget - (time.perf_counter() - t_start)

    def offer(x: FloatArray) -> None:
        nonlocal upper, best_x
        val = model.objective_value(x)
        if val < upper:
            upper, best_x = val, np.array(x)

    def cut_at(x: FloatArray, t: FloatArray | None) -> int:
        """Tangents at ``L x`` on the rows whose epigraph is short (all rows when ``t`` is None)."""
        y = L @ x
        if t is None:
            rows = np.arange(r)
        else:
            # a row short by less than tol / (2r) cannot matter: together they move U - D by tol / 2
            slack = max(tol, rel_tol * abs(upper) if math.isfinite(upper) else 0.0) / (2.0 * r)
            rows = np.flatnonzero(y**2 - t > slack)
        return add_cuts(rows, y[rows])

    while it < max_iter:
        if remaining() <= 0:
            status, message = SolveStatus.TIME_LIMIT, "time limit reached between iterations"
            break
        it += 1
        warm = None if best_x is None else np.concatenate([best_x, (L @ best_x) ** 2])
        left = remaining()
        res = master.solve(
            time_limit=None if math.isinf(left) else left,
            mip_rel_gap=rel_tol / 4.0,
            mip_abs_gap=tol / 4.0,
            node_limit=node_limit,
            warm_start=warm,
        )
        total_nodes += res.nodes
        if res.status is SolveStatus.INFEASIBLE:
            status, message = SolveStatus.INFEASIBLE, "the constraints are infeasible (the master MILP is)"
            break
        if res.status in (SolveStatus.UNBOUNDED, SolveStatus.INFEASIBLE_OR_UNBOUNDED):
            if unbounded_rows.size == 0 or scale > 1e8:
                raise SolverError(
                    "the outer approximation stays unbounded; give the columns of the quadratic finite bounds "
                    "(`col_lower`/`col_upper`) or check that the problem is bounded."
                )
            scale *= 100.0
            n_cuts += add_cuts(unbounded_rows, np.full(unbounded_rows.size, scale))
            n_cuts += add_cuts(unbounded_rows, np.full(unbounded_rows.size, -scale))
            continue
        if math.isfinite(res.dual_bound):
            lower = max(lower, res.dual_bound)
        if res.x is not None:
            xbar = res.x[:n]
            offer(xbar)
            if sub is not None:
                fixed = np.round(xbar[ints])
                sub.set_col_bounds(ints, fixed, fixed)
                left = remaining()
                qp = sub.solve(time_limit=None if math.isinf(left) or left <= 0 else left)
                if qp.x is not None and qp.status is SolveStatus.OPTIMAL:
                    offer(qp.x)
                    n_cuts += cut_at(qp.x, None)
        uppers.append(upper)
        lowers.append(lower)
        # without an incumbent the relative tolerance is inf * rel_tol: nothing is closed
        if math.isfinite(upper) and upper - lower <= max(tol, rel_tol * abs(upper)):
            status, message = SolveStatus.OPTIMAL, "upper and lower bounds met"
            break
        if res.status is not SolveStatus.OPTIMAL or res.x is None:
            status, message = res.status, f"a master MILP stopped: {res.message}"
            break
        added = cut_at(res.x[:n], res.x[n:])
        n_cuts += added
        if added == 0 and sub is None:
            # The epigraphs are tight at the master's optimum, so what is left of U - D is the
            # master's own gap, which no cut can close.
            status, message = SolveStatus.GAP_LIMIT, "epigraphs tight at the master optimum; the MILP gap remains"
            break
    elapsed = time.perf_counter() - t_start
    objective = upper if best_x is not None else None
    if status is SolveStatus.INFEASIBLE:
        best_x, objective, lower = None, None, math.inf
    return MILPResult(
        status=status,
        x=best_x,
        objective=objective,
        dual_bound=lower,
        gap=relative_gap(objective, lower, "min"),
        nodes=total_nodes,
        time=elapsed,
        basis="incumbent" if status is SolveStatus.OPTIMAL else "dual_bound",
        sense="min",
        backend="highs-oa",
        iterations=it,
        message=message,
        info={"upper_bounds": tuple(uppers), "lower_bounds": tuple(lowers), "cuts": n_cuts, "epigraphs": r},
    )


def solve_miqp(model: MILPModel, **options: Any) -> MILPResult:
    """Solve a convex quadratic model: HiGHS QP when it has no integers, else :func:`solve_miqp_oa`.

    Keyword arguments go to the chosen function.
    """
    if not isinstance(model, MILPModel):
        raise TypeError(f"`model` must be a MILPModel; got {type(model).__name__}.")
    if not model.is_mip:
        allowed = {"time_limit", "options", "psd_tol"}
        unknown = set(options) - allowed
        if unknown:
            raise TypeError(
                f"solve_miqp() of a continuous QP got unexpected keyword argument(s): {', '.join(sorted(unknown))}."
            )
        return solve_qp(model, **options)
    return solve_miqp_oa(model, **options)


def solve_qp(
    model: MILPModel,
    *,
    time_limit: float | None = None,
    options: Mapping[str, Any] | None = None,
    psd_tol: float = tol.PSD,
) -> MILPResult:
    r"""Solve a continuous convex QP :math:`\min c^\top x + x^\top P x` with HiGHS's QP solver.

    The model must have no integer columns (HiGHS would refuse an MIQP); ``P`` is checked
    to be positive semidefinite first.
    """
    if not isinstance(model, MILPModel):
        raise TypeError(f"`model` must be a MILPModel; got {type(model).__name__}.")
    if model.is_mip:
        raise ValidationError(
            f"solve_qp takes a continuous QP; this model has {model.n_integer} integer columns. Use solve_miqp_oa."
        )
    if model.P is not None:
        factor_quadratic(model.P, psd_tol)
    return HighsSolver(model, options).solve(time_limit=time_limit)
