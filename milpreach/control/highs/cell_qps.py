r"""Bounds of control cells from QPs and closed forms, and the exact solve of a leaf.

The cell search (:mod:`milpreach.control.highs.cells`) bounds a cell's cost in several
ways, cheapest first; CROWN's bounds of the cell (:mod:`~milpreach.control.highs.cell_bounds`)
feed all of them:

- :meth:`CellQPs.box_lbs`: the state boxes alone, in closed form (every new cell);
- :meth:`CellQPs.separable_lb`: with diagonal weights and coordinate rows, the QP over
  CROWN's linear state bounds separates by coordinate, a convex piecewise quadratic in the
  controls minimized by a few projected Newton steps (every new cell, batched);
- :meth:`CellQPs.crown_qp_lb`: that QP itself, with the rows of every copy and ``G``;
- :meth:`CellQPs.triangle_qp_lb`: the sparse QP over the triangle relaxation of every
  neuron (deep networks, where CROWN's per-coordinate bounds stay loose);
- :meth:`CellQPs.leaf`: a leaf's exact minimum, one QP per activation pattern of its
  unstable neurons.

Every bound is certified by weak duality or convexity
(:func:`~milpreach.solvers.qp.certified_lower_bound`), so no solver tolerance can make it
unsound.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any, NamedTuple

import numpy as np
import scipy.sparse as sp

from milpreach.control.highs.cell_bounds import CopyBounds, Net, gather
from milpreach.control.highs.cell_problem import CellProblem, StateRows, StepCost
from milpreach.control.highs.patterns import patterns_of
from milpreach.core.validation import FloatArray
from milpreach.solvers.qp import SmallQP, box_lower_bounds, sparse_qp_lower_bound

__all__ = ["CellQPs", "Leaf"]


class Leaf(NamedTuple):
    """A leaf solved by :meth:`CellQPs.leaf`."""

    lower: float  # the certified minimum over the leaf (inf: infeasible)
    found: tuple[FloatArray, float, FloatArray] | None  # (u, affine model error, NNDM rollout) of its best point
    skipped: int  # patterns left out by their box-only cost bound


class CellQPs:
    """The QP-based bounds of cells and the exact solve of leaves, for one step problem.

    Parameters
    ----------
    problem : CellProblem
    net : Net
        The NNDM's arrays (:func:`~milpreach.control.highs.cell_bounds.net_of`).
    cost : StepCost
    qp : SmallQP
        The solver of the small dense QPs.
    """

    def __init__(self, problem: CellProblem, net: Net, cost: StepCost, qp: SmallQP) -> None:
        self.p, self.net, self.cost, self.qp = problem, net, cost, qp
        N, nu = problem.lower.shape
        self.N, self.nu, self.d = N, nu, N * nu
        #: the nominal rows as intervals per coordinate, when the separable bound applies
        self.coordinate_box = self._coordinate_rows()

    def _coordinate_rows(self) -> tuple[FloatArray, FloatArray] | None:
        """The nominal rows as intervals ``(N, n_x)`` per coordinate, or None.

        Available when every weight is diagonal and every nominal row bounds one coordinate
        (the benchmarks: ``Q`` diagonal, ``X`` a box); the cost bound of a cell then
        separates by coordinate (:meth:`separable_lb`).
        """
        if not all(self.cost.diag_Q):
            return None
        lo = np.full((self.N, self.net.nx), -np.inf)
        hi = np.full((self.N, self.net.nx), np.inf)
        for r in self.p.nominal_rows:
            for row, h in zip(r.H, r.h, strict=True):
                nz = np.flatnonzero(row)
                if nz.size != 1:
                    return None
                j, a = int(nz[0]), float(row[nz[0]])
                if a > 0:
                    hi[r.step - 1, j] = min(hi[r.step - 1, j], h / a)
                else:
                    lo[r.step - 1, j] = max(lo[r.step - 1, j], h / a)
        return lo, hi

    def box_lbs(self, lo: FloatArray, hi: FloatArray, noms: Sequence[CopyBounds]) -> FloatArray:
        """Cost bounds ``(B,)`` of cells ``(B, N, n_u)`` from the nominal state boxes alone (cheap: every new cell)."""
        B = lo.shape[0]
        slo = gather(noms, "slo")  # (B, N, n_x)
        shi = gather(noms, "shi")
        ref = self.p.refs[1:]
        dist = np.maximum(0.0, np.maximum(slo - ref, ref - shi))
        lb = np.full(B, self.cost.c0)
        for i in range(self.N):
            if self.cost.diag_Q[i]:
                lb += (dist[:, i] ** 2) @ np.diag(self.cost.weights[i])
            else:
                lb += self.cost.lam_Q[i] * (dist[:, i] ** 2).sum(axis=1)
        du = np.maximum(0.0, np.maximum(lo.reshape(B, -1), -hi.reshape(B, -1)))
        if self.cost.diag_R:
            lb += (du**2) @ np.diag(self.cost.Rb)
        else:
            lb += self.cost.lam_R * (du**2).sum(axis=1)
        return lb

    def separable_lb(
        self, lo: FloatArray, hi: FloatArray, noms: Sequence[CopyBounds], cut: float
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        r"""Cost bounds of a batch of cells ``(B, N, n_u)`` from CROWN's linear state bounds, vectorized.

        With diagonal weights and coordinate rows, for fixed ``u`` the best states inside
        CROWN's bounds are the references clipped to
        :math:`[a(u), b(u)] = [\max(\underline A u + \underline a, l),\ \min(\overline A u + \overline a, h)]`
        (``l, h`` the state box and the rows), so the relaxation's optimum is
        :math:`\min_{u \in C} \varphi(u)` with

        .. math:: \varphi(u) = c_0 + \sum q\,[\max(0, a(u) - r)^2 + \max(0, r - b(u))^2] + u^\top R u,

        a convex piecewise quadratic (``a`` is convex, ``b`` concave). A few projected
        Newton steps approach its minimizer :math:`\bar u`, and the tangent plane there gives
        the bound :math:`\varphi(\bar u) + \min_{u \in C} \partial\varphi(\bar u)^\top (u - \bar u)`,
        valid wherever the iterations stopped (convexity).

        Iterations stop early for the cells whose bound reaches ``cut``. Returns the
        bounds ``(B,)``; per cell, whether they are the relaxation QP's bound (true when no
        row can bind inside the cell, :math:`a \le b` on all of it, so that the QP would
        add nothing); and the iterates ``(B, N n_u)``, the relaxation's approximate
        minimizers (candidate incumbents).
        """
        assert self.coordinate_box is not None
        xlo, xhi = self.coordinate_box
        B, d, N = lo.shape[0], self.d, self.N
        K = N * self.net.nx
        # the N steps' coordinates flattened into one axis of K = N n_x state coordinates
        Ll = gather(noms, "stacked", 0).reshape(B, K, d)
        ll = gather(noms, "stacked", 1).reshape(B, K)
        Lu = gather(noms, "stacked", 2).reshape(B, K, d)
        lu = gather(noms, "stacked", 3).reshape(B, K)
        box_lo = np.maximum(gather(noms, "slo"), xlo).reshape(B, K)
        box_hi = np.minimum(gather(noms, "shi"), xhi).reshape(B, K)
        q = self.cost.q_flat
        ref = self.p.refs[1:].reshape(K)
        ulo, uhi = lo.reshape(B, d), hi.reshape(B, d)
        Rb = self.cost.Rb
        uc, ur = (ulo + uhi) / 2.0, (uhi - ulo) / 2.0
        low_max = (Ll @ uc[:, :, None])[:, :, 0] + (np.abs(Ll) @ ur[:, :, None])[:, :, 0] + ll
        up_min = (Lu @ uc[:, :, None])[:, :, 0] - (np.abs(Lu) @ ur[:, :, None])[:, :, 0] + lu
        inside = np.all((low_max <= box_hi) & (up_min >= box_lo), axis=1)

        # both sides in one system of 2K rows: the upper side negated, max(0, r - min(b, h)) =
        # max(0, max(-b, -h) - (-r)), so that every row reads max(0, max(L u + l, box) - ref)
        L2 = np.concatenate([Ll, -Lu], axis=1)  # (B, 2K, d)
        l2 = np.concatenate([ll, -lu], axis=1)
        box2 = np.concatenate([box_lo, -box_hi], axis=1)
        ref2 = np.concatenate([ref, -ref])
        q2 = np.concatenate([q, q])
        R2 = 2.0 * Rb

        # the rows of the cells still iterating (the others are done: dropped from the arrays)
        at = np.arange(B)
        A2, a2, b2, u_lo, u_hi = L2, l2, box2, ulo, uhi

        def parts(u: FloatArray) -> tuple[FloatArray, FloatArray]:
            # u is (..., n, d): the line search evaluates several candidates per cell at once;
            # returns phi and, per row, its error e (0 where the box, not the bound, binds)
            y = (A2 @ u[..., None])[..., 0] + a2
            e = np.maximum(0.0, np.maximum(y, b2) - ref2)
            val = self.cost.c0 + (q2 * e * e).sum(axis=-1) + ((u @ Rb) * u).sum(axis=-1)
            return val, e * (y > b2)

        def phi(u: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
            val, e = parts(u)
            w = 2.0 * q2 * e
            grad = (w[:, None, :] @ A2)[:, 0] + u @ R2
            hess = (A2.transpose(0, 2, 1) * (2.0 * q2 * (e > 0))[:, None, :]) @ A2
            return val, grad, hess + R2

        u = (ulo + uhi) / 2.0
        val, grad, hess = phi(u)
        # every cell's last point, value and gradient (the bound is their tangent plane)
        u_out, val_out, grad_out = u.copy(), val.copy(), grad.copy()
        eye = np.eye(d)
        steps = np.array([1.0, 0.5, 0.25, 0.1])[:, None, None]
        # a cell whose line search found nothing would find nothing again (same point)
        stuck = np.zeros(B, dtype=bool)
        for _ in range(8):
            # phi is C^1 (squared hinges): at its minimizer over the box the tangent-plane
            # bound equals phi, so a cell whose bound is within rounding of phi is done
            # (this saves the last round, which only confirmed it: 3-4 rounds -> 2-3); so
            # is a cell whose bound already prunes it
            gap = -np.minimum(grad * (u_lo - u), grad * (u_hi - u)).sum(axis=1)
            done = stuck | (gap <= 1e-12 * (1.0 + np.abs(val))) | (val - gap >= cut)
            if np.all(done):
                break
            if np.any(done):
                keep = ~done
                at, A2, a2, b2, u_lo, u_hi = at[keep], A2[keep], a2[keep], b2[keep], u_lo[keep], u_hi[keep]
                u, val, grad, hess, stuck = u[keep], val[keep], grad[keep], hess[keep], stuck[keep]
            rows = np.arange(at.size)
            # Newton on the coordinates not pinned at a bound by their gradient
            pinned = ((u <= u_lo) & (grad > 0)) | ((u >= u_hi) & (grad < 0))
            mask = pinned[:, :, None] | pinned[:, None, :]
            reg = 1e-12 * (1.0 + np.abs(hess).max(axis=(1, 2)))[:, None, None]
            Hf = np.where(mask, 0.0, hess) + eye * (pinned[:, :, None] + reg)
            step = -np.linalg.solve(Hf, np.where(pinned, 0.0, grad)[:, :, None])[:, :, 0]
            # the four step lengths of the line search, evaluated together: (4, n, d)
            cand = np.clip(u + steps * step, u_lo, u_hi)
            cv = parts(cand)[0]
            pick = np.argmin(cv, axis=0)
            best_val = cv[pick, rows]
            better = best_val < val
            if not np.any(better & (best_val < val - 1e-15 * (1.0 + np.abs(val)))):
                break
            stuck |= ~better
            u = np.where(better[:, None], cand[pick, rows], u)
            val, grad, hess = phi(u)
            u_out[at], val_out[at], grad_out[at] = u, val, grad
        u, val, grad = u_out, val_out, grad_out
        bound = np.asarray(val + np.minimum(grad * (ulo - u), grad * (uhi - u)).sum(axis=1), dtype=np.float64)
        return bound, inside, u

    def crown_qp_lb(
        self, lo: FloatArray, hi: FloatArray, copies: Sequence[CopyBounds], live: Sequence[Sequence[StateRows]]
    ) -> float:
        r"""The QP over CROWN's linear state bounds of ``copies`` on the cell ``[lo, hi]`` (a certified lower bound).

        ``live`` holds each copy's rows that may bind on the cell (the others are implied).
        The nominal copy (the first) has its states as variables (the cost is on them). A
        scenario copy whose live rows all bound coordinates has none: its states only
        need to exist, and :math:`y_k` in
        :math:`[\underline a_k u + \underline b_k, \overline a_k u + \overline b_k] \cap [l_k, h_k]`
        with :math:`L \le y_k \le U` exists exactly when
        :math:`\underline a_k u + \underline b_k \le U` and
        :math:`\overline a_k u + \overline b_k \ge L` (CROWN's bounds and box hold on the
        cell; the constant conditions are checked), two rows on the controls per bounded
        coordinate instead of ``2 N n_x`` variables and rows per copy: the same minimum.
        """
        N, nx, d = self.N, self.net.nx, self.d
        projected = [c > 0 and self._coordinate_limits(cb, live[c]) is not None for c, cb in enumerate(copies)]
        full = [c for c in range(len(copies)) if not projected[c]]
        n_copies = len(full)
        nv = d + n_copies * N * nx
        H = np.zeros((nv, nv))
        g = np.zeros(nv)
        const = self.cost.c0
        H[:d, :d] = self.cost.Rb
        for i in range(N):
            sl = slice(d + i * nx, d + (i + 1) * nx)
            W, r = self.cost.weights[i], self.p.refs[i + 1]
            H[sl, sl] = W
            g[sl] = -2.0 * W @ r
            const += float(r @ W @ r)
        rows: list[FloatArray] = []
        rhs: list[FloatArray] = []
        ylo, yhi = [], []
        eye = np.eye(nx)
        for c, cb in enumerate(copies):
            if projected[c]:
                limits = self._coordinate_limits(cb, live[c])
                assert limits is not None
                for i, k, low, up in limits:
                    Ll, ll, Lu, lu = cb.lins[i]
                    if up < math.inf:  # lower bound of y_k <= U
                        R = np.zeros((1, nv))
                        R[0, :d] = Ll[k]
                        rows.append(R)
                        rhs.append(np.array([up - ll[k]]))
                    if low > -math.inf:  # upper bound of y_k >= L
                        R = np.zeros((1, nv))
                        R[0, :d] = -Lu[k]
                        rows.append(R)
                        rhs.append(np.array([lu[k] - low]))
                continue
            base = d + full.index(c) * N * nx
            for i in range(N):
                Ll, ll, Lu, lu = cb.lins[i]
                cols = slice(base + i * nx, base + (i + 1) * nx)
                R1 = np.zeros((nx, nv))
                R1[:, :d] = Ll
                R1[:, cols] = -eye
                R2 = np.zeros((nx, nv))
                R2[:, :d] = -Lu
                R2[:, cols] = eye
                rows += [R1, R2]
                rhs += [-ll, lu]
            for r in live[c]:
                R3 = np.zeros((r.H.shape[0], nv))
                R3[:, base + (r.step - 1) * nx : base + r.step * nx] = r.H
                rows.append(R3)
                rhs.append(r.h)
            ylo.append(cb.slo.reshape(-1))
            yhi.append(cb.shi.reshape(-1))
        G, gg = self.p.G, self.p.g
        if G is not None and gg is not None and G.shape[0]:
            R4 = np.zeros((G.shape[0], nv))
            R4[:, :d] = G
            rows.append(R4)
            rhs.append(gg)
        lo_v = np.concatenate([lo.reshape(-1), *ylo])
        hi_v = np.concatenate([hi.reshape(-1), *yhi])
        A = np.concatenate(rows) if rows else np.zeros((0, nv))
        b = np.concatenate(rhs) if rhs else np.zeros(0)
        out = self.qp.solve(H, g, const, lo_v, hi_v, A, b)
        return out.lower

    def _coordinate_limits(
        self, cb: CopyBounds, live: Sequence[StateRows]
    ) -> list[tuple[int, int, float, float]] | None:
        """``(step index, coordinate, L, U)`` of every coordinate the rows ``live`` bound, or None.

        None when some row involves more than one coordinate, or when a constant condition
        of the projection (:meth:`crown_qp_lb`) fails (``L <= U``, ``l_k <= U``, ``L <= h_k``
        with ``[l_k, h_k]`` the copy's state box): the copy then keeps its state variables.
        """
        limits: dict[tuple[int, int], list[float]] = {}
        for r in live:
            for row, h in zip(r.H, r.h, strict=True):
                nz = np.flatnonzero(row)
                if nz.size != 1:
                    return None
                k, a = int(nz[0]), float(row[nz[0]])
                lim = limits.setdefault((r.step - 1, k), [-math.inf, math.inf])
                if a > 0:
                    lim[1] = min(lim[1], h / a)
                else:
                    lim[0] = max(lim[0], h / a)
        out = []
        for (i, k), (low, up) in limits.items():
            if not (low <= up and cb.slo[i, k] <= up and low <= cb.shi[i, k]):
                return None
            out.append((i, k, low, up))
        return out

    def triangle_qp_lb(
        self,
        lo: FloatArray,
        hi: FloatArray,
        copies: Sequence[CopyBounds],
        shifts: Sequence[FloatArray],
        live: Sequence[Sequence[StateRows]],
    ) -> tuple[float, FloatArray | None]:
        r"""The QP over the triangle relaxation of every neuron of ``copies`` on the cell ``[lo, hi]``.

        Variables: the controls, every hidden layer's activations and every state of every
        live copy. A stable neuron is affine (or zero); an unstable one (pre-activation
        :math:`z_j \in [l_j, h_j]` on the cell, :math:`l_j < 0 < h_j`) has
        :math:`y_j \in [0, h_j]`, :math:`y_j \ge z_j` and
        :math:`y_j \le h_j (z_j - l_j) / (h_j - l_j)`, the convex hull of the ReLU on that
        interval (Ehlers, ATVA 2017). With the cost, the live rows of every copy and ``G``
        this is one sparse convex QP whose minimum is at most the cell's: much tighter
        than CROWN's per-coordinate linear bounds on deep networks (their bounds of the
        coordinates and of the steps cannot all be attained at once). Every
        bound is finite (activations in their pre-activation bounds, states in their
        boxes), so the certified bound of :func:`sparse_qp_lower_bound` applies.

        ``shifts`` and ``live`` are the copies' control shifts and live rows. Returns the
        certified bound and the relaxation's minimizer in the controls ``(N n_u,)`` (None
        when the solver gave no point).
        """
        p, N, nu, d = self.p, self.N, self.nu, self.d
        net, nx, dt = self.net, self.net.nx, self.net.dt
        lo_v: list[FloatArray] = [lo.reshape(-1)]
        hi_v: list[FloatArray] = [hi.reshape(-1)]
        ineq: list[tuple[Any, Any, FloatArray]] = []  # (row ids, col ids, values) blocks
        rhs_in: list[FloatArray] = []
        eq: list[tuple[Any, Any, FloatArray]] = []
        rhs_eq: list[FloatArray] = []
        n_in = n_eq = 0
        ncol = d
        quad: list[tuple[int, FloatArray, FloatArray]] = []  # (first column, W, reference) of the nominal states

        def block(dst: list[tuple[Any, Any, FloatArray]], r0: int, cols: Any, M: FloatArray) -> None:
            rr, cc = np.nonzero(M)
            dst.append((r0 + rr, cols[cc], M[rr, cc]))

        u_cols = np.arange(d)
        for c, (cb, shift, live_rows) in enumerate(zip(copies, shifts, live, strict=True)):
            cb_pre = cb.pre
            x_cols: FloatArray | None = None  # columns of x_i (None: x_0, a constant)
            for i in range(N):
                ui = u_cols[i * nu : (i + 1) * nu]
                W0 = net.W[0]
                if x_cols is None:
                    in_cols, Win = ui, W0[:, nx:]
                    const = W0[:, :nx] @ p.x + W0[:, nx:] @ shift[i] + net.b[0]
                else:
                    in_cols, Win = np.concatenate([x_cols, ui]), W0
                    const = W0[:, nx:] @ shift[i] + net.b[0]
                for layer in range(net.hidden):
                    if layer:
                        Win, const = net.W[layer], net.b[layer].copy()
                    lo, hi = cb_pre[i][layer]
                    n_l = lo.size
                    a_cols = ncol + np.arange(n_l)
                    ncol += n_l
                    on, off = lo >= 0.0, hi <= 0.0
                    unst = ~on & ~off
                    lo_v.append(np.where(on, lo, 0.0))
                    hi_v.append(np.maximum(hi, 0.0))
                    cols = np.concatenate([in_cols, a_cols])
                    # active: a = z, i.e. Win x - a = -const
                    ia = np.flatnonzero(on)
                    if ia.size:
                        M = np.concatenate([Win[ia], -np.eye(n_l)[ia]], axis=1)
                        block(eq, n_eq, cols, M)
                        rhs_eq.append(-const[ia])
                        n_eq += ia.size
                    iu = np.flatnonzero(unst)
                    if iu.size:
                        slope = hi[iu] / (hi[iu] - lo[iu])
                        # a >= z:  Win x - a <= -const;  a <= slope (z - lo):  a - slope Win x <= slope (const - lo)
                        M1 = np.concatenate([Win[iu], -np.eye(n_l)[iu]], axis=1)
                        M2 = np.concatenate([-slope[:, None] * Win[iu], np.eye(n_l)[iu]], axis=1)
                        block(ineq, n_in, cols, np.concatenate([M1, M2]))
                        rhs_in += [-const[iu], slope * (const[iu] - lo[iu])]
                        n_in += 2 * iu.size
                    in_cols = a_cols
                # x_{i+1} = x_i + dt (W_L a + b_L)
                nxt = ncol + np.arange(nx)
                ncol += nx
                lo_v.append(cb.slo[i])
                hi_v.append(cb.shi[i])
                if x_cols is None:
                    cols = np.concatenate([nxt, in_cols])
                    M = np.concatenate([np.eye(nx), -dt * net.W[-1]], axis=1)
                    rhs_eq.append(p.x + dt * net.b[-1])
                else:
                    cols = np.concatenate([nxt, x_cols, in_cols])
                    M = np.concatenate([np.eye(nx), -np.eye(nx), -dt * net.W[-1]], axis=1)
                    rhs_eq.append(dt * net.b[-1])
                block(eq, n_eq, cols, M)
                n_eq += nx
                x_cols = nxt
                for r in live_rows:
                    if r.step == i + 1:
                        block(ineq, n_in, nxt, r.H)
                        rhs_in.append(r.h)
                        n_in += r.H.shape[0]
                if c == 0:
                    quad.append((int(nxt[0]), self.cost.weights[i], p.refs[i + 1]))
        G, gg = p.G, p.g
        if G is not None and gg is not None and G.shape[0]:
            block(ineq, n_in, u_cols, G)
            rhs_in.append(gg)
            n_in += G.shape[0]
        g = np.zeros(ncol)
        const_cost = self.cost.c0
        Rb = self.cost.Rb
        nz_r, nz_c = np.nonzero(Rb)
        hr, hc, hv = [nz_r], [nz_c], [Rb[nz_r, nz_c]]
        for c0, W, ref in quad:
            rr, cc = np.nonzero(W)
            hr.append(c0 + rr)
            hc.append(c0 + cc)
            hv.append(W[rr, cc])
            g[c0 : c0 + nx] = -2.0 * W @ ref
            const_cost += float(ref @ W @ ref)

        def mat(blocks: list[tuple[Any, Any, FloatArray]], n_rows: int) -> sp.coo_array:
            if not blocks:
                return sp.coo_array((n_rows, ncol))
            r_, c_, v_ = (np.concatenate(t) for t in zip(*blocks, strict=True))
            return sp.coo_array((v_, (r_, c_)), shape=(n_rows, ncol))

        # symmetrized in triplets: (W + W') / 2 per block, duplicates summed by the constructor
        r_h, c_h, v_h = np.concatenate(hr), np.concatenate(hc), np.concatenate(hv) / 2.0
        Hm = sp.coo_array(
            (np.concatenate([v_h, v_h]), (np.concatenate([r_h, c_h]), np.concatenate([c_h, r_h]))), shape=(ncol, ncol)
        )
        lower, v = sparse_qp_lower_bound(
            Hm,
            g,
            const_cost,
            np.concatenate(lo_v),
            np.concatenate(hi_v),
            mat(ineq, n_in),
            np.concatenate(rhs_in) if rhs_in else np.zeros(0),
            mat(eq, n_eq),
            np.concatenate(rhs_eq),
        )
        return lower, None if v is None else v[:d]

    def leaf(
        self,
        cell_lo: FloatArray,
        cell_hi: FloatArray,
        copies: Sequence[CopyBounds],
        shifts: Sequence[FloatArray],
        live: Sequence[Sequence[StateRows]],
        cut: float,
        known: float,
    ) -> Leaf:
        """Solve the leaf ``[cell_lo, cell_hi]`` exactly: one QP per activation pattern (over all ``copies``).

        ``shifts`` and ``live`` are the copies' control shifts and live rows (the nominal
        copy first); a pattern whose box-only cost bound reaches ``cut`` is skipped
        without a QP; ``known`` is the cell's bound so far (what a failed QP leaves).
        """
        p, d = self.p, self.d
        pats = [patterns_of(self.net, p.x, shift, cb) for cb, shift in zip(copies, shifts, strict=True)]
        lo, hi = cell_lo.reshape(-1), cell_hi.reshape(-1)
        # the cost of every nominal pattern, u'Hq u + gq'u + cq: (P0, d, d), (P0, d), (P0,)
        nom = pats[0]
        Ms = nom.M[:, 1:]  # (P0, N, n_x, d)
        es = nom.m[:, 1:] - p.refs[1:]
        WM = np.einsum("nij,pnjd->pnid", self.cost.W_stack, Ms)
        We = np.einsum("nij,pnj->pni", self.cost.W_stack, es)
        Hq0 = self.cost.Rb + np.einsum("pnid,pnie->pde", Ms, WM)
        gq0 = 2.0 * np.einsum("pnid,pni->pd", Ms, We)
        cq0 = self.cost.c0 + np.einsum("pni,pni->p", es, We)
        # every combination of the copies' patterns (the last copy fastest, as itertools.product)
        combos = np.indices([pt.M.shape[0] for pt in pats]).reshape(len(pats), -1)
        # one copy: the combinations are its patterns in order (no gathers)
        pick = [slice(None) if len(pats) == 1 else combos[c] for c in range(len(pats))]
        # pattern rows are a partition, not constraints of the problem: never tightened
        A_parts = [pt.SA[pick[c]] for c, pt in enumerate(pats)]
        b_parts = [pt.Sb[pick[c]] for c, pt in enumerate(pats)]
        n_part = sum(a.shape[1] for a in A_parts)
        for c, pt in enumerate(pats):
            for r in live[c]:
                A_parts.append(np.einsum("rj,pjd->prd", r.H, pt.M[pick[c], r.step]))
                b_parts.append(r.h - pt.m[pick[c], r.step] @ r.H.T)
        n_combo = combos.shape[1]
        G, gg = p.G, p.g
        if G is not None and gg is not None and G.shape[0]:
            A_parts.append(np.broadcast_to(G, (n_combo, *G.shape)))
            b_parts.append(np.broadcast_to(gg, (n_combo, gg.size)))
        A = np.concatenate(A_parts, axis=1) if A_parts else np.zeros((n_combo, 0, d))
        b_true = np.concatenate(b_parts, axis=1) if b_parts else np.zeros((n_combo, 0))
        b_tight = b_true.copy()
        # a margin well inside the acceptance tolerance: the QP's own feasibility
        # tolerance (1e-10) cannot push a candidate past `tol`
        b_tight[:, n_part:] -= p.feas_tol / 10.0
        # a pattern whose region misses the box is skipped without a solve
        box_low = np.maximum(A, 0.0) @ lo + np.minimum(A, 0.0) @ hi
        meets = ~np.any(box_low > b_true + 1e-12 * (1 + np.abs(b_true)), axis=1)
        # and so is one whose cost cannot beat the incumbent anywhere in the box (its QP has
        # more rows, hence a minimum at least that): nearly every pattern of a leaf
        pat_lb = box_lower_bounds(Hq0, gq0, cq0, lo, hi)[combos[0]]
        hopeless = meets & (pat_lb >= cut)
        skipped = float(pat_lb[hopeless].min()) if hopeless.any() else math.inf
        n_skipped = int(hopeless.sum())
        sel = np.flatnonzero(meets & ~hopeless)
        if sel.size == 0:
            return Leaf(skipped, None, n_skipped)
        k0 = combos[0, sel]
        if sel.size == n_combo and len(pats) == 1:
            out = self.qp.solve_batch(Hq0, gq0, cq0, lo, hi, A, b_tight, b_true)
        else:
            out = self.qp.solve_batch(Hq0[k0], gq0[k0], cq0[k0], lo, hi, A[sel], b_tight[sel], b_true[sel])
        # a QP no solver could solve proves nothing beyond the cell's bound
        lower = min(skipped, float(np.min(np.where(out.ok, out.lower, known))))
        vals = np.where(out.ok & ~np.isnan(out.u[:, 0]), out.value, math.inf)
        best = int(np.argmin(vals))
        if not vals[best] < math.inf:
            return Leaf(lower, None, n_skipped)
        best_u = out.u[best]
        pred = nom.M[k0[best]] @ best_u + nom.m[k0[best]]
        xs = p.rollout(best_u)
        return Leaf(lower, (best_u, float(np.abs(pred - xs).max()), xs), n_skipped)
