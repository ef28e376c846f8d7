"""LP-based branch and bound on a :class:`~milpreach.solvers.highs.HighsSolver`'s model.

For the small MILPs of ReLU encodings (a handful of unstable neurons), HiGHS's MIP solver
spends far longer per call in set-up, presolve and root work than an LP re-solve costs;
branching on the binaries over warm-started HiGHS LPs closes them in a few LPs.
"""

from __future__ import annotations

import heapq
import math
import time
from collections.abc import Callable
from typing import Any

import highspy
import numpy as np
from numpy.typing import ArrayLike

from milpreach.core import tolerances as tol
from milpreach.core.validation import FloatArray, check_nonneg_float, check_positive_float, check_positive_int
from milpreach.milp.result import MILPResult, Sense, relative_gap
from milpreach.milp.status import SolveStatus
from milpreach.solvers.highs import HighsSolver

__all__ = ["Branching", "Heuristic", "branch_and_bound"]

_INT_TOL = tol.INTEGRALITY

#: A primal heuristic: from a node's LP point, a feasible point of the MILP and its objective
#: value (in the model's own sense, offset included), or None when it finds none.
Heuristic = Callable[[FloatArray], "tuple[float, FloatArray] | None"]
#: A branching score: from a node's LP point and row duals, a score per column (only
#: integer ones are read).
Branching = Callable[[FloatArray, FloatArray], ArrayLike]


class _LPFailed(Exception):
    """A node LP ended neither optimal nor infeasible; the caller falls back to HiGHS's MIP."""


def branch_and_bound(
    solver: HighsSolver,
    objective: ArrayLike | None = None,
    *,
    sense: Sense = "min",
    time_limit: float | None = None,
    mip_rel_gap: float = 1e-6,
    mip_abs_gap: float = 1e-7,
    node_limit: int | None = None,
    warm_start: ArrayLike | None = None,
    heuristic: Heuristic | None = None,
    branching: Branching | None = None,
) -> MILPResult:
    r"""Solve the solver's current MILP by best-first branch and bound over HiGHS LPs.

    Every node is the LP relaxation with some integer columns' bounds tightened; a node
    whose LP bound cannot beat the incumbent by more than the gap tolerance is pruned, a
    fractional integer column is split into :math:`x_j \le \lfloor v \rfloor` and
    :math:`x_j \ge \lceil v \rceil`. An integral LP point is re-solved with its integers
    fixed, so every incumbent is an exact LP vertex of the MILP. The dual bound is the
    smallest bound of an open node (or the incumbent), so a stop at a limit still returns a
    proven bound (Land and Doig, 1960).

    Parameters
    ----------
    solver : HighsSolver
        Its model, objective and column bounds as they stand; the column bounds are
        restored afterwards (the integrality is the solver's own, pushed to HiGHS again by
        its next MIP solve).
    objective : array_like, shape ``(n_cols,)``, optional
        New linear objective (kept afterwards, as :meth:`HighsSolver.solve` does).
    sense : {"min", "max"}
    time_limit : float, optional
        Seconds, checked between LPs (each LP runs to its end: they are small); on expiry
        the result is ``TIME_LIMIT`` with its dual bound.
    mip_rel_gap, mip_abs_gap : float
        Stop when ``incumbent - bound <= max(abs_gap, rel_gap * |incumbent|)``.
    node_limit : int, optional
        At most this many LPs after the root; ``NODE_LIMIT`` beyond.
    warm_start : array_like, shape ``(n_cols,)``, optional
        Its integer part, rounded and fixed, is tried first as an incumbent (with a
        ``heuristic``: the heuristic's point from it, no LP).
    heuristic : callable, optional
        ``heuristic(x) -> (value, point) | None``, called on every node's LP point: a
        feasible point of the MILP and its objective value, offered as an incumbent (for a
        ReLU encoding, the forward pass of the LP point's inputs: a trajectory, so always
        feasible). Trusted: a point it returns must be feasible, and is kept as it is
        (return a fresh array).
    branching : callable, optional
        ``branching(x, row_duals) -> scores``, shape ``(n_cols,)``, from a node's LP
        point and row duals: the node branches on the fractional integer column of
        highest positive score (for a ReLU encoding, how far the LP's output exceeds the
        ReLU of its pre-activation, weighted by the duals of its relaxed rows). Without
        one, or when no fractional column scores > 0, on the most fractional column.

    Returns
    -------
    MILPResult
        ``backend="highs-bnb"``, ``nodes`` = LPs solved. ``ERROR`` (no bound proven) when an
        LP fails numerically: solve that model with :meth:`HighsSolver.solve` instead.
    """
    tl = math.inf if time_limit is None else check_positive_float("time_limit", time_limit)
    rel = check_nonneg_float("mip_rel_gap", mip_rel_gap)
    abs_ = check_nonneg_float("mip_abs_gap", mip_abs_gap)
    max_nodes = math.inf if node_limit is None else check_positive_int("node_limit", node_limit)
    if objective is not None:
        solver.set_objective(objective, 0.0, sense)
    h = solver._h
    maximize = h.getObjectiveSense()[1] == highspy.ObjSense.kMaximize
    out_sense: Sense = "max" if maximize else "min"
    sign = -1.0 if maximize else 1.0  # work with  sign * objective  to be minimized

    ints = solver._integer_columns()
    n_int = int(ints.size)
    lo0 = solver._col_lower[ints].copy()
    hi0 = solver._col_upper[ints].copy()
    solver._use_relaxation()  # kept relaxed afterwards: a MIP solve restores integrality itself
    h.setOptionValue("time_limit", math.inf)  # a limit left by an earlier solve must not cut an LP short
    # Node LPs re-solve from the previous basis, where HiGHS skips presolve anyway; off, it is
    # skipped on the first LP of a fresh model too, where it costs a large part of the LP.
    presolve = h.getOptionValue("presolve")[1]
    h.setOptionValue("presolve", "off")
    t0 = time.perf_counter()
    lps = 0
    optimal, infeasible = highspy.HighsModelStatus.kOptimal, highspy.HighsModelStatus.kInfeasible
    want_duals = branching is not None
    no_duals = np.zeros(0)

    def lp(lo: FloatArray, hi: FloatArray) -> tuple[float, FloatArray, FloatArray] | None:
        """The LP with the integer columns in [lo, hi]: (sign * value, x, row duals) or None if infeasible."""
        nonlocal lps
        lps += 1
        h.changeColsBounds(n_int, ints, lo, hi)
        h.run()
        status = h.getModelStatus()
        if status != optimal:
            if status == infeasible:
                return None
            raise _LPFailed(h.modelStatusToString(status))
        sol = h.getSolution()
        duals = np.array(sol.row_dual) if want_duals else no_duals
        return sign * float(h.getObjectiveValue()), np.array(sol.col_value), duals

    best_val = math.inf
    best_x: FloatArray | None = None
    status = SolveStatus.OPTIMAL
    message = "branch and bound closed"
    open_nodes: list[tuple[float, int, FloatArray, FloatArray]] = []
    pending: dict[int, tuple[FloatArray, FloatArray]] = {}  # LP point and row duals of each open node, by key

    def cutoff() -> float:
        """Nodes whose bound reaches this cannot improve on the incumbent by more than the gap."""
        return best_val - max(abs_, rel * abs(best_val)) if best_val < math.inf else math.inf

    def offer(x: FloatArray) -> None:
        nonlocal best_val, best_x
        if heuristic is None:
            return
        got = heuristic(x)
        if got is not None and sign * got[0] < best_val:
            best_val, best_x = sign * float(got[0]), got[1]

    try:
        if warm_start is not None and n_int:
            ws = np.asarray(warm_start, dtype=np.float64).reshape(-1)
            if ws.shape == (solver.n_cols,):
                if heuristic is not None:
                    offer(ws)
                else:
                    fixed = np.clip(np.round(ws[ints]), lo0, hi0)
                    got = lp(fixed, fixed)
                    if got is not None:
                        best_val, best_x = got[0], got[1]
                        best_x[ints] = fixed
        root = lp(lo0, hi0)
        if root is not None:
            offer(root[1])
            heapq.heappush(open_nodes, (root[0], 0, lo0, hi0))
            pending[0] = (root[1], root[2])
        counter = 1
        while open_nodes:
            bound, key, lo, hi = open_nodes[0]
            if bound >= cutoff():
                break  # no open node can improve on the incumbent by more than the gap
            if lps > max_nodes:
                status, message = SolveStatus.NODE_LIMIT, f"node limit {node_limit} reached"
                break
            if time.perf_counter() - t0 > tl:
                status, message = SolveStatus.TIME_LIMIT, f"time limit {time_limit} s reached"
                break
            heapq.heappop(open_nodes)
            x, duals = pending.pop(key)
            v = x[ints]
            frac = np.abs(v - np.round(v))
            j = int(np.argmax(frac)) if n_int else -1
            if j < 0 or frac[j] <= _INT_TOL:
                fixed = np.clip(np.round(v), lo, hi)
                got = (bound, x, duals) if not frac.any() else lp(fixed, fixed)
                if got is not None and got[0] < best_val:
                    best_val, best_x = got[0], got[1]
                    best_x[ints] = fixed  # columns fixed at lo = hi: their value is the bound
                continue
            if branching is not None:
                score = np.asarray(branching(x, duals), dtype=np.float64)[ints]
                score[frac <= _INT_TOL] = -np.inf
                k = int(np.argmax(score))
                if score[k] > 0.0:
                    j = k
            for child_lo, child_hi in _children(lo, hi, j, v[j]):
                if bound >= cutoff():
                    break  # the first child's heuristic point closed this node: no LP for the second
                got = lp(child_lo, child_hi)
                if got is None or got[0] >= cutoff():
                    # pruned; a heuristic point of this node could not beat its LP bound either
                    continue
                offer(got[1])
                if got[0] >= cutoff():
                    continue
                heapq.heappush(open_nodes, (got[0], counter, child_lo, child_hi))
                pending[counter] = (got[1], got[2])
                counter += 1
    except _LPFailed as exc:
        status, message = SolveStatus.ERROR, f"a node LP ended with status {exc}"
    finally:
        h.changeColsBounds(n_int, ints, lo0, hi0)
        h.setOptionValue("presolve", presolve)
    elapsed = time.perf_counter() - t0
    return _result(status, message, best_val, best_x, open_nodes, sign, out_sense, lps, elapsed)


def _children(lo: FloatArray, hi: FloatArray, j: int, value: float) -> tuple[tuple[FloatArray, FloatArray], ...]:
    down_hi = hi.copy()
    down_hi[j] = math.floor(value)
    up_lo = lo.copy()
    up_lo[j] = math.ceil(value)
    return (lo, down_hi), (up_lo, hi)


def _result(
    status: SolveStatus,
    message: str,
    best_val: float,
    best_x: FloatArray | None,
    open_nodes: list[tuple[float, int, Any, Any]],
    sign: float,
    sense: Sense,
    lps: int,
    elapsed: float,
) -> MILPResult:
    if status is SolveStatus.ERROR:
        dual = -math.inf
    else:
        dual = min([best_val, *(node[0] for node in open_nodes)])
    if status is SolveStatus.OPTIMAL and best_x is None:
        status, message = SolveStatus.INFEASIBLE, "every node LP is infeasible"
        dual = math.inf
    objective = None if best_x is None else sign * best_val
    dual_out = sign * dual
    return MILPResult(
        status=status,
        x=best_x,
        objective=objective,
        dual_bound=dual_out,
        gap=relative_gap(objective, dual_out, sense),
        nodes=lps,
        time=elapsed,
        basis="incumbent" if status is SolveStatus.OPTIMAL else "dual_bound",
        sense=sense,
        backend="highs-bnb",
        message=message,
    )
