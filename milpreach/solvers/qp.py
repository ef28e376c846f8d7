r"""Small dense convex QPs of the control-cell search, with a bound certified by weak duality.

Every QP here is :math:`\min u^\top H u + g^\top u + c` over :math:`l \le u \le h`,
:math:`A u \le b` with ``H`` symmetric PSD and a handful of variables. It is solved by
HiGHS's QP solver (default), Clarabel or DAQP; whatever the solver returns, the lower bound used
for pruning is recomputed from the returned primal and dual values (:func:`certified_lower_bound`),
so a solver's inaccuracy can cost pruning, never soundness.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass
from typing import Any

import highspy
import numpy as np
import scipy.sparse as sp

from milpreach.core import tolerances as tol
from milpreach.core.errors import MissingDependencyError, ValidationError
from milpreach.core.validation import FloatArray
from milpreach.solvers.highs import new_qp_highs, solve_dense_qp

__all__ = [
    "QP_BACKENDS",
    "QPOutcome",
    "SmallQP",
    "box_lower_bounds",
    "certified_lower_bound",
    "dense_qp",
    "sparse_qp_lower_bound",
]

#: Names accepted by the ``qp`` option of the HiGHS step solvers.
QP_BACKENDS = ("highs", "clarabel", "daqp")

_INF = highspy.kHighsInf
# Rows up to which a batch of two-variable QPs is faster by face enumeration than by DAQP.
_FACES_MAX_ROWS = 12
# A constraint row whose coefficients are all below this (relative to the row's right-hand
# side scale) is a constant: kept out of the solver, checked directly.
_ZERO_ROW = 1e-13


@dataclass(frozen=True)
class QPOutcome:
    """Result of one small QP.

    Attributes
    ----------
    feasible : bool
        False when the solver proved the QP infeasible (or a constant row is violated).
    u : ndarray, shape ``(d,)``, or None
        The primal solution, clipped into the column box.
    value : float
        The objective at ``u`` (``inf`` when infeasible).
    lower : float
        A proven lower bound of the QP optimum (:func:`certified_lower_bound`); ``inf``
        when infeasible, ``-inf`` when the solver failed and proved nothing.
    ok : bool
        False when the solver failed (numerical trouble); ``lower`` is then ``-inf``.
    """

    feasible: bool
    u: FloatArray | None
    value: float
    lower: float
    ok: bool = True


def certified_lower_bound(
    H: FloatArray,
    g: FloatArray,
    c: float,
    lo: FloatArray,
    hi: FloatArray,
    A: FloatArray,
    b: FloatArray,
    u: FloatArray,
    lam: FloatArray,
) -> float:
    r"""A lower bound of :math:`\min\{u^\top H u + g^\top u + c : l \le u \le h,\ A u \le b\}` from any ``(u, λ)``.

    For :math:`\lambda \ge 0` and any :math:`\bar u`, the Lagrangian
    :math:`L(u) = u^\top H u + g^\top u + c + \lambda^\top (A u - b)` is convex and below
    the objective on the feasible set, so

    .. math:: \min \ge \min_{l \le u \le h} L(u) \ge L(\bar u)
              + \sum_j \min\{\partial_j L(\bar u)(l_j - \bar u_j),\ \partial_j L(\bar u)(h_j - \bar u_j)\},

    the minimum over the box of the tangent plane at :math:`\bar u`. At a KKT point the
    bound equals the optimum; elsewhere it is lower but still valid (weak duality), which is
    what makes the pruning of the cell search independent of the QP solver's accuracy.
    """
    # the batch formula written out for one QP: its stacked einsums cost more than the arithmetic
    ub = np.clip(u, lo, hi)
    lm = np.maximum(lam, 0.0)
    Hu = H @ ub
    val = float(ub @ Hu + g @ ub + c + lm @ (A @ ub - b))
    grad = 2.0 * Hu + g + lm @ A
    return val + float(np.minimum(grad * (lo - ub), grad * (hi - ub)).sum())


def _certified_lower_bounds(
    H: FloatArray,
    g: FloatArray,
    c: FloatArray,
    lo: FloatArray,
    hi: FloatArray,
    A: FloatArray,
    b: FloatArray,
    u: FloatArray,
    lam: FloatArray,
) -> FloatArray:
    """:func:`certified_lower_bound` of a batch of QPs and points, shape ``(P,)``.

    ``H (P, d, d)``, ``g, u (P, d)``, ``c (P,)``, ``A (P, m, d)``, ``b, lam (P, m)``;
    ``lo, hi`` are ``(d,)`` (shared) or ``(P, d)``.
    """
    ub = np.clip(u, lo, hi)
    lm = np.maximum(lam, 0.0)
    Hu = np.einsum("pij,pj->pi", H, ub)
    val = (ub * Hu).sum(axis=1) + (g * ub).sum(axis=1) + c + (lm * (np.einsum("pmi,pi->pm", A, ub) - b)).sum(axis=1)
    grad = 2.0 * Hu + g + np.einsum("pmi,pm->pi", A, lm)
    return np.asarray(val + np.minimum(grad * (lo - ub), grad * (hi - ub)).sum(axis=1), dtype=np.float64)


def box_lower_bounds(H: FloatArray, g: FloatArray, c: FloatArray, lo: FloatArray, hi: FloatArray) -> FloatArray:
    r"""Certified lower bounds of ``P`` convex quadratics over one box, without a solver: shape ``(P,)``.

    ``H (P, d, d)`` PSD, ``g (P, d)``, ``c (P,)``, ``lo, hi (d,)``. The better of two
    bounds of :math:`\min\{f_p(u) = u^\top H_p u + g_p^\top u + c_p : l \le u \le h\}`:

    - the unconstrained minimum, certified whatever the accuracy of the solve: for any
      :math:`s`, :math:`f_p(u) = (u + s/2)^\top H_p (u + s/2) - s^\top H_p s / 4
      + (g_p - H_p s)^\top u + c_p`, so :math:`f_p \ge c_p - s^\top H_p s / 4 +
      \min_{l \le u \le h} (g_p - H_p s)^\top u` on the box (with
      :math:`s \approx H_p^{-1} g_p` the residual term is rounding);
    - the tangent plane's minimum over the box at the unconstrained minimizer clipped
      into it (:func:`certified_lower_bound` without rows), tighter when the minimizer
      lies outside.

    A QP with more rows over the same box has a minimum at least this, which lets a
    caller skip the QPs that cannot beat an incumbent.
    """
    P, d = g.shape
    try:
        s = np.linalg.solve(H, g[..., None])[..., 0]
    except np.linalg.LinAlgError:
        s = np.einsum("pij,pj->pi", np.linalg.pinv(H, hermitian=True), g)
    s = np.where(np.isfinite(s), s, 0.0)
    Hs = np.einsum("pij,pj->pi", H, s)
    r = g - Hs
    free = c - 0.25 * (s * Hs).sum(axis=1) + np.minimum(r * lo, r * hi).sum(axis=1)
    none = np.zeros((P, 0))
    tangent = _certified_lower_bounds(H, g, c, lo, hi, np.zeros((P, 0, d)), none, -0.5 * s, none)
    return np.asarray(np.maximum(free, tangent), dtype=np.float64)


def _polish(
    H: FloatArray, g: FloatArray, lo: FloatArray, hi: FloatArray, A: FloatArray, b: FloatArray, u: FloatArray
) -> tuple[FloatArray, FloatArray] | None:
    """Re-solve the KKT system on the active set at ``u``: an exact optimum and its multipliers.

    QP solvers stop at their tolerances (HiGHS's QP solver at about 1e-8 in the primal, so
    bounds built on its point are that loose). The rows active at ``u`` (within 1e-7)
    held as equalities, the variables at a bound fixed there, the stationarity and the
    active rows form one linear system; its solution is accepted when it is feasible and
    its multipliers are nonnegative. Returns ``(u, lambda)`` or None.
    """
    m = A.shape[0]
    scale = 1.0 + np.abs(b)
    active = np.flatnonzero(A @ u - b >= -tol.ACTIVE_ROW * scale) if m else np.zeros(0, dtype=np.intp)
    width = tol.ACTIVE_ROW * (1.0 + np.abs(lo) + np.abs(hi))
    at_lo, at_hi = u <= lo + width, u >= hi - width
    fixed = at_lo | at_hi
    free = np.flatnonzero(~fixed)
    ub = np.where(at_lo, lo, np.where(at_hi, hi, u))
    if free.size == 0:
        return None
    Aa = A[active]
    k = active.size
    K = np.zeros((free.size + k, free.size + k))
    K[: free.size, : free.size] = 2.0 * H[np.ix_(free, free)]
    K[: free.size, free.size :] = Aa[:, free].T
    K[free.size :, : free.size] = Aa[:, free]
    fixed_idx = np.flatnonzero(fixed)
    rhs = np.concatenate(
        [
            -(g[free] + 2.0 * H[np.ix_(free, fixed_idx)] @ ub[fixed_idx]),
            b[active] - Aa[:, fixed_idx] @ ub[fixed_idx],
        ]
    )
    sol, *_ = np.linalg.lstsq(K, rhs, rcond=None)
    new = ub.copy()
    new[free] = sol[: free.size]
    lam = np.zeros(m)
    lam[active] = sol[free.size :]
    slack = tol.ROUNDING * (1.0 + np.abs(new).max())
    if np.any(new < lo - slack) or np.any(new > hi + slack):
        return None
    if m and np.any(lam < -tol.MULTIPLIER * (1.0 + np.abs(lam).max())):
        return None
    if m and np.any(A @ new - b > tol.ROUNDING * scale):
        return None
    return np.clip(new, lo, hi), np.maximum(lam, 0.0)


def _finish(
    H: FloatArray,
    g: FloatArray,
    c: float,
    lo: FloatArray,
    hi: FloatArray,
    A: FloatArray,
    b: FloatArray,
    bc: FloatArray,
    u: FloatArray,
    lam: FloatArray,
) -> QPOutcome:
    """A solver's answer, polished on its active set, with the best valid lower bound."""
    best_u = u
    lower = certified_lower_bound(H, g, c, lo, hi, A, bc, u, lam)
    polished = _polish(H, g, lo, hi, A, b, u)
    if polished is not None:
        pu, plam = polished
        if pu @ H @ pu + g @ pu <= u @ H @ u + g @ u + tol.ROUNDING * (1.0 + abs(float(u @ H @ u + g @ u))):
            best_u = pu
        lower = max(lower, certified_lower_bound(H, g, c, lo, hi, A, bc, pu, plam))
    value = float(best_u @ H @ best_u + g @ best_u + c)
    return QPOutcome(True, best_u, value, lower)


@dataclass(frozen=True, eq=False)
class QPBatch:
    """Results of :meth:`SmallQP.solve_batch`: :class:`QPOutcome`'s fields, one row per QP.

    Attributes
    ----------
    feasible, ok : ndarray of bool, shape ``(P,)``
    u : ndarray, shape ``(P, d)``
        NaN where a QP has no solution.
    value, lower : ndarray, shape ``(P,)``
    """

    feasible: Any
    u: FloatArray
    value: FloatArray
    lower: FloatArray
    ok: Any


class SmallQP:
    """A reusable solver of small dense QPs (one HiGHS instance kept; Clarabel and DAQP set up per solve).

    Parameters
    ----------
    backend : {"highs", "clarabel", "daqp"}
        The QP solver. A HiGHS or DAQP solve that ends in an error status (iteration
        limit, cycling, a singular ``H`` DAQP's regularization cannot handle) is retried
        with Clarabel when it is installed (it is a dependency of cvxpy).
    """

    def __init__(self, backend: str = "highs") -> None:
        if backend not in QP_BACKENDS:
            raise ValidationError(f"`qp` must be one of {list(QP_BACKENDS)}; got {backend!r}.")
        self.backend = backend
        self.solves = 0
        self.failures = 0
        self.retries = 0
        self._h: highspy.Highs | None = None
        if backend == "clarabel":
            _clarabel()
        if backend == "daqp":
            _daqp()

    # ------------------------------------------------------------------ the entry point
    def solve(
        self,
        H: FloatArray,
        g: FloatArray,
        c: float,
        lo: FloatArray,
        hi: FloatArray,
        A: FloatArray,
        b: FloatArray,
        b_cert: FloatArray | None = None,
    ) -> QPOutcome:
        """Solve ``min u'Hu + g'u + c`` s.t. ``lo <= u <= hi``, ``A u <= b`` (``H`` PSD, ``A`` ``(m, d)``).

        ``b_cert`` (default ``b``) are the right-hand sides the lower bound is certified
        for: solving with rows tightened by a margin (``b < b_cert``) gives candidates
        strictly inside the true constraints while the bound stays one of the true problem.
        """
        self.solves += 1
        return self._solve(H, g, c, lo, hi, A, b, b_cert)

    def solve_batch(
        self,
        H: FloatArray,
        g: FloatArray,
        c: FloatArray,
        lo: FloatArray,
        hi: FloatArray,
        A: FloatArray,
        b: FloatArray,
        b_cert: FloatArray,
    ) -> QPBatch:
        """:meth:`solve` of ``P`` QPs of one shape over one box ``lo, hi`` ``(d,)``.

        ``H (P, d, d)``, ``g (P, d)``, ``c (P,)``, ``A (P, m, d)``, ``b, b_cert (P, m)``.

        Two variables go through one vectorized face enumeration for the whole batch
        (:func:`_solve_2d_batch`; with the ``"daqp"`` backend only for ``P >= 2`` QPs of at
        most ``_FACES_MAX_ROWS`` rows, where it is faster than DAQP); the QPs it leaves
        (degenerate ones, constant rows) and every QP of other sizes take the path of
        :meth:`solve`. Same answers as ``P`` calls of :meth:`solve`, counted as ``P`` solves.
        """
        P, d = g.shape
        self.solves += P
        feasible = np.ones(P, dtype=bool)
        ok = np.ones(P, dtype=bool)
        u = np.full((P, d), np.nan)
        value = np.full(P, math.inf)
        lower = np.full(P, -math.inf)
        todo = np.ones(P, dtype=bool)
        tried = np.zeros(P, dtype=bool)  # the face enumeration already failed on these
        # the face enumeration against DAQP (benchmarks/README.md, QP section): 2-14x faster
        # for batches of rows up to 12, even at 16, slower beyond and for one QP
        faces = self.backend != "daqp" or (P >= 2 and A.shape[1] <= _FACES_MAX_ROWS)
        if d == 2 and faces and not np.any(lo > hi):
            # QPs with a constant row take the scalar path (which drops the row)
            const = np.abs(A).max(axis=2, initial=0.0) <= _ZERO_ROW * (1.0 + np.abs(b_cert))
            batch = np.flatnonzero(~const.any(axis=1))
            if batch.size:
                st, ub, val, low = _solve_2d_batch(
                    H[batch], g[batch], c[batch], lo, hi, A[batch], b[batch], b_cert[batch]
                )
                solved, empty = batch[st == _SOLVED], batch[st == _INFEASIBLE]
                u[solved], value[solved], lower[solved] = ub[st == _SOLVED], val[st == _SOLVED], low[st == _SOLVED]
                feasible[empty], lower[empty] = False, math.inf
                todo[solved] = todo[empty] = False
                tried[batch] = True
        for p in np.flatnonzero(todo):
            out = self._solve(H[p], g[p], float(c[p]), lo, hi, A[p], b[p], b_cert[p], faces=not tried[p])
            feasible[p], ok[p], value[p], lower[p] = out.feasible, out.ok, out.value, out.lower
            if out.u is not None:
                u[p] = out.u
        return QPBatch(feasible, u, value, lower, ok)

    def _solve(
        self,
        H: FloatArray,
        g: FloatArray,
        c: float,
        lo: FloatArray,
        hi: FloatArray,
        A: FloatArray,
        b: FloatArray,
        b_cert: FloatArray | None,
        faces: bool = True,
    ) -> QPOutcome:
        bc = b if b_cert is None else b_cert
        A, b, bc, ok = _drop_constant_rows(A, b, bc)
        if not ok or np.any(lo > hi):
            return QPOutcome(False, None, math.inf, math.inf)
        # DAQP is as fast as the interval solution in one variable and 6x faster than a
        # face enumeration of one QP in two: with it, the hand-written paths are not used here
        hand = self.backend != "daqp"
        if H.shape[0] == 1 and hand:
            out = _solve_1d(H, g, c, lo, hi, A, b)
            if b_cert is None:
                return out
            true = _solve_1d(H, g, c, lo, hi, A, bc)
            if not out.feasible:
                return true
            return QPOutcome(True, out.u, out.value, min(true.lower, out.value))
        if H.shape[0] == 2 and faces and hand:
            found = _solve_2d(H, g, c, lo, hi, A, b, bc)
            if found is not None:
                return found
        res = self._dispatch(H, g, c, lo, hi, A, b, bc)
        if not res.feasible and b_cert is not None and np.any(b < bc):
            # infeasible only with the margin: the bound must be the true problem's
            res = self._dispatch(H, g, c, lo, hi, A, bc, bc)
        return res

    def _dispatch(
        self,
        H: FloatArray,
        g: FloatArray,
        c: float,
        lo: FloatArray,
        hi: FloatArray,
        A: FloatArray,
        b: FloatArray,
        bc: FloatArray,
    ) -> QPOutcome:
        if self.backend != "clarabel":
            res = (
                self._highs(H, g, c, lo, hi, A, b, bc)
                if self.backend == "highs"
                else _daqp_solve(H, g, c, lo, hi, A, b, bc)
            )
            if res is not None:
                return res
            self.retries += 1
            try:
                _clarabel()
            except MissingDependencyError:
                self.failures += 1
                return QPOutcome(True, None, math.inf, -math.inf, ok=False)
        res = _clarabel_solve(H, g, c, lo, hi, A, b, bc)
        if res is None:
            self.failures += 1
            return QPOutcome(True, None, math.inf, -math.inf, ok=False)
        return res

    # ------------------------------------------------------------------ HiGHS
    def _highs(
        self,
        H: FloatArray,
        g: FloatArray,
        c: float,
        lo: FloatArray,
        hi: FloatArray,
        A: FloatArray,
        b: FloatArray,
        bc: FloatArray,
    ) -> QPOutcome | None:
        if self._h is None:
            # the candidates are re-checked at 1e-9 of the problem's scale: keep HiGHS below it
            self._h = new_qp_highs()
        h = self._h
        # HiGHS's active-set QP solver can cycle on a degenerate QP (seen on a relaxation QP
        # of 2 controls and 8 rows: no answer after minutes); bounded, it hands over to Clarabel
        d, m = H.shape[0], A.shape[0]
        status, u, lam = solve_dense_qp(h, H, g, lo, hi, A, b, c, iteration_limit=100 * (d + m) + 1000)
        if status == highspy.HighsModelStatus.kInfeasible:
            return QPOutcome(False, None, math.inf, math.inf)
        if u is None or lam is None:
            return None
        return _finish(H, g, c, lo, hi, A, b, bc, u, lam)


# ---------------------------------------------------------------------- helpers
def _drop_constant_rows(
    A: FloatArray, b: FloatArray, bc: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray, bool]:
    """Rows ``0 u <= b_j`` are checked here (``b_j`` must be >= 0 up to rounding) and dropped."""
    if A.shape[0] == 0:
        return A, b, bc, True
    scale = np.abs(A).max(axis=1)
    const = scale <= _ZERO_ROW * (1.0 + np.abs(bc))
    if not const.any():
        return A, b, bc, True
    if np.any(bc[const] < -tol.ROUNDING * (1.0 + np.abs(bc[const]))):
        return A, b, bc, False
    keep = ~const
    return A[keep], b[keep], bc[keep], True


def _solve_1d(
    H: FloatArray, g: FloatArray, c: float, lo: FloatArray, hi: FloatArray, A: FloatArray, b: FloatArray
) -> QPOutcome:
    """One variable: the rows are interval bounds, and the minimizer is the clipped vertex."""
    left, right = float(lo[0]), float(hi[0])
    a = A[:, 0]
    pos, neg = a > 0, a < 0
    if pos.any():
        right = min(right, float(np.min(b[pos] / a[pos])))
    if neg.any():
        left = max(left, float(np.max(b[neg] / a[neg])))
    if left > right:
        # infeasible unless the interval is empty by rounding alone
        if left - right > tol.ROUNDING * (1.0 + abs(left) + abs(right)):
            return QPOutcome(False, None, math.inf, math.inf)
        left = right = (left + right) / 2.0
    q, p = float(H[0, 0]), float(g[0])
    if q > 0:
        t = min(max(-p / (2.0 * q), left), right)
    else:
        t = left if p > 0 else right
    value = q * t * t + p * t + float(c)
    # the interval minimum of a convex quadratic is exact: value and bound agree
    return QPOutcome(True, np.array([t]), value, value)


def _solve_2d(
    H: FloatArray, g: FloatArray, c: float, lo: FloatArray, hi: FloatArray, A: FloatArray, b: FloatArray, bc: FloatArray
) -> QPOutcome | None:
    """One two-variable QP by :func:`_solve_2d_batch` (a batch of one); None: hand it to a solver."""
    status, u, value, lower = _solve_2d_batch(
        H[None], g[None], np.array([float(c)]), lo, hi, A[None], b[None], bc[None]
    )
    if status[0] == _FALLBACK:
        return None
    if status[0] == _INFEASIBLE:
        return QPOutcome(False, None, math.inf, math.inf)
    return QPOutcome(True, u[0], float(value[0]), float(lower[0]))


# statuses of _solve_2d_batch
_FALLBACK, _SOLVED, _INFEASIBLE = 0, 1, 2


def _solve_2d_batch(
    H: FloatArray,
    g: FloatArray,
    c: FloatArray,
    lo: FloatArray,
    hi: FloatArray,
    A: FloatArray,
    b: FloatArray,
    bc: FloatArray,
) -> tuple[Any, FloatArray, FloatArray, FloatArray]:
    r"""Two-variable QPs of one shape, ``H`` positive definite: every face of each feasible polygon tried at once.

    QP ``p`` is ``min u'H[p]u + g[p]'u + c[p]`` over ``lo <= u <= hi`` (shape ``(2,)``,
    shared), ``A[p] u <= b[p]`` (``A`` ``(P, m, 2)``, ``b`` ``(P, m)``); ``bc`` ``(P, m)``
    are the true right-hand sides the bound is certified for (``b <= bc``, see
    :meth:`SmallQP.solve`).

    The minimizer of a strictly convex QP is the minimizer over the affine hull of the
    face holding it, so among the candidates — the unconstrained minimizer, the minimizer
    on each row's line, and each pair of rows' intersection (the box's sides are rows
    too) — the feasible one of least cost is the optimum. All are computed in a few
    batched numpy calls for the whole batch (a solver's setup alone costs more than the
    QP; per-QP numpy calls cost more than the arithmetic). The bound is then certified by
    weak duality (:func:`certified_lower_bound`) with the rows' multipliers recovered from
    stationarity on the candidate's active rows, as for the solvers.

    Returns
    -------
    status : ndarray of int, shape ``(P,)``
        ``_SOLVED``; ``_INFEASIBLE`` (a Farkas certificate of the true rows ``bc``,
        :func:`_farkas_2d_batch`); ``_FALLBACK`` (the caller hands the QP to a solver) when
        ``H`` is not positive definite, when no candidate is feasible and no certificate is
        found, or when the multipliers come out negative (rounding at a degenerate vertex).
    u : ndarray, shape ``(P, 2)``
    value, lower : ndarray, shape ``(P,)``
        The objective at ``u`` and its certified lower bound (meaningful where solved).
    """
    # Every array is split by coordinate ((P, ...) per coordinate): numpy's reductions
    # over an axis of length 2 and its stacked 2x2 products cost more than the arithmetic.
    P, m = A.shape[0], A.shape[1]
    h00, h11 = H[:, 0, 0], H[:, 1, 1]
    h01 = (H[:, 0, 1] + H[:, 1, 0]) / 2.0
    det_h = h00 * h11 - h01 * h01
    ok_h = (h00 > 0.0) & (det_h > 1e-14 * (h00 * h11))
    status = np.where(ok_h, _SOLVED, _FALLBACK)
    # K = 2 H and its inverse in closed form
    inv = 1.0 / (2.0 * np.where(ok_h, det_h, 1.0))
    k00, k11, k01 = (h11 * inv)[:, None], (h00 * inv)[:, None], (-h01 * inv)[:, None]
    g0, g1 = g[:, 0], g[:, 1]
    ax = np.concatenate([A[:, :, 0], np.broadcast_to(_BOX_X, (P, 4))], axis=1)  # (P, M): the rows, box last
    ay = np.concatenate([A[:, :, 1], np.broadcast_to(_BOX_Y, (P, 4))], axis=1)
    box_rhs = np.concatenate([hi, -lo])
    rhs = np.concatenate([b, np.broadcast_to(box_rhs, (P, 4))], axis=1)
    M = m + 4
    # the unconstrained minimizer -K^-1 g
    c0x, c0y = -(k00[:, 0] * g0 + k01[:, 0] * g1), -(k01[:, 0] * g0 + k11[:, 0] * g1)
    # on row i's line: u = -K^-1 (g + mu a_i) with a_i' u = h_i (no minimizer: NaN, never feasible)
    kax, kay = k00 * ax + k01 * ay, k01 * ax + k11 * ay  # K^-1 a_i
    den = ax * kax + ay * kay
    mu = (ax * c0x[:, None] + ay * c0y[:, None] - rhs) / np.where(den > 0.0, den, np.nan)
    lx, ly = c0x[:, None] - mu * kax, c0y[:, None] - mu * kay
    # vertices: rows i < j, by Cramer's rule (parallel rows: NaN)
    i, j = _PAIRS[M] if M in _PAIRS else _pairs(M)
    axi, axj, ayi, ayj, hi_, hj_ = ax[:, i], ax[:, j], ay[:, i], ay[:, j], rhs[:, i], rhs[:, j]
    det = axi * ayj - ayi * axj
    row_max = np.maximum(np.abs(ax), np.abs(ay))
    dd = np.where(np.abs(det) > tol.ROUNDING * row_max[:, i] * row_max[:, j], det, np.nan)
    Ux = np.concatenate([c0x[:, None], lx, (hi_ * ayj - hj_ * ayi) / dd], axis=1)  # (P, K)
    Uy = np.concatenate([c0y[:, None], ly, (axi * hj_ - axj * hi_) / dd], axis=1)
    slack_tol = tol.ROUNDING * (1.0 + np.abs(rhs))
    slack = Ux[:, :, None] * ax[:, None, :] + Uy[:, :, None] * ay[:, None, :] - rhs[:, None, :]
    feasible = np.all(slack <= slack_tol[:, None, :], axis=2)
    empty = (status == _SOLVED) & ~feasible.any(axis=1)
    if empty.any():
        rows_e = np.stack([ax[empty], ay[empty]], axis=2)
        rhs_true = np.concatenate([bc[empty], np.broadcast_to(box_rhs, (int(empty.sum()), 4))], axis=1)
        status[empty] = np.where(_farkas_2d_batch(rows_e, rhs_true), _INFEASIBLE, _FALLBACK)
    h00c, h11c, h01c, g0c, g1c = h00[:, None], h11[:, None], h01[:, None], g0[:, None], g1[:, None]
    cost = Ux * (h00c * Ux + 2.0 * h01c * Uy) + Uy * (h11c * Uy) + g0c * Ux + g1c * Uy
    # among equal costs the first candidate, as a loop over the candidates would pick
    pick = np.argmin(np.where(feasible, cost, np.inf), axis=1)
    rP = np.arange(P)
    ux = np.minimum(np.maximum(Ux[rP, pick], lo[0]), hi[0])
    uy = np.minimum(np.maximum(Uy[rP, pick], lo[1]), hi[1])
    # multipliers of the rows active at u, from 2 H u + g + rows_act' lam = 0
    Hux, Huy = h00 * ux + h01 * uy, h01 * ux + h11 * uy
    on_row = ax * ux[:, None] + ay * uy[:, None] - rhs >= -tol.MULTIPLIER * (1.0 + np.abs(rhs))
    act = on_row & (status == _SOLVED)[:, None]
    n_act = act.sum(axis=1)
    rx, ry = -(2.0 * Hux + g0), -(2.0 * Huy + g1)
    lam_all = np.zeros((P, M))
    first = np.argmax(act, axis=1)
    one = np.flatnonzero(n_act == 1)
    if one.size:
        f1 = first[one]
        a1x, a1y = ax[one, f1], ay[one, f1]
        lam_all[one, f1] = (a1x * rx[one] + a1y * ry[one]) / (a1x * a1x + a1y * a1y)
    two = np.flatnonzero(n_act == 2)
    if two.size:
        # two active rows: [a e] sol = r by Cramer's rule unless they are parallel
        f2, last = first[two], M - 1 - np.argmax(act[two, ::-1], axis=1)
        a_x, a_y, e_x, e_y = ax[two, f2], ay[two, f2], ax[two, last], ay[two, last]
        r_x, r_y = rx[two], ry[two]
        d2 = a_x * e_y - a_y * e_x
        big = np.maximum(np.maximum(np.abs(a_x), np.abs(a_y)), np.maximum(np.abs(e_x), np.abs(e_y)))
        ok2 = np.abs(d2) > tol.ROUNDING * big * big
        d2 = np.where(ok2, d2, 1.0)
        lam_all[two, f2] = np.where(ok2, (r_x * e_y - r_y * e_x) / d2, 0.0)
        lam_all[two, last] = np.where(ok2, (a_x * r_y - a_y * r_x) / d2, 0.0)
        n_act[two[~ok2]] = 3  # left to least squares
    for p in np.flatnonzero(n_act >= 3):
        idx = np.flatnonzero(act[p])
        sol, *_ = np.linalg.lstsq(np.stack([ax[p, idx], ay[p, idx]]), np.array([rx[p], ry[p]]), rcond=None)
        lam_all[p, idx] = sol
    scale = 1.0 + np.where(act, np.abs(lam_all), 0.0).max(axis=1)
    negative = np.any(act & (lam_all < -tol.ACTIVE_ROW * scale[:, None]), axis=1)
    status[(status == _SOLVED) & negative] = _FALLBACK
    lam = np.maximum(lam_all[:, :m], 0.0)
    value = ux * Hux + uy * Huy + g0 * ux + g1 * uy + c
    # certified_lower_bound at (u, lam) with the true rows bc (u is in the box already)
    A0, A1 = A[:, :, 0], A[:, :, 1]
    lagr = value + (lam * (A0 * ux[:, None] + A1 * uy[:, None] - bc)).sum(axis=1)
    gx = 2.0 * Hux + g0 + (lam * A0).sum(axis=1)
    gy = 2.0 * Huy + g1 + (lam * A1).sum(axis=1)
    lower = lagr + np.minimum(gx * (lo[0] - ux), gx * (hi[0] - ux)) + np.minimum(gy * (lo[1] - uy), gy * (hi[1] - uy))
    return status, np.stack([ux, uy], axis=1), value, np.minimum(lower, value)


_BOX_X, _BOX_Y = np.array([1.0, 0.0, -1.0, 0.0]), np.array([0.0, 1.0, 0.0, -1.0])
_PAIRS: dict[int, tuple[Any, Any]] = {}
_TRIPLES: dict[int, Any] = {}


def _pairs(m: int) -> tuple[Any, Any]:
    """Index pairs ``i < j`` of ``m`` rows (cached)."""
    _PAIRS[m] = np.triu_indices(m, 1)
    return _PAIRS[m]


def _triples(m: int) -> Any:
    """Index triples ``i < j < k`` of ``m`` rows, shape ``(T, 3)`` (cached)."""
    if m not in _TRIPLES:
        _TRIPLES[m] = np.array(list(itertools.combinations(range(m), 3)), dtype=np.intp)
    return _TRIPLES[m]


def _farkas_2d(rows: FloatArray, rhs: FloatArray) -> bool:
    """:func:`_farkas_2d_batch` of one system ``rows (m, 2) v <= rhs``."""
    return bool(_farkas_2d_batch(rows[None], rhs[None])[0])


def _farkas_2d_batch(rows: FloatArray, rhs: FloatArray) -> Any:
    r"""Per system ``rows[p] (m, 2) v <= rhs[p]``: True when three rows have a Farkas certificate of infeasibility.

    :math:`y \ge 0` with :math:`y^\top G = 0` and :math:`y^\top h < 0` proves
    :math:`G v \le h` empty. In the plane an infeasible system has an infeasible
    subsystem of at most three rows (Helly's theorem), and for three rows the only
    :math:`y` with :math:`y^\top G = 0` is (a multiple of) the vector of their 2x2
    minors, so every triple is checked at once. The margin (``1e-9`` of the terms'
    scale) makes a rounding error unable to fake a certificate; without one the caller
    leaves the question to the solver. Returns a bool array ``(P,)``.
    """
    P, m = rows.shape[0], rows.shape[1]
    if m < 3:
        return np.zeros(P, dtype=bool)
    trip = _triples(m)  # (T, 3)
    x, y_ = rows[:, :, 0], rows[:, :, 1]
    xi, xj, xk = x[:, trip[:, 0]], x[:, trip[:, 1]], x[:, trip[:, 2]]
    yi, yj, yk = y_[:, trip[:, 0]], y_[:, trip[:, 1]], y_[:, trip[:, 2]]
    # the minors (j k), (k i), (i j) of each triple, oriented to a nonnegative sum
    m0, m1, m2 = xj * yk - yj * xk, xk * yi - yk * xi, xi * yj - yi * xj
    sign = np.where(m0 + m1 + m2 < 0.0, -1.0, 1.0)
    m0, m1, m2 = m0 * sign, m1 * sign, m2 * sign
    nonneg = (m0 >= 0.0) & (m1 >= 0.0) & (m2 >= 0.0) & ((m0 > 0.0) | (m1 > 0.0) | (m2 > 0.0))
    h0, h1, h2 = rhs[:, trip[:, 0]], rhs[:, trip[:, 1]], rhs[:, trip[:, 2]]
    scale = np.abs(m0) * (1.0 + np.abs(h0)) + np.abs(m1) * (1.0 + np.abs(h1)) + np.abs(m2) * (1.0 + np.abs(h2))
    return np.any(nonneg & (m0 * h0 + m1 * h1 + m2 * h2 < -tol.MULTIPLIER * scale), axis=1)


def _daqp() -> Any:
    try:
        import daqp
    except ImportError as exc:  # pragma: no cover - daqp is a dependency
        raise MissingDependencyError("qp='daqp' needs the daqp package (pip install daqp).") from exc
    return daqp


# DAQP's exit flags (daqp/include/constants.h): optimal, and proven infeasible
_DAQP_OPTIMAL, _DAQP_INFEASIBLE = 1, -1


def daqp_dense_qp(
    H: FloatArray, g: FloatArray, lo: FloatArray, hi: FloatArray, A: FloatArray, b: FloatArray
) -> tuple[int, FloatArray | None, FloatArray | None]:
    """``min u'Hu + g'u`` s.t. ``lo <= u <= hi``, ``A u <= b`` by DAQP: ``(exitflag, u, row multipliers)``.

    DAQP's cost is ``0.5 u'(2H)u + g'u``; the box goes in as its simple bounds (the first
    ``d`` entries of ``bupper``/``blower``), the rows as one-sided constraints. A singular
    ``H`` is handled by DAQP's proximal-point iterations (its default ``eps_prox < 0``).
    ``u`` (clipped into the box) and the multipliers are None unless the exit flag is 1
    (optimal). Raises MissingDependencyError without DAQP.
    """
    daqp = _daqp()
    d, m = H.shape[0], A.shape[0]
    upper = np.concatenate([hi, b])
    lower = np.concatenate([lo, np.full(m, -1e30)])  # DAQP's "no lower bound"
    x, _fval, flag, info = daqp.solve(
        2.0 * H,
        np.asarray(g, dtype=np.float64),
        np.ascontiguousarray(A, dtype=np.float64),
        upper,
        lower,
        primal_tol=tol.QP_FEASIBILITY,
    )
    if flag != _DAQP_OPTIMAL:
        return int(flag), None, None
    return int(flag), np.clip(np.asarray(x, dtype=np.float64), lo, hi), np.asarray(info["lam"], dtype=np.float64)[d:]


def _daqp_solve(
    H: FloatArray, g: FloatArray, c: float, lo: FloatArray, hi: FloatArray, A: FloatArray, b: FloatArray, bc: FloatArray
) -> QPOutcome | None:
    flag, u, lam = daqp_dense_qp(H, g, lo, hi, A, b)
    if flag == _DAQP_INFEASIBLE:
        return QPOutcome(False, None, math.inf, math.inf)
    if u is None or lam is None:
        return None
    # An active-set solution is exact on its active set: when its certified bound already
    # meets its value, the polish of _finish (a least-squares KKT solve) has nothing to add.
    value = float(u @ H @ u + g @ u + c)
    lower = certified_lower_bound(H, g, c, lo, hi, A, bc, u, lam)
    if lower >= value - tol.ACTIVE_ROW * (1.0 + abs(value)):
        return QPOutcome(True, u, value, min(lower, value))
    return _finish(H, g, c, lo, hi, A, b, bc, u, lam)


def _clarabel() -> object:
    try:
        import clarabel
    except ImportError as exc:  # pragma: no cover - clarabel ships with cvxpy
        raise MissingDependencyError(
            "qp='clarabel' needs the clarabel package (installed with cvxpy: pip install cvxpy)."
        ) from exc
    return clarabel


class _CSC:
    """The four arrays of a CSC matrix, in the attributes Clarabel reads from a scipy matrix.

    Building a ``scipy.sparse.csc_matrix`` for each tiny QP costs more than solving it
    (format checks); :func:`_csc` falls back to scipy if Clarabel ever refuses this.
    """

    has_canonical_format = True
    has_sorted_indices = True
    format = "csc"

    def __init__(self, data: FloatArray, indices: Any, indptr: Any, shape: tuple[int, int]) -> None:
        self.data, self.indices, self.indptr, self.shape = data, indices, indptr, shape

    @property
    def nnz(self) -> int:
        return int(self.data.size)


_DUCK_CSC = [True]  # cleared the first time Clarabel refuses a _CSC


def _csc(M: FloatArray) -> Any:
    """A dense matrix in CSC form for Clarabel, built with numpy."""
    mask = M.T != 0.0
    indptr = np.zeros(M.shape[1] + 1, dtype=np.int64)
    np.cumsum(mask.sum(axis=1), out=indptr[1:])
    rows = np.nonzero(mask)[1].astype(np.int64)
    data = np.ascontiguousarray(M.T[mask], dtype=np.float64)
    if _DUCK_CSC[0]:
        return _CSC(data, rows, indptr, (int(M.shape[0]), int(M.shape[1])))
    return sp.csc_matrix((data, rows, indptr), shape=M.shape)


def clarabel_dense_qp(
    H: FloatArray, g: FloatArray, lo: FloatArray, hi: FloatArray, A: FloatArray, b: FloatArray
) -> tuple[str, FloatArray | None, FloatArray | None]:
    """``min u'Hu + g'u`` s.t. ``lo <= u <= hi``, ``A u <= b`` by Clarabel: ``(status, u, row multipliers)``.

    ``u`` (clipped into the box) and the multipliers are None unless the status is
    ``"Solved"`` or ``"AlmostSolved"``. Raises MissingDependencyError without Clarabel.
    """
    clarabel = _clarabel()
    d, m = H.shape[0], A.shape[0]
    eye = np.eye(d)
    P = _csc(np.triu(2.0 * H))
    rows = _csc(np.concatenate([A, eye, -eye]))
    rhs = np.concatenate([b, hi, -lo])
    settings = clarabel.DefaultSettings()  # type: ignore[attr-defined]
    settings.verbose = False
    settings.tol_gap_abs = tol.CLARABEL_TIGHT
    settings.tol_gap_rel = tol.CLARABEL_TIGHT
    settings.tol_feas = tol.CLARABEL_TIGHT
    cones = [clarabel.NonnegativeConeT(rhs.size)]  # type: ignore[attr-defined]
    q = np.asarray(g, dtype=np.float64)
    try:
        solver = clarabel.DefaultSolver(P, q, rows, rhs, cones, settings)  # type: ignore[attr-defined]
    except (AttributeError, TypeError):
        if not _DUCK_CSC[0]:
            raise
        _DUCK_CSC[0] = False
        P = _csc(np.triu(2.0 * H))
        rows = _csc(np.concatenate([A, eye, -eye]))
        solver = clarabel.DefaultSolver(P, q, rows, rhs, cones, settings)  # type: ignore[attr-defined]
    sol = solver.solve()
    status = str(sol.status)
    if status not in ("Solved", "AlmostSolved"):
        return status, None, None
    u = np.clip(np.array(sol.x, dtype=np.float64), lo, hi)
    return status, u, np.array(sol.z, dtype=np.float64)[:m]


def dense_qp(
    H: FloatArray, f: FloatArray, lo: FloatArray, hi: FloatArray, A: FloatArray, b: FloatArray
) -> tuple[FloatArray, FloatArray] | None:
    """``argmin ½ x'Hx + f'x`` s.t. ``lo <= x <= hi``, ``A x <= b`` (``H`` positive definite).

    daqp (a dual active-set method: tens of microseconds for the few dozen variables and
    rows of a trust-region step) when it is installed and solves it; Clarabel otherwise.

    Returns
    -------
    (x, lam) or None
        The solution ``(n,)`` and the row multipliers ``(m,)`` (``>= 0``); None when the QP
        is infeasible or neither solver answers.
    """
    try:
        import daqp
    except ImportError:
        daqp = None
    n, m = H.shape[0], A.shape[0]
    if daqp is not None:
        upper = np.concatenate([hi, b])
        lower = np.concatenate([lo, np.full(m, -1e30)])
        x, _, flag, info = daqp.solve(
            np.ascontiguousarray(H),
            np.ascontiguousarray(f),
            np.ascontiguousarray(A),
            upper,
            lower,
            np.zeros(n + m, dtype=np.int32),
        )
        if flag in (1, 2):  # optimal, soft optimal
            lam = np.maximum(np.asarray(info["lam"], dtype=np.float64)[n:], 0.0)
            return np.clip(np.asarray(x, dtype=np.float64), lo, hi), lam
        if flag == -1:  # primal infeasible
            return None
    try:
        _, x, lam = clarabel_dense_qp(H / 2.0, f, lo, hi, A, b)
    except MissingDependencyError:
        return None
    return None if x is None or lam is None else (x, np.maximum(lam, 0.0))


def _clarabel_solve(
    H: FloatArray, g: FloatArray, c: float, lo: FloatArray, hi: FloatArray, A: FloatArray, b: FloatArray, bc: FloatArray
) -> QPOutcome | None:
    status, u, lam = clarabel_dense_qp(H, g, lo, hi, A, b)
    if status == "PrimalInfeasible":
        return QPOutcome(False, None, math.inf, math.inf)
    if u is None or lam is None:
        return None
    return _finish(H, g, c, lo, hi, A, b, bc, u, lam)


def sparse_qp_lower_bound(
    H: sp.sparray,
    g: FloatArray,
    c: float,
    lo: FloatArray,
    hi: FloatArray,
    A: sp.sparray,
    b: FloatArray,
    E: sp.sparray,
    e: FloatArray,
) -> tuple[float, FloatArray | None]:
    r"""A certified lower bound of a sparse convex QP with equality rows.

    The QP is :math:`\min\{v^\top H v + g^\top v + c : l \le v \le h,\ A v \le b,\ E v = e\}`.

    For the larger relaxation QPs of the cell search (a few hundred variables with
    sparse rows), where the dense path's factorizations dominate. Clarabel solves the QP
    (``H`` symmetric PSD, every bound finite); the bound is then re-derived from its primal and
    dual values as :func:`certified_lower_bound` does: with :math:`\lambda \ge 0` and any
    :math:`\mu`, the Lagrangian :math:`f(v) + \lambda^\top (A v - b) + \mu^\top (E v - e)`
    is convex and equals at most :math:`f` on the feasible set, so its tangent plane at
    Clarabel's point, minimized over the box, is a lower bound whatever Clarabel's
    accuracy (which then only costs tightness).

    Returns
    -------
    lower : float
        ``inf`` when Clarabel proves the QP infeasible, ``-inf`` when it fails.
    v : ndarray, shape ``(n,)``, or None
        Clarabel's primal point, clipped into the box (None unless solved).
    """
    clarabel = _clarabel()
    n, m, k = H.shape[0], A.shape[0], E.shape[0]
    # [E; A; I; -I] assembled from triplets in one go (scipy's vstack costs more than the solve)
    Ec, Ac = sp.coo_array(E), sp.coo_array(A)
    idx = np.arange(n)
    rows = sp.csc_array(
        (
            np.concatenate([Ec.data, Ac.data, np.ones(n), -np.ones(n)]),
            (
                np.concatenate([Ec.row, k + Ac.row, k + m + idx, k + m + n + idx]),
                np.concatenate([Ec.col, Ac.col, idx, idx]),
            ),
        ),
        shape=(k + m + 2 * n, n),
    )
    rhs = np.concatenate([e, b, hi, -lo])
    settings = clarabel.DefaultSettings()  # type: ignore[attr-defined]
    settings.verbose = False
    # looser than the dense QPs': only the certified bound below is used, and its loss of
    # tightness (about the tolerance) costs no cells, while the last interior-point
    # iterations do cost time
    settings.tol_gap_abs = tol.CLARABEL_CERTIFIED
    settings.tol_gap_rel = tol.CLARABEL_CERTIFIED
    settings.tol_feas = tol.CLARABEL_CERTIFIED_FEASIBILITY
    cones = [clarabel.ZeroConeT(k), clarabel.NonnegativeConeT(m + 2 * n)]  # type: ignore[attr-defined]
    Hc = sp.coo_array(H)
    up = Hc.row <= Hc.col
    P = sp.csc_array((2.0 * Hc.data[up], (Hc.row[up], Hc.col[up])), shape=(n, n))
    q = np.asarray(g, dtype=np.float64)
    solver = clarabel.DefaultSolver(P, q, rows, rhs, cones, settings)  # type: ignore[attr-defined]
    sol = solver.solve()
    status = str(sol.status)
    if status == "PrimalInfeasible":
        return math.inf, None
    if status not in ("Solved", "AlmostSolved"):
        return -math.inf, None
    v = np.clip(np.array(sol.x, dtype=np.float64), lo, hi)
    z = np.array(sol.z, dtype=np.float64)
    mu, lam = z[:k], np.maximum(z[k : k + m], 0.0)
    Hv = H @ v
    val = float(v @ Hv + g @ v + c + lam @ (A @ v - b) + mu @ (E @ v - e))
    grad = 2.0 * Hv + g + A.T @ lam + E.T @ mu
    val += float(np.minimum(grad * (lo - v), grad * (hi - v)).sum())
    return val, v
