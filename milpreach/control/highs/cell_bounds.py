r"""Bounds of control cells over an MPC horizon: batched CROWN through the steps, and the linearized cost bound.

The cell search (:mod:`milpreach.control.highs.cells`) bounds batches of cells of the
stacked controls ``(B, N, n_u)``. For every cell and trajectory copy (nominal, or a
perturbation scenario as a shift of the controls), :func:`cell_bounds` runs CROWN step by
step and composes the one-step bounds into linear bounds of every state in the cell's
controls (the paper's Theorem 1); :func:`linearized_lb` bounds the step's convex cost
below by its tangent at a trajectory, one linear function of the whole trajectory carried
back through every step's relaxed network, with the tangent points and the unstable
neurons' lower slopes optimized per cell.
"""

from __future__ import annotations

import itertools
import math
import weakref
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

from milpreach.bounds.crown import concretize, crown_preactivations, relu_relaxation
from milpreach.bounds.recursion import skip_connection, substitute
from milpreach.core.nndm import NNDM
from milpreach.core.validation import FloatArray

#: The Adam step of the lower slopes in :func:`linearized_lb`.
SLOPE_STEP = 0.3
_ADAM_BETA1, _ADAM_BETA2 = 0.9, 0.999

__all__ = [
    "SLOPE_STEP",
    "BoundsBatch",
    "CopyBounds",
    "Linearized",
    "Net",
    "cell_bounds",
    "gather",
    "linearized_lb",
    "net_of",
    "nominal_pres",
    "separable_argmin",
    "separable_min",
]


class Net:
    """The NNDM's arrays in the shapes the cell code uses."""

    def __init__(self, dyn: NNDM) -> None:
        self.net = dyn.net
        self.nx, self.nu, self.dt = dyn.state_dim, dyn.control_dim, float(dyn.dt)
        self.W = [np.asarray(w) for w in dyn.net.weights]
        self.b = [np.asarray(b) for b in dyn.net.biases]
        self.hidden = len(self.W) - 1


class BoundsBatch:
    """The arrays of one :func:`cell_bounds` call, ``(B, ...)``, shared by its :class:`CopyBounds` views."""

    __slots__ = ("memo", "pres", "shi", "slo", "stacked")

    def take(self, rows: Sequence[int]) -> BoundsBatch:
        """The batch of items ``rows`` only (a copy; the memo is not kept)."""
        ix = np.asarray(rows, dtype=np.intp)
        return BoundsBatch(
            [[(lo[ix], hi[ix]) for lo, hi in step] for step in self.pres],
            self.slo[ix],
            self.shi[ix],
            tuple(a[ix] for a in self.stacked),  # type: ignore[arg-type]
        )

    def __init__(
        self,
        pres: list[list[tuple[FloatArray, FloatArray]]],
        slo: FloatArray,
        shi: FloatArray,
        stacked: tuple[FloatArray, FloatArray, FloatArray, FloatArray],
    ) -> None:
        # the linear bounds of every step stacked, (B, N, ...): each step's are views of
        # them (CopyBounds.lins), not a second copy
        self.pres, self.slo, self.shi, self.stacked = pres, slo, shi, stacked
        # arrays a caller derives from the whole batch once, for every cell that asks
        self.memo: dict[str, FloatArray] = {}


class CopyBounds:
    """CROWN over one cell for one trajectory copy (nominal or a scenario): item ``k`` of a :class:`BoundsBatch`.

    Attributes
    ----------
    slo, shi : ndarray, shape ``(N, n_x)``
        State boxes of ``x_1..x_N``.
    unstable : int
    pre : list of list of (ndarray, ndarray)
        ``[step][layer] -> (lo, hi)``, each ``(n_l,)`` (views made on first use: most
        cells are pruned before anyone reads them).
    lins : list of (ndarray, ndarray, ndarray, ndarray)
        ``x_i`` in ``[Ll u + ll, Lu u + lu]`` per step.
    stacked : tuple of ndarray
        The same linear bounds stacked over the steps: ``(N, n_x, d), (N, n_x), (N, n_x, d), (N, n_x)``.
    """

    __slots__ = ("batch", "k", "shi", "slo", "unstable")

    def __init__(self, batch: BoundsBatch, k: int, unstable: int) -> None:
        self.batch, self.k, self.unstable = batch, k, unstable
        self.slo, self.shi = batch.slo[k], batch.shi[k]

    def __reduce__(self) -> tuple[type, tuple[BoundsBatch, int, int]]:
        # the views are rebuilt from the batch (pickled once for all of its copies)
        return CopyBounds, (self.batch, self.k, self.unstable)

    @property
    def pre(self) -> list[list[tuple[FloatArray, FloatArray]]]:
        k = self.k
        return [[(lo[k], hi[k]) for lo, hi in step] for step in self.batch.pres]

    @property
    def lins(self) -> list[tuple[FloatArray, FloatArray, FloatArray, FloatArray]]:
        L1, l1, L2, l2 = self.stacked
        return [(L1[i], l1[i], L2[i], l2[i]) for i in range(L1.shape[0])]

    @property
    def stacked(self) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        k, st = self.k, self.batch.stacked
        return st[0][k], st[1][k], st[2][k], st[3][k]


def gather(copies: Sequence[CopyBounds], field: str, t: int | None = None) -> FloatArray:
    """``np.stack`` of one field (``"slo"``, ``"shi"`` or ``"stacked"`` item ``t``) over ``copies``.

    When the copies are evenly spaced items of one batch (the nominal copies of the
    cells of one :func:`cell_bounds` call), a slice of the batch's array: no copy.
    """
    first = copies[0]
    batch = first.batch
    n = len(copies)
    step = copies[1].k - first.k if n > 1 else 1
    arr = getattr(batch, field) if t is None else batch.stacked[t]
    # (comprehensions, not a generator: this runs for every batch of new cells)
    ks = [c.k for c in copies]
    if step > 0 and ks == list(range(first.k, first.k + n * step, step)) and len({id(c.batch) for c in copies}) == 1:
        return arr[first.k : first.k + (n - 1) * step + 1 : step]
    return np.stack([arr[c.k] if c.batch is batch else _field(c, field, t) for c in copies])


def _field(cb: CopyBounds, field: str, t: int | None) -> FloatArray:
    return getattr(cb, field) if t is None else cb.stacked[t]


def _einsum_mv(A: FloatArray, v: FloatArray) -> FloatArray:
    return np.einsum("bmn,bn->bm", A, v)


def cell_bounds(
    net: Net, x: FloatArray, lo: FloatArray, hi: FloatArray, shift: FloatArray, backward: bool = True
) -> list[CopyBounds]:
    r"""CROWN bounds of the copies with controls ``u + shift`` over a batch of cells ``[lo, hi]`` ``(B, N, n_u)``.

    ``shift`` is ``(N, n_u)`` or one shift per cell, ``(B, N, n_u)``.

    Per step, one CROWN pass over the box of ``(x_i, u_i + shift_i)`` gives every
    pre-activation bound and the one-step linear bounds of :math:`x_{i+1}` in
    :math:`(x_i, u_i)`; they are substituted into bounds of :math:`x_{i+1}` in the cell's
    controls (the paper's Theorem 1), and the state box is the intersection of that
    recursion and the one-step concretization (both sound). The linear bounds returned
    are in the *unshifted* controls ``u``.

    ``backward`` (the default) substitutes as the paper does, from :math:`x_{i+1}` back
    through :math:`x_i, \dots, x_1` (:func:`_substitute_back`, ``i`` products per step,
    :math:`O(N^2)` per cell): each row picks the upper or lower one-step bound by the
    sign of its own accumulated coefficient, so its bounds are never looser than the
    forward substitution's (``backward=False``: the one-step rows rewritten through the
    bounds of :math:`x_i` already formed, ``N`` products), and on the Pendulum at
    ``N = 5`` much tighter on the last steps.
    """
    B, N, nu = lo.shape
    nx, dt = net.nx, net.dt
    d = N * nu
    shift = np.broadcast_to(shift, lo.shape)
    slo_c = lo + shift
    shi_c = hi + shift
    c = ((slo_c + shi_c) / 2.0).reshape(B, d)
    r = ((shi_c - slo_c) / 2.0).reshape(B, d)
    Rlo = np.broadcast_to(x, (B, nx)).copy()
    Rhi = Rlo.copy()
    Ll = np.zeros((B, nx, d))
    ll = Rlo.copy()
    Lu = np.zeros((B, nx, d))
    lu = Rlo.copy()
    pres: list[list[tuple[FloatArray, FloatArray]]] = []
    slo_all, shi_all, lins_all = [], [], []
    steps: list[FloatArray] = []  # [[S_up, s_up], [S_lo, s_lo]] of each step, (B, 2 n_x, n_x + n_u + 1)
    for i in range(N):
        cols = slice(i * nu, (i + 1) * nu)
        zlo = np.concatenate([Rlo, slo_c[:, i]], axis=1)
        zhi = np.concatenate([Rhi, shi_c[:, i]], axis=1)
        pre, _, (A_lo, b_lo, A_up, b_up) = crown_preactivations(net.net, zlo, zhi)
        pres.append(pre)
        # the one-step bounds of x_{i+1} in (x_i, u_i), as recursion.step_bounds
        S_lo, s_lo, S_up, s_up = skip_connection(A_lo, b_lo, A_up, b_up, nx, dt)
        if backward:
            steps.append(
                np.concatenate(
                    [
                        np.concatenate([S_up, s_up[:, :, None]], axis=2),
                        np.concatenate([S_lo, s_lo[:, :, None]], axis=2),
                    ],
                    axis=1,
                )
            )
            Lu, lu, Ll, ll = _substitute_back(steps, x, nx, nu, d)
        else:
            # Theorem 1 forwards: the one-step rows [upper; -lower] on x_i take the bounds of
            # x_i in the cell's controls, stacked [[Lu, lu], [Ll, ll]]
            rows = np.concatenate([S_up[:, :, :nx], -S_lo[:, :, :nx]], axis=1)
            known = np.concatenate(
                [np.concatenate([Lu, lu[:, :, None]], axis=2), np.concatenate([Ll, ll[:, :, None]], axis=2)], axis=1
            )
            new = substitute(rows, known, nx)
            Lu, lu = new[:, :nx, :d], new[:, :nx, d] + s_up
            Ll, ll = -new[:, nx:, :d], s_lo - new[:, nx:, d]
            Ll[:, :, cols] += S_lo[:, :, nx:]
            Lu[:, :, cols] += S_up[:, :, nx:]
        rec_lo = concretize(Ll, ll, c, r, upper=False)
        rec_hi = concretize(Lu, lu, c, r, upper=True)
        if i == 0:
            # from a point the one-step concretization is the recursion's box itself
            Rlo, Rhi = rec_lo, rec_hi
        else:
            zc, zr = (zlo + zhi) / 2.0, (zhi - zlo) / 2.0
            Rlo = np.maximum(rec_lo, concretize(S_lo, s_lo, zc, zr, upper=False))
            Rhi = np.minimum(rec_hi, concretize(S_up, s_up, zc, zr, upper=True))
        # two sound boxes of one set cannot be disjoint; rounding can cross them
        Rlo, Rhi = np.minimum(Rlo, Rhi), np.maximum(Rlo, Rhi)
        slo_all.append(Rlo)
        shi_all.append(Rhi)
        # in the unshifted controls: L (u + shift) + l = L u + (L shift + l)
        sv = shift.reshape(B, d)
        lins_all.append((Ll, ll + _einsum_mv(Ll, sv), Lu, lu + _einsum_mv(Lu, sv)))
    slo_s, shi_s = np.stack(slo_all, axis=1), np.stack(shi_all, axis=1)
    stacked = tuple(np.stack([lin[t] for lin in lins_all], axis=1) for t in range(4))  # (B, N, ...)
    # unstable neurons per cell, counted in one pass over every (step, layer)
    unstable = sum(np.count_nonzero((a < 0.0) & (bb > 0.0), axis=1) for step in pres for a, bb in step)
    batch = BoundsBatch(pres, slo_s, shi_s, stacked)  # type: ignore[arg-type]
    return [CopyBounds(batch, k, n) for k, n in enumerate(unstable.tolist())]


def _substitute_back(
    steps: Sequence[FloatArray], x: FloatArray, nx: int, nu: int, d: int
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    r"""Theorem 1 backwards: linear bounds of :math:`x_k` (``k = len(steps)``) in the stacked controls ``(B, d)``.

    ``steps[j]`` stacks ``[[S_up, s_up], [S_lo, s_lo]]`` of :math:`x_{j+1}` in
    :math:`(x_j, u_j)`, ``(B, 2 n_x, n_x + n_u + 1)``. The rows ``[upper; -lower]`` of
    :math:`x_k` are rewritten through :math:`x_{k-1}, \dots, x_1` by
    :func:`~milpreach.bounds.recursion.substitute` (as
    :func:`~milpreach.bounds.recursion.substitute_steps`), and :math:`x_0` is the point
    ``x``. Returns ``(Lu, lu, Ll, ll)``: ``(B, n_x, d), (B, n_x)`` each, zero on the
    controls of steps ``>= k``.
    """
    k = len(steps)
    last = steps[-1]
    B = last.shape[0]
    # running rows: coefficients on x_j, on the controls, and the bias
    M = np.concatenate([last[:, :nx], -last[:, nx:]], axis=1)
    Mx = M[:, :, :nx]
    U = np.zeros((B, 2 * nx, d))
    U[:, :, (k - 1) * nu : k * nu] = M[:, :, nx : nx + nu]
    bias = M[:, :, -1].copy()
    for j in range(k - 2, -1, -1):
        new = substitute(Mx, steps[j], nx)  # (B, 2 n_x, n_x + n_u + 1)
        Mx = new[:, :, :nx]
        U[:, :, j * nu : (j + 1) * nu] += new[:, :, nx : nx + nu]
        bias += new[:, :, -1]
    bias += Mx @ x
    return U[:, :nx], bias[:, :nx], -U[:, nx:], -bias[:, nx:]


def nominal_pres(noms: Sequence[CopyBounds]) -> list[list[tuple[FloatArray, FloatArray]]]:
    """The pre-activation bounds ``[step][layer] -> (lo, hi)``, each ``(B, n_l)``, of copies of one batch or several."""
    batch = noms[0].batch
    if all(c.batch is batch for c in noms):
        ks = np.array([c.k for c in noms])
        return [[(lo[ks], hi[ks]) for lo, hi in step] for step in batch.pres]
    per = [c.pre for c in noms]
    return [
        [(np.stack([q[i][j][0] for q in per]), np.stack([q[i][j][1] for q in per])) for j in range(len(per[0][i]))]
        for i in range(len(per[0]))
    ]


class Linearized(NamedTuple):
    r"""What :func:`linearized_lb` found on a batch of cells.

    Attributes
    ----------
    lb : ndarray, shape ``(B,)``
        The bounds.
    u : ndarray, shape ``(B, N n_u)``
        The minimizing controls of the best round (points of the cells).
    tangents : ndarray, shape ``(B, N + 1, n_x)``
        The last tangent points (to warm-start the cells' children).
    slopes : ndarray, shape ``(B, N * sum(n_l))``
        The last lower slopes (likewise).
    coef, base : ndarray, shapes ``(B, N n_u)`` and ``(B,)``
        The best round's bound as a function of the controls: the cost is at least
        :math:`\beta + \sum_j (r_j u_j - a_j) u_j` at every ``u`` of the cell (``a`` the
        ``coef``, ``r`` the ``r_diag``), so also on any sub-cell, where its minimum is a
        bound of the sub-cell without a CROWN pass (:func:`separable_min`).
    """

    lb: FloatArray
    u: FloatArray
    tangents: FloatArray
    slopes: FloatArray
    coef: FloatArray
    base: FloatArray


def separable_argmin(
    coef: FloatArray, base: FloatArray, r: FloatArray, lo: FloatArray, hi: FloatArray
) -> tuple[FloatArray, FloatArray]:
    r"""Minima and minimizers of :math:`\beta + \sum_j (r_j u_j - a_j) u_j` over boxes ``(B, d)`` (``r >= 0``).

    Separable: each coordinate at its own minimizer clipped to its interval (an end of it
    where :math:`r_j = 0`, by the sign of :math:`a_j`). Returns ``(B,)`` and ``(B, d)``.
    """
    with np.errstate(divide="ignore", invalid="ignore"):
        free = np.where(r > 0.0, coef / (2.0 * r), np.where(coef > 0.0, hi, lo))
    u = np.clip(free, lo, hi)
    return base + np.einsum("bd,bd->b", r * u - coef, u), u


def separable_min(coef: FloatArray, base: FloatArray, r: FloatArray, lo: FloatArray, hi: FloatArray) -> FloatArray:
    """The minima of :func:`separable_argmin`."""
    return separable_argmin(coef, base, r, lo, hi)[0]


def linearized_lb(
    net: Net,
    x: FloatArray,
    refs: FloatArray,
    weights: Sequence[FloatArray],
    c0: float,
    r_diag: FloatArray,
    lo: FloatArray,
    hi: FloatArray,
    pres: list[list[tuple[FloatArray, FloatArray]]],
    y0: FloatArray,
    iterations: int,
    damping: float,
    stop_at: float = math.inf,
    slopes0: FloatArray | None = None,
    slope_step: float = SLOPE_STEP,
) -> Linearized:
    r"""Cost bounds of a batch of cells from one CROWN pass of the linearized cost through the whole horizon.

    A convex stage cost lies above its tangent at any point :math:`y^0_i`:
    :math:`q_i(y) \ge q_i(y^0_i) + g_i^\top (y - y^0_i)`, :math:`g_i = \nabla q_i(y^0_i)`.
    The linear function :math:`\sum_i g_i^\top x_i` of the whole trajectory is bounded
    below on the cell by one backward CROWN pass from :math:`x_N` to :math:`x_0`, through
    every step's network with the cell's per-step relaxations (``pres``): a single row
    whose relaxation choices follow its own signs, where the coordinate bounds of the
    relaxation QP (:meth:`~milpreach.control.highs.cell_qps.CellQPs.crown_qp_lb`) choose per state coordinate and
    lose the cancellations between coordinates and steps. With ``R`` diagonal (else its
    least eigenvalue, :math:`u^\top R u \ge \lambda |u|^2`) the control cost and the
    pass's linear term in :math:`u` separate: the bound is closed form.

    The bound holds for every tangent point and every lower slope in ``[0, 1]`` of the
    unstable neurons, and its best value over both is the minimum of the convex QP over
    the triangle relaxation of every neuron (Lagrangian duality: the tangent's gradient is
    the multiplier of the states, the slopes those of the neurons, as in α-CROWN). Each
    round takes one ascent step on both, from the relaxed trajectory :math:`\tilde x` of
    the pass at its minimizing controls :math:`\tilde u` (each neuron on the line its
    sign chose) and its pre-activations :math:`\tilde z`:

    - the tangent points move ``damping`` of the way to :math:`\tilde x` (the bound's
      gradient in :math:`g_i` is :math:`\tilde x_i - y^0_i`);
    - an unstable neuron whose lower line :math:`a \ge s z` the pass used with
      coefficient :math:`c < 0` has gradient :math:`-c \tilde z` in :math:`s`; the slopes
      take an Adam step (Kingma, Ba, ICLR 2015; the optimizer of α-CROWN: Xu et al.,
      ICLR 2021) of ``slope_step`` and are clipped to ``[0, 1]``.

    The best bound of all rounds is kept; a cell leaves the rounds once its bound reaches
    ``stop_at``.

    Parameters
    ----------
    weights : sequence of ndarray
        The stage weights of :math:`x_1, \dots, x_N` (``Q``, ..., ``Q_f``).
    c0 : float
        The constant stage cost of :math:`x_0`.
    r_diag : ndarray, shape ``(N n_u,)``
        The diagonal of ``R``'s block diagonal (or its least eigenvalue repeated).
    lo, hi : ndarray, shape ``(B, N, n_u)``
    pres : list of list of (ndarray, ndarray)
        ``[step][layer] -> (lo, hi)`` of the nominal copies, ``(B, n_l)``.
    y0 : ndarray, shape ``(B, N + 1, n_x)``
        The first tangent points (``y0[:, 0]`` is ignored).
    stop_at : float
        A cell takes no more rounds once its bound reaches this value (the incumbent's cut).
    slopes0 : ndarray, shape ``(B, N * sum(n_l))``, optional
        First lower slopes of the neurons, steps then layers flattened (the parents' last
        ones); used for the neurons unstable on the cell, whose default is CROWN's.
    slope_step : float
        The Adam step of the slopes.

    Returns
    -------
    Linearized
    """
    B, N, nu = lo.shape
    nx, dt, L = net.nx, net.dt, net.hidden
    # every (step, layer)'s neurons side by side, steps then layers: (B, K) arrays of the
    # upper slopes, upper intercepts, lower slopes and unstable masks, and the columns of
    # (step i, layer l) at cols[i L + l]
    widths = [w.shape[0] for w in net.W[:L]] * N
    ends = np.cumsum([0, *widths]).tolist()
    cols = [slice(a, b) for a, b in itertools.pairwise(ends)]
    lo_all = np.concatenate([a for step in pres for a, _ in step], axis=1)
    hi_all = np.concatenate([b for step in pres for _, b in step], axis=1)
    su_all, tu_all, sl_all = relu_relaxation(lo_all, hi_all)
    sl_all = sl_all.astype(np.float64)
    un_all = (lo_all < 0.0) & (hi_all > 0.0)
    if slopes0 is not None:
        sl_all = np.where(un_all, slopes0, sl_all)
    WT = [w.T for w in net.W]
    lo_f, hi_f = lo.reshape(B, -1), hi.reshape(B, -1)
    r = np.broadcast_to(r_diag, (B, N * nu))
    ref = refs[1:]
    sym = [w + w.T for w in weights]
    best = np.full(B, -np.inf)
    best_u = (lo_f + hi_f) / 2.0
    best_coef = np.zeros((B, N * nu))
    best_base = np.full(B, -np.inf)
    y = np.array(y0, dtype=np.float64)
    y[:, 0] = x
    y_out = y.copy()
    sl_out = sl_all.copy()
    mom = np.zeros_like(sl_all)
    vel = np.zeros_like(sl_all)
    rows = np.arange(B)  # the cells still taking rounds, as rows of the full batch
    for it in range(iterations + 1):
        n = rows.size
        e = y[:, 1:] - ref  # (n, N, n_x)
        g = np.stack([e[:, i] @ sym[i] for i in range(N)], axis=1)
        # sum_i q_i(y_i) - g_i y_i, the tangents' constant terms
        const = c0 + np.einsum("bij,bij->b", e, g) / 2.0 - np.einsum("bij,bij->b", g, y[:, 1:])
        # an upper bound of -sum_i g_i x_i, one row per cell carried from x_N back to x_0
        lam = -g[:, N - 1]
        bias = np.zeros(n)
        A = np.empty((n, N * nu))
        lower_coef: list[FloatArray] = [None] * (N * L)  # type: ignore[list-item]
        on_upper: list[FloatArray] = [None] * (N * L)  # type: ignore[list-item]
        for i in range(N - 1, -1, -1):
            # x_{i+1} = x_i + dt f(x_i, u_i): the row on x_{i+1} passes to x_i unchanged and,
            # scaled by dt, back through the network to (x_i, u_i) -- relu_back and
            # affine_back of bounds.crown, written out for one row per cell
            c = dt * lam
            bias = bias + c @ net.b[L]
            c = c @ net.W[L]
            for layer in range(L - 1, -1, -1):
                k = i * L + layer
                pos = c > 0.0
                cp = np.where(pos, c, 0.0)
                on_upper[k] = pos
                lower_coef[k] = c - cp  # the coefficients the lower lines took (<= 0)
                bias = bias + np.einsum("bn,bn->b", cp, tu_all[:, cols[k]])
                c = (c - cp) * sl_all[:, cols[k]] + cp * su_all[:, cols[k]]
                bias = bias + c @ net.b[layer]
                c = c @ net.W[layer]
            A[:, i * nu : (i + 1) * nu] = c[:, nx:]
            lam = lam + c[:, :nx]
            if i > 0:
                lam = lam - g[:, i - 1]
        total = bias + lam @ x
        # sum_i g_i x_i >= -A u - total on the cell: minimize r u^2 - A u per coordinate
        base = const - total
        lb, u = separable_argmin(A, base, r[rows], lo_f[rows], hi_f[rows])
        better = lb > best[rows]
        best[rows[better]] = lb[better]
        best_u[rows[better]] = u[better]
        best_coef[rows[better]] = A[better]
        best_base[rows[better]] = base[better]
        done = best[rows] >= stop_at
        if it == iterations or done.all():
            break
        # the relaxed trajectory at u: each relaxed neuron on the line its sign chose
        us = u.reshape(n, N, nu)
        xt = y.copy()
        bc1, bc2 = 1.0 - _ADAM_BETA1 ** (it + 1), 1.0 - _ADAM_BETA2 ** (it + 1)
        # the slopes' gradient: -c z for the unstable neurons on their lower lines
        grad = np.zeros_like(sl_all)
        for i in range(N):
            h = np.concatenate([xt[:, i], us[:, i]], axis=1)
            for layer in range(L):
                k = i * L + layer
                z = h @ WT[layer] + net.b[layer]
                h = np.where(on_upper[k], su_all[:, cols[k]] * z + tu_all[:, cols[k]], sl_all[:, cols[k]] * z)
                grad[:, cols[k]] = -lower_coef[k] * z
            xt[:, i + 1] = xt[:, i] + dt * (h @ WT[L] + net.b[L])
        # one ascent step on every unstable neuron's lower slope
        grad = np.where(un_all, grad, 0.0)
        mom = _ADAM_BETA1 * mom + (1.0 - _ADAM_BETA1) * grad
        vel = _ADAM_BETA2 * vel + (1.0 - _ADAM_BETA2) * grad * grad
        step = slope_step * (mom / bc1) / (np.sqrt(vel / bc2) + 1e-12)
        sl_all = np.where(un_all, np.clip(sl_all + step, 0.0, 1.0), sl_all)
        y = (1.0 - damping) * y + damping * xt
        if done.any():
            # the cells whose bound prunes them keep their tangents and slopes and leave
            gone, keep = rows[done], ~done
            y_out[gone] = y[done]
            sl_out[gone] = sl_all[done]
            rows = rows[keep]
            y = y[keep]
            su_all, tu_all, sl_all, un_all = su_all[keep], tu_all[keep], sl_all[keep], un_all[keep]
            mom, vel = mom[keep], vel[keep]
    y_out[rows] = y
    sl_out[rows] = sl_all
    return Linearized(best, best_u, y_out, sl_out, best_coef, best_base)


_NETS: weakref.WeakKeyDictionary[NNDM, Net] = weakref.WeakKeyDictionary()


def net_of(dyn: NNDM) -> Net:
    """The :class:`Net` of ``dyn``, kept for as long as ``dyn`` lives (its arrays are read-only)."""
    found = _NETS.get(dyn)
    if found is None:
        found = _NETS[dyn] = Net(dyn)
    return found
