"""Finishing a step at a ReLU kink: activation regions, the piecewise polish and the kink probe.

The nominal rollout is piecewise affine in the controls, so on one activation region the
step objective is a convex quadratic and its minimum a QP. :func:`polish_piecewise` walks
from region to region while the objective decreases; :func:`kink_probe` looks across the
nearest region faces. Both serve any step whose constraints are affine on a region; the
violation helpers at the end are the re-checks the steps share.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from milpreach.control.problem import RobustTracking, state_constraint_blocks
from milpreach.control.step import nominal_rollout
from milpreach.core import tolerances as tol
from milpreach.core.errors import MissingDependencyError
from milpreach.core.nndm import AffineRegion
from milpreach.core.sets import Box
from milpreach.core.validation import FloatArray
from milpreach.solvers.highs import new_qp_highs, solve_dense_qp
from milpreach.solvers.qp import clarabel_dense_qp

__all__ = [
    "QP_ITERATION_LIMIT",
    "AffinePiece",
    "affine_piece",
    "bounds_violation",
    "kink_probe",
    "n_state_rows",
    "piece_cost",
    "polish_piecewise",
    "state_rows_on_piece",
    "state_violation",
]


#: The rollout on one activation region (:class:`milpreach.core.nndm.AffineRegion`).
AffinePiece = AffineRegion


def affine_piece(prob: RobustTracking, x: FloatArray, u: FloatArray, active: FloatArray | None = None) -> AffinePiece:
    """The activation region of the step's nominal rollout from ``x`` ``(n_x,)`` at controls ``u`` ``(N, n_u)``.

    :meth:`NNDM.affine_region` on trusted input (one map, one tie-break: a neuron at
    exactly 0 counts as inactive); ``active`` forces a pattern.
    """
    pattern = None if active is None else np.asarray(active, dtype=bool)
    return prob.dyn._affine_region(x, u, None, pattern)


def piece_cost(prob: RobustTracking, piece: AffinePiece, refs: FloatArray) -> tuple[FloatArray, FloatArray, float]:
    """``(H, g, c)`` with the step objective ``û' H û + g' û + c`` on ``piece`` (H symmetric PSD)."""
    N, nu = prob.horizon, prob.control_dim
    n = N * nu
    # sum_i F_i' M_i F_i as one product of the stacked F_i and M_i F_i (M_i = Q, at N Qf)
    F, e = piece.F, piece.f - refs
    MF = np.concatenate([prob.Q @ F[:N], (prob.Qf @ F[N])[None]]).reshape(-1, n)
    Me = np.concatenate([e[:N] @ prob.Q.T, (prob.Qf @ e[N])[None]]).reshape(-1)
    Fs = F.reshape(-1, n)
    H = np.kron(np.eye(N), prob.R) + Fs.T @ MF
    g = 2.0 * (Me @ Fs)
    c = float(e.reshape(-1) @ Me)
    return (H + H.T) / 2.0, g, c


#: Iteration limit of HiGHS's QP solver in the polish. HiGHS 1.16 can cycle on tiny,
#: strictly convex QPs (``tests/data/highs_qp_cycles.npz``: 2 variables, 52 rows, no end
#: in 20 minutes, at every tolerance); converging polish QPs take a few dozen iterations.
QP_ITERATION_LIMIT = 1000


def qp_highs() -> Any:
    """A silent HiGHS instance for the polish QPs."""
    return new_qp_highs()


def _solve_qp_clarabel(
    H: FloatArray, g: FloatArray, lo: FloatArray, hi: FloatArray, A: FloatArray, b: FloatArray
) -> tuple[FloatArray, FloatArray] | None:
    """The polish QP by Clarabel: ``(u, row multipliers >= 0)`` or None."""
    try:
        _, x, lam = clarabel_dense_qp(H, g, lo, hi, A, b)
    except MissingDependencyError:
        return None
    if x is None or lam is None:
        return None
    lam = np.maximum(lam, 0.0)
    # an interior-point method leaves ~1e-8 on inactive rows; the polish reads a multiplier
    # as a pressed region face, so only rows that hold (to 1e-7) keep theirs
    lam[A @ x < b - tol.ACTIVE_ROW * (1.0 + np.abs(b))] = 0.0
    return x, lam


def _solve_qp(
    h: Any, H: FloatArray, g: FloatArray, lo: FloatArray, hi: FloatArray, A: FloatArray, b: FloatArray
) -> tuple[FloatArray, FloatArray] | None:
    """``min u'Hu + g'u`` s.t. ``lo <= u <= hi``, ``A u <= b`` on HiGHS ``h``: ``(u, row multipliers >= 0)`` or None."""
    _, u, lam = solve_dense_qp(h, H, g, lo, hi, A, b, iteration_limit=QP_ITERATION_LIMIT)
    if u is None or lam is None:
        # HiGHS's QP solver cycled (QP_ITERATION_LIMIT) or failed: an interior-point solver
        # answers the same convex QP
        return _solve_qp_clarabel(H, g, lo, hi, A, b)
    return u, lam


def polish_piecewise(
    prob: RobustTracking,
    x: FloatArray,
    refs: FloatArray,
    u: FloatArray,
    box: Box,
    rows: Callable[[AffinePiece], tuple[FloatArray, FloatArray]] | None = None,
    max_pieces: int = 12,
    highs: Any = None,
) -> tuple[FloatArray, float, int, bool]:
    r"""Descend the step objective over activation regions, from ``u`` ``(N, n_u)``.

    On one activation region the rollout is affine and the objective a convex quadratic
    (:func:`affine_piece`), so its minimum over ``box`` ∩ region ∩ ``rows`` is a QP
    (HiGHS). When that minimum presses on a region face (a neuron at its kink), the
    neuron with the largest multiplier is flipped and the neighbouring region solved,
    while the objective decreases. IPOPT stalls at such kinks (the gradient jumps there:
    100 iterations at a dual infeasibility of 1e-3); this finishes the job.

    Parameters
    ----------
    rows : callable, optional
        ``rows(piece) -> (A, b)``: the formulation's constraints, affine in ``û`` on the
        piece (e.g. ``H x̂_i <= h``). None: the box only.
    max_pieces : int
        At most this many QPs.
    highs : highspy.Highs, optional
        The instance to solve the QPs on (reused across calls by the controllers).

    Returns
    -------
    u : ndarray, shape ``(N, n_u)``
        The best controls found (``u`` itself when nothing improved).
    objective : float
    pieces : int
        QPs solved.
    stationary : bool
        True when the last QP's region faces held no multiplier: the point is a local
        minimum of the objective over the constraints (not only of one piece).
    """
    N, nu = u.shape
    lo, hi = np.tile(box.lower, N), np.tile(box.upper, N)
    best = np.array(u, dtype=np.float64)
    best_obj = prob.objective(nominal_rollout(prob.dyn, x, best), best, refs)
    active = affine_piece(prob, x, best).active
    h = qp_highs() if highs is None else highs
    for count in range(1, max_pieces + 1):
        piece = affine_piece(prob, x, best, active)
        H, g, _ = piece_cost(prob, piece, refs)
        A, b = piece.A, piece.b
        if rows is not None:
            A_f, b_f = rows(piece)
            A, b = np.concatenate([A, A_f]), np.concatenate([b, b_f])
        out = _solve_qp(h, H, g, lo, hi, A, b)
        if out is None:
            return best, best_obj, count, False
        cand, lam = out
        cand = cand.reshape(N, nu)
        obj = prob.objective(nominal_rollout(prob.dyn, x, cand), cand, refs)
        improved = obj < best_obj - tol.IMPROVEMENT * (1.0 + abs(best_obj))
        if improved:
            best, best_obj = cand, obj
        faces = lam[: piece.A.shape[0]]
        j = int(np.argmax(faces)) if faces.size else -1
        scale = tol.MULTIPLIER * (1.0 + float(np.abs(g).max()))
        if j < 0 or faces[j] <= scale:
            return best, best_obj, count, True
        if not improved and count > 1:
            # the neighbour gives nothing either: the point on the face is a kink minimum
            return best, best_obj, count, True
        active = active.copy()
        active[j] = not active[j]
    return best, best_obj, max_pieces, False


def kink_probe(
    prob: RobustTracking,
    x: FloatArray,
    refs: FloatArray,
    u: FloatArray,
    box: Box,
    objective: float | None = None,
    reach: float = 5e-3,
    nearest: int = 2,
) -> FloatArray | None:
    r"""A point just across a nearby ReLU kink where the step objective is lower than at ``u``, or None.

    IPOPT can converge to the minimum of one activation region lying a hair from a kink:
    stationary there, yet the neighbouring region goes lower. For the ``nearest`` region
    faces within ``reach`` times the widest control range of ``u`` (:func:`affine_piece`),
    the objective is evaluated 2 and 10 times the face's distance across it; the best probe
    below the objective at ``u`` is returned, for :func:`polish_piecewise` to descend from.

    Parameters
    ----------
    u : ndarray, shape ``(N, n_u)``
    box : Box
        Bounds of every control (the probes are clipped to it).
    objective : float, optional
        The step objective at ``u``, when known (computed otherwise).
    reach, nearest : float, int
        Which faces are probed.
    """
    N, nu = u.shape
    flat = u.reshape(-1)
    piece = affine_piece(prob, x, u)
    norms = np.sqrt(np.einsum("ij,ij->i", piece.A, piece.A))
    slack = piece.b - piece.A @ flat
    # faces within reach: slack <= limit * norm (a neuron constant in û has no face)
    limit = reach * float(np.max(box.upper - box.lower))
    near = np.flatnonzero((slack <= limit * norms) & (norms > 0) & (slack >= 0))
    if near.size == 0:
        return None
    lo, hi = np.tile(box.lower, N), np.tile(box.upper, N)
    dist = slack[near] / norms[near]
    faces = near[np.argsort(dist)[:nearest]]
    dist = slack[faces] / norms[faces]
    steps = np.array([2.0, 10.0])
    probes = np.concatenate(
        [flat + (steps[:, None] * d + 1e-9) * (piece.A[j] / norms[j]) for j, d in zip(faces, dist, strict=True)]
    )
    probes = np.clip(probes, lo, hi).reshape(-1, N, nu)
    # the nominal rollout of every probe at once (NNDM.rollout's own loop, unvalidated)
    dyn = prob.dyn
    xs = np.empty((probes.shape[0], N + 1, x.shape[0]))
    xs[:, 0] = x
    for i in range(N):
        xs[:, i + 1] = xs[:, i] + dyn.dt * dyn.net.forward(np.concatenate([xs[:, i], probes[:, i]], axis=1))
    e = xs - refs
    cost = (
        np.einsum("kij,jl,kil->k", e[:, :N], prob.Q, e[:, :N])
        + np.einsum("kij,jl,kil->k", probes, prob.R, probes)
        + np.einsum("kj,jl,kl->k", e[:, N], prob.Qf, e[:, N])
    )
    here = prob.objective(nominal_rollout(prob.dyn, x, u), u, refs) if objective is None else objective
    best = int(np.argmin(cost))
    if not cost[best] < here - tol.IMPROVEMENT * (1.0 + abs(here)):
        return None
    return np.asarray(probes[best], dtype=np.float64)


def state_rows_on_piece(
    blocks: list[tuple[Any, int]], piece: AffinePiece, ubg: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """The rows ``H x̂_i <= ubg`` of every block as ``A û <= b`` on ``piece`` (naive and tube)."""
    A = np.concatenate([P.H @ piece.F[i] for P, i in blocks])
    offset = np.concatenate([P.H @ piece.f[i] for P, i in blocks])
    return A, ubg - offset


def n_state_rows(prob: RobustTracking) -> int:
    return sum(P.n_constraints for P, _ in state_constraint_blocks(prob))


def state_violation(prob: RobustTracking, xs: FloatArray, shrink: list[FloatArray] | None = None) -> float:
    """Worst ``H x̂_i - (h - shrink)`` over :func:`state_constraint_blocks` (``<= 0`` inside)."""
    worst = -np.inf
    for b, (P, i) in enumerate(state_constraint_blocks(prob)):
        h = P.h if shrink is None else P.h - shrink[b]
        worst = max(worst, float(np.max(P.H @ xs[i] - h)))
    return worst


def bounds_violation(u: FloatArray, box: Box | None) -> float:
    """Worst excursion of the rows of ``u`` ``(N, n_u)`` outside ``box`` (``<= 0`` inside; inf for no box)."""
    if box is None:
        return np.inf
    return float(max(np.max(box.lower - u), np.max(u - box.upper)))
