r"""Sequential convex programming for the reach step (Problem 3): one numpy recursion and one QP an iteration.

At an iterate ``û`` the paper's recursion over ``[û ± eps]`` gives the boxes ``R_i`` and their
linear bounds; with the relaxations frozen their control coefficients linearize the constraints,
the rollout's activation region makes the cost a convex quadratic, and a trust-region QP
proposes the next point, taken only when the true recursion there is feasible and the cost lower.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from milpreach.bounds.reach import REACH_METHODS
from milpreach.bounds.recursion import ReachResult
from milpreach.control.polish import affine_piece, piece_cost
from milpreach.control.problem import RobustTracking, state_constraint_blocks
from milpreach.core import tolerances as tol
from milpreach.core.sets import Box
from milpreach.core.validation import FloatArray
from milpreach.solvers.qp import dense_qp

__all__ = ["ReachRows", "ScpOutcome", "reach_at", "scp_reach"]


def reach_at(prob: RobustTracking, x: FloatArray, u: FloatArray) -> ReachResult:
    """The recursion (Theorem 1 + Corollary 1) from the point ``x`` ``(n_x,)`` over ``[u_i ± eps]``, ``u`` ``(N, n_u)``.

    ``reach(..., method="recursion")`` without its input checks (a few CROWN calls' worth of
    time on a small network), on numbers the step checked or made.
    """
    eps = prob.eps
    controls = [Box._trusted(row - eps, row + eps) for row in u]
    return REACH_METHODS["recursion"](prob.dyn, Box._trusted(x, x), controls)


class ReachRows:
    r"""The reach constraints :math:`H_+ \overline R_i + H_- \underline R_i - h \le 0` of a problem, row by row.

    One row per row of every :func:`state_constraint_blocks` polytope (``X`` at ``i = 1..N``,
    ``X_f`` at ``N``).
    """

    def __init__(self, prob: RobustTracking) -> None:
        self.nx, self.nu, self.N = prob.state_dim, prob.control_dim, prob.horizon
        blocks = state_constraint_blocks(prob)
        self.blocks = [(np.maximum(P.H, 0.0), np.minimum(P.H, 0.0), P.h, i) for P, i in blocks]
        self.m = sum(P.n_constraints for P, _ in blocks)
        self.h = np.concatenate([P.h for P, _ in blocks])

    def values(self, rec: ReachResult) -> FloatArray:
        """The rows at the recursion's boxes, shape ``(m,)`` (``<= 0`` inside)."""
        boxes = rec.boxes
        return np.concatenate([Hp @ boxes[i - 1].upper + Hn @ boxes[i - 1].lower - h for Hp, Hn, h, i in self.blocks])

    def jacobian(self, rec: ReachResult) -> FloatArray:
        r"""The rows' derivative in the stacked controls with every relaxation frozen, shape ``(m, N n_u)``.

        The box of ``x_i`` concretizes its linear bounds over ``(x_0, [û_j ± eps])``:
        :math:`\overline R_i = \overline W c + |\overline W| r + \overline b` with ``c`` the
        centre ``(x_0, û_0, .., û_{i-1})`` and ``r`` the fixed radius, so with the slopes
        held the derivative in ``û_j`` is the block of ``\overline W`` on ``u_j``.
        """
        nx, nu = self.nx, self.nu
        out = np.zeros((self.m, self.N * nu))
        row = 0
        for Hp, Hn, _, i in self.blocks:
            lb = rec.bounds[i - 1] if rec.bounds is not None else None
            assert lb is not None
            k = Hp.shape[0]
            out[row : row + k, : i * nu] = Hp @ lb.upper_A[:, nx:] + Hn @ lb.lower_A[:, nx:]
            row += k
        return out


@dataclass(frozen=True)
class ScpOutcome:
    """The end of one SCP solve.

    Attributes
    ----------
    u : ndarray, shape ``(N, n_u)``
        The last accepted point (the start when nothing was accepted).
    reach : ReachResult
        The recursion at ``u`` (its boxes are the step's sets).
    violation : float
        Worst reach row at ``u`` (``<= 0`` inside).
    cost : float
        The step objective at ``u``.
    status : str
        ``"converged"`` (the QP found no step longer than the tolerance, nor a model
        decrease above it, at a feasible point), ``"stalled"`` (the trust region shrank
        below the step tolerance: the linearization disagrees with the recursion at every
        step tried), ``"infeasible"`` (from an infeasible point, no step reduced the
        violation) or ``"iteration_limit"``.
    iterations, recursions, qps : int
        QP iterations, recursions evaluated (the start's included) and QPs solved.
    """

    u: FloatArray
    reach: ReachResult
    violation: float
    cost: float
    status: str
    iterations: int
    recursions: int
    qps: int

    def info(self) -> dict[str, Any]:
        return {
            "scp_status": self.status,
            "iterations": self.iterations,
            "recursions": self.recursions,
            "qps": self.qps,
        }


class _Point:
    """An iterate with its recursion, rows and cost."""

    __slots__ = ("cost", "flat", "model", "rec", "u", "values", "violation")

    def __init__(self, flat: FloatArray, u: FloatArray, cost: float) -> None:
        self.flat, self.u, self.cost = flat, u, cost
        # (activation region, H, g) of the cost at the point, made on first use
        self.model: tuple[Any, FloatArray, FloatArray] | None = None
        self.rec: ReachResult | None = None
        self.values = np.zeros(0)
        self.violation = math.inf

    def bound(self, prob: RobustTracking, rows: ReachRows, x: FloatArray) -> _Point:
        """Run the recursion at the point (the expensive part of an iteration)."""
        self.rec = reach_at(prob, x, self.u)
        self.values = rows.values(self.rec)
        self.violation = float(self.values.max()) if self.values.size else -math.inf
        return self


class _Solve:
    """The numbers one :func:`scp_reach` call shares between its iterations."""

    def __init__(self, prob: RobustTracking, rows: ReachRows, box: Box, x: FloatArray, refs: FloatArray) -> None:
        self.prob, self.rows, self.x, self.refs = prob, rows, x, refs
        N = prob.horizon
        self.lo, self.hi = np.tile(box.lower, N), np.tile(box.upper, N)
        net = prob.dyn.net
        self.layers = list(zip(net.weights, net.biases, strict=True))
        self.recursions = 0
        self.qps = 0

    def cost(self, u: FloatArray) -> float:
        """The step objective at ``u`` ``(N, n_u)``: ``prob.objective`` on the rollout, one vector at a time.

        (``NNDM.rollout`` and ``objective`` handle batches; on one short sequence their
        overhead is several CROWN calls' worth, and a solve evaluates the cost at every trial.)
        """
        prob, layers = self.prob, self.layers
        x, refs, dt = self.x, self.refs, prob.dyn.dt
        Q, R = prob.Q, prob.R
        total = 0.0
        for i in range(prob.horizon):
            e = x - refs[i]
            total += float(e @ Q @ e + u[i] @ R @ u[i])
            z = np.concatenate((x, u[i]))
            for W, b in layers[:-1]:
                z = np.maximum(W @ z + b, 0.0)
            W, b = layers[-1]
            x = x + dt * (W @ z + b)
        e = x - refs[-1]
        return total + float(e @ prob.Qf @ e)

    def point(self, flat: FloatArray, bound: bool = True) -> _Point:
        prob = self.prob
        flat = np.clip(flat, self.lo, self.hi)
        u = flat.reshape(prob.horizon, prob.control_dim)
        p = _Point(flat, u, self.cost(u))
        if bound:
            self.recursions += 1
            p.bound(prob, self.rows, self.x)
        return p

    def qp(
        self, H: FloatArray, f: FloatArray, lo: FloatArray, hi: FloatArray, A: FloatArray, b: FloatArray
    ) -> tuple[FloatArray, FloatArray] | None:
        self.qps += 1
        return dense_qp(H, f, lo, hi, A, b)


def scp_reach(
    prob: RobustTracking,
    rows: ReachRows,
    box: Box,
    x: FloatArray,
    refs: FloatArray,
    start: FloatArray,
    *,
    max_iter: int = 50,
    feas_tol: float = 1e-8,
    step_tol: float = 1e-8,
    cost_tol: float = 1e-6,
    max_flips: int = 4,
) -> ScpOutcome:
    r"""Problem 3 by sequential convex programming from ``start`` ``(N, n_u)``.

    Each iteration, at the current point ``û`` with recursion boxes ``R_i(û)``, solves

    .. math::
        \min_{d}\ (\hat u + d)^\top H (\hat u + d) + g^\top (\hat u + d)
        \quad\text{s.t.}\quad
        g_R(\hat u) + J_R\, d \le -\delta,\quad
        \hat u + d \in (U \ominus W)^N,\quad \|d\|_\infty \le \rho

    with ``H, g`` the cost on the rollout's activation region at ``û`` (exact on it),
    ``g_R`` the reach rows and ``J_R`` their derivative with the CROWN relaxations frozen
    (:meth:`ReachRows.jacobian`), ``δ = feas_tol / 10``. When ``û + d`` does not lower the
    true cost (it crossed ReLU kinks of the rollout), the QP is solved again on the region
    itself (its faces as rows: the cost model is then exact, so the step lowers the cost);
    when that step vanishes with a face pressed, the region across the face with the
    largest multiplier is tried (as in :func:`~milpreach.control.polish.polish_piecewise`),
    and when none gives a step the point is stationary (``"converged"``). A step is taken
    when the true recursion there is feasible (rows ``<= feas_tol``) and the cost lower;
    else one correction step projects it back onto the rows linearized at the trial
    point, and if that fails too the trust region ``ρ`` shrinks to a quarter of the step.
    From an infeasible start the QP instead finds the shortest step that removes as much
    of the violation as its linearization allows, taken while the true violation decreases.

    Parameters
    ----------
    rows : ReachRows
        The problem's reach constraints.
    box : Box
        ``U ⊖ W``, bounds of every control.
    x : ndarray, shape ``(n_x,)``
    refs : ndarray, shape ``(N + 1, n_x)``
    start : ndarray, shape ``(N, n_u)``
        First iterate (clipped to ``box``).
    max_iter : int
        Iterations (recursions after the start's) at most.
    feas_tol : float
        Largest reach row a point may have and count as feasible.
    step_tol : float
        A QP step at most this long (times the widest control range) is no step.
    cost_tol : float
        A decrease at most this (times ``1 + |cost|``), predicted by the model or gained
        by a step taken, ends the solve.
    max_flips : int
        Regions across a pressed face tried at one point before it counts as stationary.
    """
    S = _Solve(prob, rows, box, x, refs)
    lo, hi = S.lo, S.hi
    span = float(np.max(hi - lo))
    xtol = step_tol * max(span, 1.0)
    margin = feas_tol / 10.0
    cur = S.point(np.asarray(start, dtype=np.float64).reshape(-1))
    rho = span
    status = "iteration_limit"
    it = 0
    while it < max_iter:
        it += 1
        assert cur.rec is not None
        jac = rows.jacobian(cur.rec)
        d_lo, d_hi = np.maximum(lo - cur.flat, -rho), np.minimum(hi - cur.flat, rho)
        feasible = cur.violation <= feas_tol
        if feasible:
            trial, rho = _cost_step(S, cur, jac, d_lo, d_hi, rho, margin, xtol, cost_tol, max_flips)
            if trial is None:
                status = "converged"
                break
        else:
            d = _restoration_step(S, jac, cur.values, d_lo, d_hi, margin)
            if d is None or float(np.max(np.abs(d))) <= xtol:
                status = "infeasible"
                break
            trial = S.point(cur.flat + d)
        step = float(np.max(np.abs(trial.flat - cur.flat)))
        if trial.rec is None:
            trial.bound(prob, rows, x)
            S.recursions += 1
        if feasible:
            accepted = trial.violation <= feas_tol and trial.cost < cur.cost
            if not accepted and trial.violation > feas_tol and trial.cost < cur.cost:
                # the rows curve away from their linearization: project back onto them as
                # linearized at the trial point, and take that if it keeps a lower cost
                assert trial.rec is not None
                t_lo = np.maximum(lo - trial.flat, -rho)
                t_hi = np.minimum(hi - trial.flat, rho)
                dc = _restoration_step(S, rows.jacobian(trial.rec), trial.values, t_lo, t_hi, margin)
                if dc is not None:
                    second = S.point(trial.flat + dc)
                    if second.violation <= feas_tol and second.cost < cur.cost:
                        trial, accepted = second, True
        else:
            accepted = trial.violation < cur.violation
        if accepted:
            gain = cur.cost - trial.cost
            cur = trial
            if feasible and gain <= cost_tol * (1.0 + abs(cur.cost)):
                # across the ReLU kinks of the rollout a step can gain next to nothing
                # again and again (a plateau of small regions): that is the end
                status = "converged"
                break
            if step >= 0.9 * rho:
                rho = min(2.0 * rho, span)
        else:
            rho = 0.25 * step
            if rho <= xtol:
                status = "stalled" if feasible else "infeasible"
                break
    assert cur.rec is not None
    return ScpOutcome(cur.u.copy(), cur.rec, cur.violation, cur.cost, status, it, S.recursions, S.qps)


def _cost_step(
    S: _Solve,
    cur: _Point,
    jac: FloatArray,
    d_lo: FloatArray,
    d_hi: FloatArray,
    rho: float,
    margin: float,
    xtol: float,
    cost_tol: float,
    max_flips: int,
) -> tuple[_Point | None, float]:
    """A trial point of lower true cost (not yet bounded) and the trust radius, or None: stationary."""
    prob = S.prob
    if cur.model is None:
        piece = affine_piece(prob, S.x, cur.u)
        cur.model = (piece, *piece_cost(prob, piece, S.refs)[:2])
    piece, H, g = cur.model
    grad = 2.0 * H @ cur.flat + g
    # rows already within the margin may stay where they are
    rhs = np.maximum(-cur.values - margin, np.minimum(-cur.values, 0.0))
    tiny = cost_tol * (1.0 + abs(cur.cost))

    def significant(d: FloatArray) -> bool:
        return float(np.max(np.abs(d))) > xtol and -float(grad @ d + d @ H @ d) > tiny

    out = S.qp(2.0 * H, grad, d_lo, d_hi, jac, rhs)
    if out is None:
        return None, rho
    d = out[0]
    slack = piece.b - piece.A @ cur.flat
    norms = np.abs(piece.A).sum(axis=1)
    if significant(d):
        trial = S.point(cur.flat + d, bound=False)
        if trial.cost < cur.cost:
            return trial, rho
        # the model step crossed kinks of the rollout: later model steps stay nearer
        reach = float(np.max(np.abs(d)))
        rho = max(0.5 * reach, xtol)
    elif not np.any(slack <= tol.MULTIPLIER * (1.0 + norms * float(np.max(np.abs(cur.flat))))):
        # no step on this region's model and no region face through the point: stationary
        return None, rho
    else:
        reach = float(np.max(d_hi - d_lo))
    # on the region (or across a pressed face) the cost model is exact; only the faces a
    # step within the trust region can reach are rows
    near = np.flatnonzero(slack <= reach * norms + tol.ROUNDING)
    active = piece.active
    flipped: set[int] = set()
    for _ in range(max_flips + 1):
        A = np.concatenate([jac, piece.A[near]])
        b = np.concatenate([rhs, piece.b[near] - piece.A[near] @ cur.flat])
        out = S.qp(2.0 * H, grad, d_lo, d_hi, A, b)
        if out is None:
            return None, rho
        d, lam = out
        if significant(d):
            trial = S.point(cur.flat + d, bound=False)
            if trial.cost < cur.cost:
                return trial, rho
        faces = lam[jac.shape[0] :]
        j = int(np.argmax(faces)) if faces.size else -1
        if j < 0 or faces[j] <= tol.MULTIPLIER * (1.0 + float(np.abs(grad).max())) or near[j] in flipped:
            # no face pressed, or pressed from both sides: a minimum at the kink
            return None, rho
        flipped.add(int(near[j]))
        active = active.copy()
        active[near[j]] = not active[near[j]]
        piece = affine_piece(prob, S.x, cur.u, active)
        H, g, _ = piece_cost(prob, piece, S.refs)
        grad = 2.0 * H @ cur.flat + g
    return None, rho


def _restoration_step(
    S: _Solve, jac: FloatArray, values: FloatArray, d_lo: FloatArray, d_hi: FloatArray, margin: float
) -> FloatArray | None:
    r"""The shortest step that satisfies the linearized rows, or removes as much of their violation as it can.

    .. math:: \min_{d, t}\ \tfrac12 \|d\|^2 + K t \quad\text{s.t.}\quad
              g + J d \le -\delta + t\, v,\ 0 \le t \le 1,\ d_{lo} \le d \le d_{hi}

    with ``v = max(g + δ, 0)`` the violated rows' excess (``d = 0, t = 1`` is feasible).
    """
    n = jac.shape[1]
    v = np.maximum(values + margin, 0.0)
    K = 1e3 * (1.0 + float(np.sum(np.maximum(-d_lo, d_hi) ** 2)))
    H = np.eye(n + 1)
    H[n, n] = 1e-6
    f = np.zeros(n + 1)
    f[n] = K
    A = np.concatenate([jac, -v[:, None]], axis=1)
    rhs = -values - margin
    # rows within the margin already: allowed to stay where they are
    rhs = np.where(v > 0.0, rhs, np.maximum(rhs, np.minimum(-values, 0.0)))
    out = S.qp(H, f, np.append(d_lo, 0.0), np.append(d_hi, 1.0), A, rhs)
    return None if out is None else out[0][:n]
