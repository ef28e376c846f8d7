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

from milpreach.bounds.reach import ReachResult, register_reach_method
from milpreach.core import tolerances
from milpreach.core.errors import SolverError, ValidationError
from milpreach.core.nndm import NNDM
from milpreach.core.sets import Box
from milpreach.core.validation import FloatArray, check_nonneg_float, check_positive_float
from milpreach.encoders.bigm import DEFAULT_BIG_M_LIMIT
from milpreach.encoders.condensed import CondensedEncoding, condense
from milpreach.encoders.encoding import Encoding, encode
from milpreach.milp.result import MILPResult
from milpreach.milp.status import SolveStatus
from milpreach.solvers.bnb import Branching
from milpreach.solvers.highs import EXACT_MILP_OPTIONS, HighsSolver

__all__ = ["check_condensed_solution", "check_solution", "reach_exact"]

# HiGHS options of the exact reach MILPs (binaries held tight enough to re-simulate).
_EXACT_OPTIONS = EXACT_MILP_OPTIONS


#: ``reach_exact(ideal_inputs=...)``: at 6 (up to 62 rows a neuron) the shipped DubinsCar's
#: one-step hull takes 16 LPs instead of 36; larger sets add rows faster than they cut LPs.
DEFAULT_IDEAL_INPUTS = 6

#: Statuses after which a MILP is solved once more, without the warm start.
_RETRY = frozenset({SolveStatus.ERROR, SolveStatus.UNKNOWN, SolveStatus.NOT_SOLVED})


def check_solution(enc: Encoding, x: Any, *, upto: int | None = None, tol: float = tolerances.RESIMULATION) -> float:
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
    return _compare_states(enc.states(x)[: upto + 1], enc.simulate(x)[: upto + 1], tol)


def _compare_states(got: FloatArray, sim: FloatArray, tol: float) -> float:
    """Largest scaled ``|got - sim|`` of two trajectories; SolverError above ``tol``."""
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


def check_condensed_solution(
    ce: CondensedEncoding,
    y: Any,
    *,
    upto: int | None = None,
    tol: float = tolerances.RESIMULATION,
    simulated: Any = None,
) -> float:
    """:func:`check_solution` for a :class:`~milpreach.encoders.condensed.CondensedEncoding` point.

    The point must satisfy the condensed model's rows, bounds and integrality (within
    ``tol``, scaled by ``max(1, |y|)``), and its encoded states (the model's affine
    expressions of ``x_k``) must match ``NNDM.rollout`` of its inputs (``simulated``, when
    the caller has it already). Returns the largest scaled state difference; raises
    :class:`~milpreach.core.errors.SolverError` otherwise.
    """
    upto = ce.horizon if upto is None else upto
    sim = ce.simulate(y) if simulated is None else np.asarray(simulated, dtype=np.float64)
    err = _compare_states(ce.states(y)[: upto + 1], sim[: upto + 1], tol)
    viol = ce.violation(y, upto) / max(1.0, float(np.abs(np.asarray(y)).max()))
    if viol > tol:
        raise SolverError(
            f"the MILP solution violates the condensed encoding by {viol:.3g} (scaled, > tol = {tol:.3g}): "
            "the encoding disagrees with the network's forward pass."
        )
    return err


class _Exact:
    """What :func:`reach_exact` needs from either encoding: the model, objectives, re-checks."""

    def __init__(self, enc: Encoding | CondensedEncoding, options: Mapping[str, Any]) -> None:
        self.enc = enc
        self.solver = HighsSolver(enc.model, options)
        self.n_cols = enc.model.n_cols
        N = enc.horizon
        if isinstance(enc, CondensedEncoding):
            step = enc.neurons[:, 0]
            self.deltas = [enc.delta_cols[step == i] for i in range(N)]
            owned = enc.row_neuron >= 0
            self._owned = (owned, enc.row_neuron[owned])  # rows bounding a neuron from above, and its index
        else:
            self.deltas = [enc.step_columns("delta", i, i) for i in range(N)]

    def objective(self, k: int, j: int) -> tuple[FloatArray, float]:
        """``(c, offset)`` with ``x_k[j] = c @ y + offset`` (``k``, ``j`` in range: the caller's loop)."""
        enc = self.enc
        if isinstance(enc, CondensedEncoding):
            return enc.state_A[k, j], float(enc.state_b[k, j])
        return enc.state_objective(k, j), 0.0

    def inputs(self, x: FloatArray) -> tuple[FloatArray, FloatArray]:
        """``(x0, u_i + w_i)`` of a solution."""
        enc = self.enc
        if isinstance(enc, CondensedEncoding):
            return enc.inputs(x)
        x0, us, ws = enc.inputs(x)
        return x0, us + ws

    def forward(self, x: FloatArray) -> FloatArray:
        """The column vector of the trajectory of a solution's inputs (a feasible point)."""
        enc = self.enc
        if isinstance(enc, CondensedEncoding):
            return enc._forward(enc._input_vector(x))  # forward_from without its conversion: runs per node LP
        return self.assignment(*self.inputs(x))

    def branching(self, c: FloatArray) -> Branching | None:
        """Branching scores for objective ``c`` (the condensed encoding only): how far each
        unstable ReLU's LP output exceeds the ReLU of its pre-activation, times the duals of
        the rows that bound it from above (what the LP gains from relaxing it), plus a little
        of the objective's own weight on it to break ties. It needs fewer LPs than the most
        fractional binary (benchmarks/README.md, "Design measurements").
        """
        enc = self.enc
        if not isinstance(enc, CondensedEncoding) or enc.n_binaries == 0:
            return None
        w = np.abs(c[enc.z_cols])
        tie = 1e-3 * w + 1e-9 * (float(w.max()) if w.max() > 0 else 1.0)
        pre_A, pre_b, zc, dc, n, m = enc.pre_A, enc.pre_b, enc.z_cols, enc.delta_cols, self.n_cols, enc.n_binaries
        owned, owner = self._owned

        def score(x: FloatArray, duals: FloatArray) -> FloatArray:
            out = np.zeros(n)
            if duals.size:
                weight = np.bincount(owner, np.abs(duals[owned]), minlength=m) + tie
            else:
                weight = w + tie
            out[dc] = (x[zc] - np.maximum(pre_A @ x + pre_b, 0.0)) * weight
            return out

        return score

    def assignment(self, x0: FloatArray, us: FloatArray) -> FloatArray:
        enc = self.enc
        if isinstance(enc, CondensedEncoding):
            return enc.assignment(x0, us)
        # clipped: HiGHS may leave an input a rounding error outside its box
        x0c = np.clip(x0, enc.x0.lower, enc.x0.upper)
        usc = np.stack([np.clip(u, c.lower, c.upper) for u, c in zip(us, enc.controls, strict=True)])
        return enc.assignment(x0c, usc)

    def states(self, x: FloatArray) -> FloatArray:
        """Encoded states ``(N + 1, n_x)`` of a column vector (trusted: the solver's own)."""
        enc = self.enc
        if isinstance(enc, CondensedEncoding):
            return enc.state_A @ x + enc.state_b  # called on every node's point: no re-validation
        return enc.states(x)

    def check(self, x: FloatArray, sim: FloatArray, upto: int, tol: float) -> float:
        """Re-check a solution against ``sim``, the rollout of its inputs."""
        enc = self.enc
        if isinstance(enc, CondensedEncoding):
            return check_condensed_solution(enc, x, upto=upto, tol=tol, simulated=sim)
        return _compare_states(enc.states(x)[: upto + 1], sim[: upto + 1], tol)

    def check_all(self, xs: list[FloatArray], sims: FloatArray, uptos: list[int], tol: float) -> float:
        """:meth:`check` of every solution, batched for the condensed encoding: the largest
        scaled state difference; a solution that fails is re-checked alone for its message."""
        enc = self.enc
        if not isinstance(enc, CondensedEncoding):
            return max(self.check(x, sim, k, tol) for x, sim, k in zip(xs, sims, uptos, strict=True))
        Y = np.stack(xs)  # (S, n)
        got = np.einsum("kjn,sn->skj", enc.state_A, Y) + enc.state_b  # (S, N + 1, n_x)
        upto = np.asarray(uptos)
        k_of = np.arange(enc.horizon + 1)
        compared = k_of[None, :] <= upto[:, None]  # (S, N + 1): the states each solution fixes
        scale = np.maximum(1.0, np.abs(np.where(compared[:, :, None], sims, 0.0)).max(axis=(1, 2)))
        err = np.where(compared[:, :, None], np.abs(got - sims), 0.0).max(axis=(1, 2)) / scale
        viol = enc._violations(Y, upto) / np.maximum(1.0, np.abs(Y).max(axis=1))
        for i in np.flatnonzero((err > tol) | (viol > tol)):
            check_condensed_solution(enc, xs[i], upto=uptos[i], tol=tol, simulated=sims[i])  # raises
        return float(err.max())

    def relaxed_box(self, k: int) -> tuple[FloatArray, FloatArray]:
        """A sound relaxed box of ``x_k`` (the full encoding's column bounds)."""
        enc = self.enc
        if isinstance(enc, CondensedEncoding):
            return enc.state_box(k)
        box = enc.state_bounds(k)
        return box.lower, box.upper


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
    recheck_tol: float = tolerances.RESIMULATION,
    big_m_limit: float = DEFAULT_BIG_M_LIMIT,
    options: Mapping[str, Any] | None = None,
    milp_method: str = "auto",
    condensed: bool = True,
    ideal_inputs: int = DEFAULT_IDEAL_INPUTS,
) -> ReachResult:
    r"""The box hull of the states reachable from ``x0`` under ``u_i + w_i`` in ``controls[i]``.

    One big-M encoding of the whole horizon is built once and handed to HiGHS once; then
    for each step ``k`` and coordinate ``j`` the objective is changed to
    :math:`\pm x_k[j]` and the model re-solved:

    .. math::
        \underline r_{k,j} = \min\{x_k[j]\}, \qquad \overline r_{k,j} = \max\{x_k[j]\}
        \quad \text{over the encoding.}

    By default the encoding is :func:`~milpreach.encoders.condensed.condense`'s: the
    big-M encoding of :func:`~milpreach.encoders.encode` with its equality rows and stable
    neurons substituted (same MILP, same LP relaxation, a fraction of the size). Every node
    LP's inputs are simulated forward, which gives a trajectory: a feasible point and the
    incumbent of the branch and bound (and, pooled over all solves, the warm start of the
    next objective).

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
        raises :class:`~milpreach.core.errors.SolverError`. On the condensed encoding the
        solution must also satisfy the model's rows.
    big_m_limit : float
        See :func:`encode`.
    options : mapping, optional
        Raw HiGHS options (override the tight feasibility tolerances used by default).
    milp_method : {"auto", "mip", "bnb"}
        How each MILP is solved (see :meth:`~milpreach.solvers.highs.HighsSolver.solve`):
        ``"auto"`` branches over HiGHS LPs first and hands hard MILPs to HiGHS's MIP.
    condensed : bool
        Solve the condensed encoding (default) or the full one of :func:`encode`.
    ideal_inputs : int
        With ``condensed``: neurons whose pre-activation depends on at most this many
        columns also get the ideal-formulation rows (see
        :class:`~milpreach.encoders.condensed.CondensedEncoding`); 0 for none.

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
        - ``"encoding"``: the :class:`EncodingStats` (of the model solved);
          ``"condensed"``: which encoding; ``"solve_time"``, ``"build_time"``;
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
    built: Encoding | CondensedEncoding
    if condensed:
        built = condense(dyn, len(ctrl), x0, ctrl, bounds=bounds, ideal_inputs=ideal_inputs, big_m_limit=big_m_limit)
    else:
        built = encode(dyn, len(ctrl), x0, ctrl, bounds=bounds, big_m_limit=big_m_limit)
    ex = _Exact(built, {**_EXACT_OPTIONS, **(options or {})})
    solver = ex.solver
    build_time = time.perf_counter() - t0

    N, nx = built.horizon, dyn.state_dim
    # The best known point for each objective (k, j, min | max): the warm starts. Every
    # trajectory met along the way is a candidate for all of them; ``best_id`` indexes
    # ``points`` (vectorized: this runs on every node LP's trajectory).
    best = np.stack([np.full((N + 1, nx), np.inf), np.full((N + 1, nx), -np.inf)])
    best_id = np.full((2, N + 1, nx), -1, dtype=np.intp)
    points: list[FloatArray] = []

    def remember(point: FloatArray, states: FloatArray) -> None:
        lo_better = states < best[0]
        hi_better = states > best[1]
        if lo_better.any() or hi_better.any():
            best[0][lo_better] = states[lo_better]
            best[1][hi_better] = states[hi_better]
            best_id[0][lo_better] = best_id[1][hi_better] = len(points)
            points.append(point)

    center = ex.assignment(built.x0.center, np.stack([U.center for U in built.controls]))
    remember(center, ex.states(center))
    objective: tuple[FloatArray, float] = (np.zeros(ex.n_cols), 0.0)
    start: FloatArray | None = None
    trajectory, states_of = ex.forward, ex.states

    def forward(x: FloatArray) -> tuple[float, FloatArray]:
        # The trajectory of the LP point's inputs: feasible, and a witness of its value.
        if start is not None and np.array_equal(x, start):
            point = start  # the warm start is such a trajectory already
        else:
            point = trajectory(x)
            remember(point, states_of(point))
        return float(objective[0] @ point) + objective[1], point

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
    open_bounds: list[tuple[int, int, str, MILPResult]] = []
    solutions: list[tuple[int, int, str, FloatArray]] = []
    for k in range(N, 0, -1):
        for i in range(N):
            if ex.deltas[i].size:
                solver.set_integrality(ex.deltas[i], i < k)
        for j in range(nx):
            c, off = ex.objective(k, j)
            objective = (c, off)
            branch = ex.branching(c)
            for side, sense in enumerate(("min", "max")):
                pid = best_id[side, k, j]
                start = points[pid] if warm_start and pid >= 0 else None
                # A new objective: the root LP starts from HiGHS's slack basis, which is
                # dual feasible for it, not from the last LP's optimum for another objective
                # (fewer simplex iterations at the root).
                solver.reset_basis()
                res = solver.solve(
                    c,
                    sense=sense,  # type: ignore[arg-type]
                    offset=off,
                    time_limit=tl,
                    mip_rel_gap=rel_gap,
                    mip_abs_gap=abs_gap,
                    node_limit=node_limit,
                    warm_start=start,
                    method=milp_method,
                    heuristic=forward,
                    branching=branch,
                )
                solve_time += res.time
                if res.status in _RETRY:
                    # HiGHS can fail numerically (seen: kSolveError on a warm-started DubinsCar
                    # MILP); one cold retry usually closes it. If it does not, the bound below
                    # falls back to the relaxed column bound, which is sound.
                    res = solver.solve(
                        c,
                        sense=sense,  # type: ignore[arg-type]
                        offset=off,
                        time_limit=tl,
                        mip_rel_gap=rel_gap,
                        mip_abs_gap=abs_gap,
                        node_limit=node_limit,
                        method="mip",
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
                if res.status is SolveStatus.OPTIMAL:
                    bound = res.dual_bound
                else:
                    bound = math.nan
                    open_bounds.append((k, j, sense, res))
                (lower if sense == "min" else upper)[k - 1, j] = bound
                if res.x is not None:
                    solutions.append((k, j, sense, res.x))  # read-only already
                    remember(solutions[-1][3], ex.states(res.x))
    if solutions:
        # Every solution re-simulated by NNDM.rollout (net.forward), in one batch.
        ins = [ex.inputs(x) for _, _, _, x in solutions]
        sims = dyn.rollout(np.stack([a for a, _ in ins]), np.stack([b for _, b in ins]))
        if recheck:
            recheck_error = ex.check_all([x for *_, x in solutions], sims, [k for k, *_ in solutions], rtol)
        for (k, j, sense, _), (x0_w, us_w), sim in zip(solutions, ins, sims, strict=True):
            (inner_lo if sense == "min" else inner_hi)[k - 1, j] = sim[k, j]
            witnesses[(k, j, sense)] = (x0_w, us_w)
    # A MILP stopped early gives its dual bound, never looser than the relaxed box.
    for k, j, sense, res in open_bounds:
        box_lo, box_hi = ex.relaxed_box(k)
        bound = _clip_dual(res, sense, float(box_lo[j]), float(box_hi[j]))
        (lower if sense == "min" else upper)[k - 1, j] = bound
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
        "encoding": built.stats,
        "condensed": condensed,
        "bounds": built.stats.bounds,
        "build_time": build_time,
        "solve_time": solve_time,
        "recheck_error": recheck_error,
        "n_milps": 2 * nx * N,
    }
    return ReachResult("exact", boxes, None, sound=True, info=info)


register_reach_method("exact", reach_exact)
