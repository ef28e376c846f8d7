r"""Exact reachability: the hull of every reachable state by MILP (``reach(method="exact")``).

For each step ``k`` and coordinate ``j``, :math:`\min` and :math:`\max` of
:math:`x_k[j]` over ONE big-M encoding of the horizon, built once and re-solved.
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from milpreach._validation import FloatArray, check_nonneg_float, check_positive_float
from milpreach.bounds.reach import ReachResult
from milpreach.encoders.bigm import DEFAULT_BIG_M_LIMIT
from milpreach.encoders.encoding import Encoding, encode
from milpreach.errors import SolverError, ValidationError
from milpreach.nndm import NNDM
from milpreach.sets import Box
from milpreach.solvers.result import MILPResult
from milpreach.solvers.status import SolveStatus

__all__ = ["check_solution", "reach_exact"]

#: HiGHS options of the exact reach MILPs. HiGHS's solutions are usually vertices and
#: re-simulate to ~1e-15, but its default tolerances would allow a binary at 1e-6, which
#: bends a ReLU by up to big-M * 1e-6; held 1000x tighter, the 1e-6 re-check stays
#: meaningful for big-M constants up to ~1e3 (measured: no slower on these models).
_EXACT_OPTIONS: dict[str, Any] = {
    "mip_feasibility_tolerance": 1e-9,
    "primal_feasibility_tolerance": 1e-9,
}


#: Statuses after which a MILP is solved once more, without the warm start.
_RETRY = frozenset({SolveStatus.ERROR, SolveStatus.UNKNOWN, SolveStatus.NOT_SOLVED})


def check_solution(enc: Encoding, x: Any, *, upto: int | None = None, tol: float = 1e-6) -> float:
    """Re-simulate a solution's inputs and compare with its encoded states; raise when they differ.

    Parameters
    ----------
    enc : Encoding
    x : array_like, shape ``(n_cols,)``
        A solution of ``enc.model`` (binaries at steps ``>= upto`` may be relaxed).
    upto : int, optional
        Compare ``x_0..x_upto`` (all states when None).
    tol : float
        Largest allowed ``|encoded - simulated|``, scaled by ``max(1, |x|)``.

    Returns
    -------
    float
        The largest scaled difference.

    Raises
    ------
    SolverError
        When the encoded states differ from ``NNDM.rollout`` of the solution's inputs.
    """
    upto = enc.horizon if upto is None else upto
    sim = enc.simulate(x)[: upto + 1]
    got = enc.states(x)[: upto + 1]
    scale = max(1.0, float(np.abs(sim).max()))
    err = float(np.abs(got - sim).max()) / scale
    if err > tol:
        k, j = (int(i) for i in np.unravel_index(np.argmax(np.abs(got - sim)), got.shape))
        raise SolverError(
            f"the MILP solution does not re-simulate: encoded x_{k}[{j}] = {got[k, j]:.9g} but NNDM.rollout "
            f"of its inputs gives {sim[k, j]:.9g} (scaled difference {err:.3g} > tol = {tol:.3g}). "
            "The encoding or its bounds are wrong, or the solver tolerances are too loose."
        )
    return err


def _clip_dual(res: MILPResult, sense: str, col_lo: float, col_hi: float) -> float:
    """The sound bound of one coordinate: the dual bound, never looser than the relaxed column bound."""
    if sense == "min":
        d = res.dual_bound if math.isfinite(res.dual_bound) else -math.inf
        return max(d, col_lo)
    d = res.dual_bound if math.isfinite(res.dual_bound) else math.inf
    return min(d, col_hi)


def reach_exact(
    dyn: NNDM,
    x0: Box,
    controls: Sequence[Box],
    *,
    time_limit: float | None = None,
    bounds: str | Mapping[Any, Any] = "crown",
    mip_rel_gap: float = 1e-6,
    mip_abs_gap: float = 1e-7,
    node_limit: int | None = None,
    warm_start: bool = True,
    recheck: bool = True,
    recheck_tol: float = 1e-6,
    big_m_limit: float = DEFAULT_BIG_M_LIMIT,
    options: Mapping[str, Any] | None = None,
    milp_method: str = "auto",
) -> ReachResult:
    r"""The box hull of the states reachable from ``x0`` under ``u_i + w_i`` in ``controls[i]``.

    One big-M encoding of the whole horizon (:func:`~milpreach.encoders.encode`) is
    built once and handed to HiGHS once; then for each step ``k`` and coordinate ``j``
    the objective is changed to :math:`\pm x_k[j]` and the model re-solved:

    .. math::
        \underline r_{k,j} = \min\{x_k[j]\}, \qquad \overline r_{k,j} = \max\{x_k[j]\}
        \quad \text{over the encoding.}

    While ``x_k`` is optimized, the binaries of steps ``>= k`` are relaxed to [0, 1]: those
    steps cannot restrict ``x_k`` (every ``x_k`` has a continuation, inside its sound
    bounds), so the optimum is unchanged and the MILP smaller. Steps are solved from the
    last to the first so that every earlier solution is a feasible warm start.

    Parameters
    ----------
    dyn : NNDM
    x0 : Box
    controls : sequence of Box
        The box each ``u_i + w_i`` ranges over, one per step (the horizon is its length).
    time_limit : float, optional
        Seconds for EACH MILP (there are ``2 * n_x * N``). A MILP stopped by it
        contributes its dual bound (still sound), never its incumbent.
    bounds : str or mapping
        Pre-activation bounds for the big-M constants (see :func:`encode`).
    mip_rel_gap, mip_abs_gap : float
        HiGHS gap tolerances of each MILP; the box is at most this far outside the
        exact hull.
    node_limit : int, optional
        Node limit of each MILP.
    warm_start : bool
        Start each MILP from the best solution found so far for its objective.
    recheck : bool
        Re-simulate every solution's inputs with ``NNDM.rollout`` and require its encoded
        states to match (within ``recheck_tol``, scaled by ``max(1, |x|)``); a mismatch
        raises :class:`~milpreach.errors.SolverError`.
    big_m_limit : float
        See :func:`encode`.
    options : mapping, optional
        Raw HiGHS options (override the tight feasibility tolerances used by default).
    milp_method : {"auto", "mip", "bnb"}
        How each MILP is solved (see :meth:`~milpreach.solvers.highs.HighsSolver.solve`):
        ``"auto"`` branches over HiGHS LPs first and hands hard MILPs to HiGHS's MIP.

    Returns
    -------
    ReachResult
        ``boxes`` from the dual bounds (clipped to the relaxed bounds): a proven outer
        bound, so ``sound`` is True. ``info``:

        - ``"exact"``: True when every MILP closed (the boxes are the exact hull up to
          the gap tolerances);
        - ``"basis"``: ``"dual_bound"``;
        - ``"inner_boxes"``: the boxes spanned by the re-simulated optimal trajectories
          (every point of their extremes is reached by a real trajectory), or None when
          some MILP found no incumbent;
        - ``"status"``, ``"gap"``, ``"nodes"``: arrays ``(k, n_x, 2)`` (min, max);
        - ``"witnesses"``: ``{(k, j, "min"|"max"): (x0, us)}`` of the incumbents;
        - ``"encoding"``: the :class:`EncodingStats`; ``"solve_time"``, ``"build_time"``;
          ``"recheck_error"``: the largest scaled re-simulation difference.
    """
    tl = None if time_limit is None else check_positive_float("time_limit", time_limit)
    rel_gap = check_nonneg_float("mip_rel_gap", mip_rel_gap)
    abs_gap = check_nonneg_float("mip_abs_gap", mip_abs_gap)
    rtol = check_nonneg_float("recheck_tol", recheck_tol)
    t0 = time.perf_counter()
    if isinstance(controls, Box):
        raise ValidationError(
            "`controls` must be a sequence of Box, one per step; got a single Box. Pass [box] * horizon."
        )
    ctrl = list(controls)
    enc = encode(dyn, len(ctrl), x0, ctrl, bounds=bounds, big_m_limit=big_m_limit)
    solver = enc.to_highs({**_EXACT_OPTIONS, **(options or {})})
    build_time = time.perf_counter() - t0

    N, nx = enc.horizon, dyn.state_dim
    delta_by_step = [enc.step_columns("delta", i, i) for i in range(N)]
    col_lo, col_hi = enc.model.col_lower, enc.model.col_upper
    center = enc.assignment(enc.x0.center, np.stack([U.center for U in enc.controls]))
    pool: list[FloatArray] = [center]

    lower = np.empty((N, nx))
    upper = np.empty((N, nx))
    inner_lo = np.full((N, nx), np.nan)
    inner_hi = np.full((N, nx), np.nan)
    status = np.empty((N, nx, 2), dtype=object)
    gap = np.full((N, nx, 2), np.inf)
    nodes = np.zeros((N, nx, 2), dtype=np.int64)
    witnesses: dict[tuple[int, int, str], tuple[FloatArray, FloatArray]] = {}
    recheck_error = 0.0
    solve_time = 0.0
    for k in range(N, 0, -1):
        for i in range(N):
            if delta_by_step[i].size:
                solver.set_integrality(delta_by_step[i], i < k)
        cols = enc.state_columns(k)
        for j in range(nx):
            c = np.zeros(enc.model.n_cols)
            c[cols[j]] = 1.0
            for side, sense in enumerate(("min", "max")):
                start = None
                if warm_start:
                    values = np.array([p[cols[j]] for p in pool])
                    start = pool[int(np.argmin(values) if sense == "min" else np.argmax(values))]
                res = solver.solve(
                    c,
                    sense=sense,  # type: ignore[arg-type]
                    time_limit=tl,
                    mip_rel_gap=rel_gap,
                    mip_abs_gap=abs_gap,
                    node_limit=node_limit,
                    warm_start=start,
                    method=milp_method,
                )
                solve_time += res.time
                if res.status in _RETRY:
                    # HiGHS can fail numerically (seen: kSolveError on a warm-started DubinsCar
                    # MILP); one cold retry usually closes it. If it does not, the bound below
                    # falls back to the relaxed column bound, which is sound.
                    res = solver.solve(
                        c,
                        sense=sense,  # type: ignore[arg-type]
                        time_limit=tl,
                        mip_rel_gap=rel_gap,
                        mip_abs_gap=abs_gap,
                        node_limit=node_limit,
                    )
                    solve_time += res.time
                if res.status is SolveStatus.INFEASIBLE:
                    raise SolverError(
                        f"HiGHS reports the encoding infeasible while optimizing x_{k}[{j}] ({sense}); "
                        "a sound encoding always has a trajectory. Check the bounds passed to `bounds`."
                    )
                status[k - 1, j, side] = res.status
                gap[k - 1, j, side] = res.gap
                nodes[k - 1, j, side] = res.nodes
                bound = _clip_dual(res, sense, float(col_lo[cols[j]]), float(col_hi[cols[j]]))
                (lower if sense == "min" else upper)[k - 1, j] = bound
                if res.x is not None:
                    if recheck:
                        recheck_error = max(recheck_error, check_solution(enc, res.x, upto=k, tol=rtol))
                    x0_w, us_w, ws_w = enc.inputs(res.x)
                    reached = dyn.rollout(x0_w, us_w, ws_w)[k, j]
                    (inner_lo if sense == "min" else inner_hi)[k - 1, j] = reached
                    witnesses[(k, j, sense)] = (x0_w, us_w + ws_w)
                    pool.append(np.array(res.x))
    lo, hi = np.minimum(lower, upper), np.maximum(lower, upper)
    boxes = tuple(Box._trusted(lo[k], hi[k]) for k in range(N))
    have_inner = not (np.isnan(inner_lo).any() or np.isnan(inner_hi).any())
    inner = (
        tuple(
            Box._trusted(np.minimum(inner_lo[k], inner_hi[k]), np.maximum(inner_lo[k], inner_hi[k])) for k in range(N)
        )
        if have_inner
        else None
    )
    closed = bool(all(s is SolveStatus.OPTIMAL for s in status.flat))
    info: dict[str, Any] = {
        "exact": closed,
        "basis": "dual_bound",
        "inner_boxes": inner,
        "status": status,
        "gap": gap,
        "nodes": nodes,
        "witnesses": witnesses,
        "encoding": enc.stats,
        "bounds": enc.stats.bounds,
        "build_time": build_time,
        "solve_time": solve_time,
        "recheck_error": recheck_error,
        "n_milps": 2 * nx * N,
    }
    return ReachResult("exact", boxes, None, sound=True, info=info)
