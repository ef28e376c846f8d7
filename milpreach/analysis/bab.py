r"""Exact maximum of a linear function of a ReLU network's output over a box, by branch and bound on ReLU splits.

Each node is the input box with some unstable neurons fixed active or inactive; it is
bounded by batched α,β-CROWN and closed, once every neuron is fixed, by the LP of its
activation pattern. Anytime: a stop on a limit returns the incumbent and a certified bound.
"""

from __future__ import annotations

import heapq
import itertools
import math
import time
from concurrent.futures import Executor
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from milpreach.bounds._checks import check_domain
from milpreach.bounds.crown import relu_relaxation
from milpreach.core.errors import ShapeError, SolverError, ValidationError
from milpreach.core.memory import keep_freed_memory
from milpreach.core.network import ReLUNetwork
from milpreach.core.sets import Box
from milpreach.core.validation import (
    FloatArray,
    as_float_array,
    check_nonneg_float,
    check_positive_float,
    check_positive_int,
    readonly,
)
from milpreach.milp.model import MILPModel
from milpreach.milp.result import relative_gap
from milpreach.milp.status import SolveStatus
from milpreach.solvers.highs import HighsSolver

__all__ = ["BRANCHING_RULES", "SPLITS", "BabResult", "maximize", "minimize"]

#: Branching rules of :func:`maximize`: ``"babsr"`` scores an unstable neuron by the
#: looseness its relaxation adds to the node's bound (the back-propagated coefficient times
#: the relaxation's gap, after Bunel et al. 2020's BaBSR); ``"width"`` takes the widest
#: pre-activation interval.
BRANCHING_RULES = ("babsr", "width")

#: Nodes popped per batch (each gives two children, bounded in one vectorised pass).
_BATCH = 64
#: Projected-gradient iterations on the slopes alpha and multipliers beta: at the root,
#: and at every other node (warm-started from its parent's).
_ROOT_ITERS = 50
_NODE_ITERS = 8
#: Adam step sizes of alpha (a slope in [0, 1]) and of beta (relative to the layer's
#: typical back-propagated coefficient, so the step has the units of beta).
_LR_ALPHA = 0.25
_LR_BETA = 0.1
#: With input splitting on, a node with more free unstable neurons than this is split on
#: an input (see ``_final``); measured on the 6x50 benchmark network: 0 (split the input
#: until every neuron is stable) 163 nodes, 20: 257, 50: 2191, ReLU splits only: gap 4 %
#: after 36,000 nodes (60 s).
_INPUT_SPLIT_ABOVE = 0
#: ``split="auto"`` splits inputs up to this many inputs, ReLUs beyond.
_INPUT_SPLIT_DIMS = 8
#: Values of ``split``.
SPLITS = ("auto", "input", "relu")
#: HiGHS tolerances of the leaf LPs (as reach_exact's): their optima are node bounds.
_LP_OPTIONS: dict[str, Any] = {"primal_feasibility_tolerance": 1e-9, "dual_feasibility_tolerance": 1e-9}


@dataclass(frozen=True, eq=False)
class BabResult:
    r"""Outcome of :func:`maximize` or :func:`minimize`: an incumbent and a certified bound.

    The optimum lies in ``[lower_bound, upper_bound]``: for ``sense == "max"``,
    ``lower_bound == value`` (a point's value) and ``upper_bound`` is proven; for
    ``"min"`` the other way round.

    Attributes
    ----------
    value : float
        :math:`c^\top f(x) + d` at the incumbent ``x``, re-simulated with ``net.forward``.
    x : ndarray, shape ``(n_in,)``
        The incumbent (read-only), a point of the input box.
    lower_bound, upper_bound : float
        The optimum's enclosure (one of them is ``value``).
    status : SolveStatus
        ``OPTIMAL`` only when the gap closed (within ``gap_abs`` or ``gap_rel``);
        ``TIME_LIMIT`` or ``NODE_LIMIT`` otherwise, with both bounds still valid;
        ``OBJECTIVE_TARGET`` / ``OBJECTIVE_BOUND`` when ``stop_at`` was decided (by the
        incumbent / by the certified bound) before the gap closed; ``UNKNOWN`` when leaf
        LPs failed and left a node's CROWN bound open.
    gap : float
        ``|upper_bound - lower_bound| / max(1, |value|)``.
    nodes : int
        Nodes bounded (the root included).
    time : float
        Wall-clock seconds.
    sense : {"max", "min"}
    info : dict
        ``leaf_lps`` (LPs solved), ``lp_failures`` (leaf LPs that did not solve; their
        nodes keep the CROWN bound, listed in ``open_bound``), ``max_depth``,
        ``root_bound`` (the root's CROWN bound in this sense), ``open_bound`` (the
        largest bound of an unsolved node left at the stop, ``-inf`` when none).
    """

    value: float
    x: FloatArray
    lower_bound: float
    upper_bound: float
    status: SolveStatus
    gap: float
    nodes: int
    time: float
    sense: Literal["max", "min"] = "max"
    info: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        x = np.array(self.x, dtype=np.float64)
        x.flags.writeable = False
        object.__setattr__(self, "x", x)

    @property
    def bound(self) -> float:
        """The certified side: ``upper_bound`` of a maximum, ``lower_bound`` of a minimum."""
        return self.upper_bound if self.sense == "max" else self.lower_bound

    def __repr__(self) -> str:
        return (
            f"BabResult(sense={self.sense!r}, status={self.status}, value={self.value:.9g}, "
            f"bounds=[{self.lower_bound:.9g}, {self.upper_bound:.9g}], gap={self.gap:.3g}, "
            f"nodes={self.nodes}, time={self.time:.3g}s)"
        )


# ---------------------------------------------------------------------- the network, prepared
class _Prep:
    """The hidden layers and the objective folded into the last layer: ``g(x) = w_L . h_{H-1} + b_L``."""

    def __init__(self, net: ReLUNetwork, c: FloatArray, d: float) -> None:
        self.W = [np.asarray(w) for w in net.weights[:-1]]
        self.b = [np.asarray(b) for b in net.biases[:-1]]
        self.WT = [np.ascontiguousarray(w.T) for w in self.W]
        self.wL = c @ net.weights[-1]
        self.bL = float(c @ net.biases[-1]) + d
        self.H = len(self.W)
        sizes = [w.shape[0] for w in self.W]
        self.offs = np.concatenate([[0], np.cumsum(sizes)]).astype(int)
        self.N = int(self.offs[-1])
        self.layer_of = np.repeat(np.arange(self.H), sizes)
        self.input_split = True

    def sl(self, i: int) -> slice:
        return slice(int(self.offs[i]), int(self.offs[i + 1]))

    def value(self, X: FloatArray) -> FloatArray:
        """``g`` at a batch of points ``(B, n_in)``."""
        Z = X
        for W, b in zip(self.WT, self.b, strict=True):
            Z = np.maximum(Z @ W + b, 0.0)
        return Z @ self.wL + self.bL

    def gradient(self, X: FloatArray) -> FloatArray:
        """A (sub)gradient of ``g`` at a batch of points (a pre-activation of 0 counts as inactive)."""
        masks = []
        Z = X
        for W, b in zip(self.WT, self.b, strict=True):
            Z = Z @ W + b
            masks.append(Z > 0.0)
            Z = np.maximum(Z, 0.0)
        g = np.broadcast_to(self.wL, (X.shape[0], self.wL.shape[0]))
        for i in range(self.H - 1, -1, -1):
            g = (g * masks[i]) @ self.W[i]
        return g


# ---------------------------------------------------------------------- bounding a batch of nodes
@dataclass
class _Nodes:
    """A batch of nodes, struct of arrays; neuron axes are all hidden layers concatenated ``(B, N)``."""

    xlo: FloatArray  # (B, n_in)
    xhi: FloatArray
    lo: FloatArray  # (B, N) pre-activation bounds (split clamps applied)
    hi: FloatArray
    split: NDArray[np.int8]  # (B, N): +1 active, -1 inactive, 0 free
    alpha: FloatArray  # (B, N) lower slopes of the final pass
    beta: FloatArray  # (B, N) multipliers of the split constraints (0 where free)
    depth: NDArray[np.int32]  # (B,)
    ub: FloatArray = field(default_factory=lambda: np.zeros(0))  # (B,) after bounding
    branch: NDArray[np.intp] = field(default_factory=lambda: np.zeros(0, dtype=np.intp))
    xstar: FloatArray = field(default_factory=lambda: np.zeros((0, 0)))

    def take(self, rows: NDArray[np.intp]) -> _Nodes:
        return _Nodes(
            self.xlo[rows],
            self.xhi[rows],
            self.lo[rows],
            self.hi[rows],
            self.split[rows],
            self.alpha[rows],
            self.beta[rows],
            self.depth[rows],
            self.ub[rows],
            self.branch[rows],
            self.xstar[rows],
        )

    @staticmethod
    def cat(parts: list[_Nodes]) -> _Nodes:
        cat = np.concatenate
        return _Nodes(*(cat([getattr(p, f) for p in parts]) for f in _FIELDS))


_FIELDS = ("xlo", "xhi", "lo", "hi", "split", "alpha", "beta", "depth", "ub", "branch", "xstar")


def _clamp(lo: FloatArray, hi: FloatArray, split: NDArray[np.int8]) -> None:
    """A split neuron's interval, in place: active -> ``[max(l, 0), u]``, inactive -> ``[l, min(u, 0)]``."""
    np.maximum(lo, np.where(split > 0, 0.0, -np.inf), out=lo)
    np.minimum(hi, np.where(split < 0, 0.0, np.inf), out=hi)


def _intermediate(prep: _Prep, nodes: _Nodes, start: int) -> None:
    r"""CROWN bounds of the free unstable neurons of hidden layers ``>= start``, in place.

    Layer ``j``'s pre-activations are bounded by one backward pass through the relaxations
    of layers ``< j`` (upper line :math:`\frac{u}{u-l}(h - l)`, the adaptive lower line),
    computed from the node's clamped intervals, so a split reaches every later layer. The
    new bounds are intersected with the parent's (both are sound on the node's domain)
    and clamped again; only neurons unstable in some node of the batch are recomputed
    (a stable neuron stays stable in every child).
    """
    if start >= prep.H:
        return
    B = nodes.lo.shape[0]
    xc = (nodes.xlo + nodes.xhi) / 2.0
    xr = (nodes.xhi - nodes.xlo) / 2.0
    lo, hi = nodes.lo, nodes.hi
    if start == 0:  # the first layer is affine in the input: interval arithmetic is exact
        s = prep.sl(0)
        mid = xc @ prep.WT[0] + prep.b[0]
        rad = xr @ np.abs(prep.WT[0])
        np.maximum(lo[:, s], mid - rad, out=lo[:, s])
        np.minimum(hi[:, s], mid + rad, out=hi[:, s])
        _clamp(lo[:, s], hi[:, s], nodes.split[:, s])
        start = 1
    relax = [relu_relaxation(lo[:, prep.sl(i)], hi[:, prep.sl(i)]) for i in range(start - 1)]
    for j in range(max(start, 1), prep.H):
        relax.append(relu_relaxation(lo[:, prep.sl(j - 1)], hi[:, prep.sl(j - 1)]))
        s = prep.sl(j)
        # free unstable neurons, and split ones: a split that a later split contradicts
        # empties its interval, and the node is dropped
        todo = ((lo[:, s] < 0.0) & (hi[:, s] > 0.0)) | (nodes.split[:, s] != 0)
        rows = np.flatnonzero(todo.any(axis=0))
        if rows.size == 0:
            continue
        r = rows.size
        Wj = prep.W[j][rows]
        lam: FloatArray = np.broadcast_to(np.concatenate([Wj, -Wj]), (B, 2 * r, Wj.shape[1]))
        bias = np.tile(np.concatenate([prep.b[j][rows], -prep.b[j][rows]]), (B, 1))
        for i in range(j - 1, -1, -1):
            su, tu, sl = relax[i]
            pos = lam > 0.0
            bias += np.matmul(np.where(pos, lam, 0.0), tu[:, :, None])[:, :, 0]
            lam = lam * np.where(pos, su[:, None, :], sl[:, None, :])
            n_i = lam.shape[2]
            flat = lam.reshape(B * 2 * r, n_i)
            bias += (flat @ prep.b[i]).reshape(B, 2 * r)
            lam = (flat @ prep.W[i]).reshape(B, 2 * r, -1)
        U = bias + np.matmul(lam, xc[:, :, None])[:, :, 0] + np.matmul(np.abs(lam), xr[:, :, None])[:, :, 0]
        cols = rows + prep.offs[j]
        lo[:, cols] = np.maximum(lo[:, cols], -U[:, r:])
        hi[:, cols] = np.minimum(hi[:, cols], U[:, :r])
        _clamp(lo[:, s], hi[:, s], nodes.split[:, s])


def _final(prep: _Prep, nodes: _Nodes, iters: int, rule: str) -> tuple[FloatArray, FloatArray, NDArray[np.intp]]:
    r"""α,β-CROWN upper bound of the objective on each node; updates ``alpha``/``beta`` in place.

    The backward pass from :math:`w_L` takes, for a neuron with coefficient
    :math:`\lambda > 0`, the upper line (slope :math:`s_u`, intercept :math:`t_u`) and for
    :math:`\lambda < 0` the lower line :math:`\alpha \hat z` with a free slope
    :math:`\alpha \in [0, 1]`; a split neuron :math:`k` adds :math:`\sigma_k \beta_k \hat z_k`
    (:math:`\sigma = +1` active, :math:`-1` inactive, :math:`\beta \ge 0`), a Lagrangian
    term that is :math:`\ge 0` on the node's domain, so every :math:`(\alpha, \beta)` gives a
    sound bound :math:`U = \max_x \Lambda x + \text{bias}`. Its gradient is read off a
    forward pass at the maximising vertex :math:`x^*`:
    :math:`\partial U / \partial \alpha_k = \lambda_k \hat z_k^*`,
    :math:`\partial U / \partial \beta_k = \sigma_k \hat z_k^*`, with :math:`\hat z^*` the
    pre-activations of the relaxed network at :math:`x^*`. Adam steps, projected on the
    constraints, minimise :math:`U`; the best :math:`U` of all iterates is kept.

    References: Xu et al., "Fast and Complete: Enabling Complete Neural Network Verification
    with Rapid and Massively Parallel Incomplete Verifiers", ICLR 2021 (α-CROWN); Wang et
    al., "Beta-CROWN", NeurIPS 2021.

    Returns
    -------
    ub : ndarray, shape ``(B,)``
    xstar : ndarray, shape ``(B, n_in)``
        The maximiser of the best iterate's linear bound (a candidate incumbent).
    branch : ndarray of int, shape ``(B,)``
        The neuron to split next (flat index), ``-1`` when every neuron is fixed.
    """
    B = nodes.lo.shape[0]
    H = prep.H
    xc = (nodes.xlo + nodes.xhi) / 2.0
    xr = (nodes.xhi - nodes.xlo) / 2.0
    su, tu, sl = relu_relaxation(nodes.lo, nodes.hi)
    unst = (nodes.lo < 0.0) & (nodes.hi > 0.0)
    sigma = nodes.split.astype(np.float64)
    alpha, beta = nodes.alpha, nodes.beta
    np.clip(alpha, 0.0, 1.0, out=alpha)
    beta[nodes.split == 0] = 0.0
    best = np.full(B, np.inf)
    best_x = xc.copy()
    m_a, v_a = np.zeros_like(alpha), np.zeros_like(alpha)
    m_b, v_b = np.zeros_like(beta), np.zeros_like(beta)
    beta_scale = np.ones((B, prep.N))
    lam_all = np.zeros((B, prep.N))
    for it in range(iters + 1):
        lam = np.broadcast_to(prep.wL, (B, prep.wL.shape[0]))
        bias = np.full(B, prep.bL)
        saved: list[tuple[NDArray[np.bool_], FloatArray]] = []
        for i in range(H - 1, -1, -1):
            s = prep.sl(i)
            pos = lam > 0.0
            slope = np.where(pos, su[:, s], np.where(unst[:, s], alpha[:, s], sl[:, s]))
            bias = bias + np.einsum("bn,bn->b", np.where(pos, lam, 0.0), tu[:, s])
            lam_all[:, s] = lam
            mu = lam * slope + sigma[:, s] * beta[:, s]
            bias = bias + mu @ prep.b[i]
            saved.append((pos, slope))
            lam = mu @ prep.W[i]
        U = bias + np.einsum("bn,bn->b", lam, xc) + np.einsum("bn,bn->b", np.abs(lam), xr)
        x_star = xc + np.sign(lam) * xr
        better = best > U
        best = np.where(better, U, best)
        best_x[better] = x_star[better]
        if it == iters:
            break
        if it == 0:
            # beta's step in the units of the coefficients it competes with
            for i in range(H):
                s = prep.sl(i)
                scale = np.abs(lam_all[:, s]).mean(axis=1, keepdims=True)
                beta_scale[:, s] = np.maximum(scale, 1e-12)
        # gradient: a forward pass of the relaxed network at x*
        g_a = np.zeros_like(alpha)
        g_b = np.zeros_like(beta)
        z = x_star @ prep.WT[0] + prep.b[0]
        for i in range(H):
            s = prep.sl(i)
            pos, slope = saved[H - 1 - i]
            g_a[:, s] = np.where(unst[:, s] & ~pos, lam_all[:, s] * z, 0.0)
            g_b[:, s] = sigma[:, s] * z
            if i + 1 < H:
                h = slope * z + np.where(pos, tu[:, s], 0.0)
                z = h @ prep.WT[i + 1] + prep.b[i + 1]
        t = it + 1
        for p, g, m, v, lr in ((alpha, g_a, m_a, v_a, _LR_ALPHA), (beta, g_b, m_b, v_b, _LR_BETA * beta_scale)):
            m *= 0.9
            m += 0.1 * g
            v *= 0.999
            v += 0.001 * g * g
            step = (m / (1 - 0.9**t)) / (np.sqrt(v / (1 - 0.999**t)) + 1e-12)
            p -= lr * step
        np.clip(alpha, 0.0, 1.0, out=alpha)
        np.maximum(beta, 0.0, out=beta)
        beta[nodes.split == 0] = 0.0
    free = unst & (nodes.split == 0)
    if rule == "width":
        score = np.where(free, nodes.hi - nodes.lo, -np.inf)
    else:
        # how much of the bound the neuron's relaxation is responsible for: lambda > 0 pays
        # the upper line's intercept, lambda < 0 the lower line's largest gap
        lower_gap = np.maximum((1.0 - alpha) * nodes.hi, -alpha * nodes.lo)
        loose = np.where(lam_all > 0.0, lam_all * tu, -lam_all * lower_gap)
        # ties (a zero coefficient) go to the widest interval
        score = np.where(free, loose + 1e-9 * (nodes.hi - nodes.lo), -np.inf)
    branch = np.where(free.any(axis=1), np.argmax(score, axis=1), -1)
    # input splits while a node has many free unstable neurons: halving the input box
    # tightens every layer's bounds at once (few inputs); the dimension whose half-width
    # weighs most in the final linear bound (its coefficient times its half-width)
    many = free.sum(axis=1) > (_INPUT_SPLIT_ABOVE if prep.input_split else prep.N)
    if many.any():
        # a floor on the weight: a dimension the final bound ignores can still keep
        # intermediate neurons unstable (regression: 5-50x4-1 split to depth 247 without it)
        weight = np.abs(lam)
        weight = weight + 0.1 * weight.max(axis=1, keepdims=True) + 1e-300
        branch = np.where(many, prep.N + np.argmax(weight * xr, axis=1), branch)
    return best, best_x, branch


def _bound(prep: _Prep, nodes: _Nodes, start: int, iters: int, rule: str) -> _Nodes:
    """Bound a batch (a pure function of its arguments, so it can run in a worker)."""
    _intermediate(prep, nodes, start)
    ub, xstar, branch = _final(prep, nodes, iters, rule)
    empty = (nodes.lo > nodes.hi).any(axis=1)
    nodes.ub = np.where(empty, -np.inf, ub)
    nodes.branch = branch
    nodes.xstar = xstar
    return nodes


def _bound_batch(prep: _Prep, nodes: _Nodes, start: int, iters: int, rule: str, executor: Executor | None) -> _Nodes:
    B = nodes.lo.shape[0]
    if executor is None or B < 16:
        return _bound(prep, nodes, start, iters, rule)
    k = 2
    cuts = np.array_split(np.arange(B), k)
    futures = [executor.submit(_bound, prep, nodes.take(c), start, iters, rule) for c in cuts]
    return _Nodes.cat([f.result() for f in futures])


# ---------------------------------------------------------------------- leaves: the LP of one pattern
def _leaf_lp(prep: _Prep, nodes: _Nodes, row: int) -> tuple[SolveStatus, float, FloatArray | None]:
    r"""The maximum of ``g`` over a node whose neurons are all fixed: one LP in ``x``.

    With the activation pattern :math:`D_i` fixed, every pre-activation is affine,
    :math:`\hat z_i = A_i x + a_i`, and the node is
    :math:`\{x \in [x_{lo}, x_{hi}] : \sigma_i \odot (A_i x + a_i) \ge 0\}`, so the LP
    :math:`\max w_L^\top D_{H-1}(A_{H-1} x + a_{H-1}) + b_L` over it is exact.
    """
    lo, split = nodes.lo[row], nodes.split[row]
    active = (lo >= 0.0) & (split >= 0)
    A = prep.W[0]
    a = prep.b[0]
    G, g = [], []
    for i in range(prep.H):
        s = prep.sl(i)
        sign = np.where(active[s], 1.0, -1.0)
        G.append(sign[:, None] * A)
        g.append(sign * a)
        D = active[s].astype(np.float64)
        if i + 1 < prep.H:
            A = prep.W[i + 1] @ (D[:, None] * A)
            a = prep.W[i + 1] @ (D * a) + prep.b[i + 1]
    D = active[prep.sl(prep.H - 1)].astype(np.float64)
    cost = (prep.wL * D) @ A
    const = float((prep.wL * D) @ a) + prep.bL
    Gm = np.concatenate(G)
    gv = np.concatenate(g)
    model = MILPModel(cost, Gm, -gv, np.full(gv.shape, np.inf), nodes.xlo[row], nodes.xhi[row])
    try:
        res = HighsSolver(model, _LP_OPTIONS).solve(cost, sense="max")
    except SolverError:
        return SolveStatus.ERROR, math.nan, None
    if res.status is SolveStatus.OPTIMAL and res.x is not None and res.objective is not None:
        return res.status, res.objective + const, np.clip(res.x, nodes.xlo[row], nodes.xhi[row])
    return res.status, math.nan, None


# ---------------------------------------------------------------------- incumbents
def _ascend(prep: _Prep, X: FloatArray, lo: FloatArray, hi: FloatArray, steps: int) -> FloatArray:
    """Projected gradient ascent of ``g`` from the rows of ``X`` (cheap attacks for incumbents)."""
    width = hi - lo
    X = X.copy()
    for t in range(steps):
        grad = prep.gradient(X)
        step = 0.2 * width / (1.0 + t)
        X = np.clip(X + step * np.sign(grad), lo, hi)
    return X


def _start_points(lo: FloatArray, hi: FloatArray, rng: np.random.Generator) -> FloatArray:
    """The centre, the corners (up to 256 of them, random ones beyond) and random points."""
    n = lo.shape[0]
    if n <= 8:
        bits = np.array(list(itertools.product((0.0, 1.0), repeat=n)))
    else:
        bits = rng.integers(0, 2, size=(256, n)).astype(np.float64)
    corners = lo + bits * (hi - lo)
    rand = lo + rng.random((64, n)) * (hi - lo)
    return np.vstack([(lo + hi) / 2.0, corners, rand])


# ---------------------------------------------------------------------- the search
def _check_args(
    net: Any,
    input_box: Any,
    c: Any,
    d: Any,
    time_limit: Any,
    gap_abs: Any,
    gap_rel: Any,
    node_limit: Any,
    executor: Any,
    split: Any,
    branching: Any,
    stop_at: Any,
) -> tuple[Box, FloatArray, float, float | None, float, float, int | None, float | None]:
    check_domain(net, input_box, "input_box")
    if input_box.lower.ndim != 1:
        raise ShapeError(f"`input_box` must be a single box (n_in,); got a batch of shape {input_box.lower.shape}.")
    cv = as_float_array("c", c)
    if cv.ndim == 0 and net.n_out == 1:
        cv = cv.reshape(1)
    if cv.shape != (net.n_out,):
        raise ShapeError(f"`c` has shape {cv.shape}; expected ({net.n_out},) to match the network's outputs.")
    if not np.all(np.isfinite(cv)):
        raise ValidationError(f"`c` must be finite; got {cv.tolist()}.")
    try:
        dv = float(d)
    except (TypeError, ValueError):
        raise ValidationError(f"`d` must be a finite number; got {d!r}.") from None
    if not math.isfinite(dv):
        raise ValidationError(f"`d` must be a finite number; got {d!r}.")
    tl = None if time_limit is None else check_positive_float("time_limit", time_limit)
    ga = check_nonneg_float("gap_abs", gap_abs)
    gr = check_nonneg_float("gap_rel", gap_rel)
    nl = None if node_limit is None else check_positive_int("node_limit", node_limit)
    if executor is not None and not isinstance(executor, Executor):
        raise TypeError(f"`executor` must be a concurrent.futures.Executor or None; got {type(executor).__name__}.")
    if split not in SPLITS:
        raise ValidationError(f"`split` must be one of {', '.join(SPLITS)}; got {split!r}.")
    if branching not in BRANCHING_RULES:
        raise ValidationError(f"`branching` must be one of {', '.join(BRANCHING_RULES)}; got {branching!r}.")
    st = None
    if stop_at is not None:
        try:
            st = float(stop_at)
        except (TypeError, ValueError):
            raise ValidationError(f"`stop_at` must be a finite number or None; got {stop_at!r}.") from None
        if not math.isfinite(st):
            raise ValidationError(f"`stop_at` must be a finite number or None; got {stop_at!r}.")
    return input_box, readonly(cv), dv, tl, ga, gr, nl, st


def maximize(
    net: ReLUNetwork,
    input_box: Box,
    c: ArrayLike,
    d: float = 0.0,
    *,
    time_limit: float | None = None,
    gap_abs: float = 1e-6,
    gap_rel: float = 1e-6,
    node_limit: int | None = None,
    executor: Executor | None = None,
    split: str = "auto",
    branching: str = "babsr",
    stop_at: float | None = None,
) -> BabResult:
    r"""The maximum of :math:`c^\top f(x) + d` over ``input_box``, by branch and bound on ReLU splits.

    Nodes are the box with some unstable neurons fixed active (:math:`\hat z \ge 0`) or
    inactive (:math:`\hat z \le 0`). Each is bounded by batched α,β-CROWN: CROWN
    intermediate bounds with the split neurons' intervals clamped (active
    :math:`[\max(l, 0), u]`, inactive :math:`[l, \min(u, 0)]`), then the objective's bound
    with optimised lower slopes :math:`\alpha` and split multipliers :math:`\beta`
    (projected Adam steps, warm-started from the parent). The search is best-first on the
    bound, pops up to 64 nodes at a time and splits the neuron chosen by
    ``branching``. A node whose neurons are all fixed (split or stable) is closed by the
    LP of its activation pattern (HiGHS), which is exact. Incumbents: the box centre, its
    corners and random points improved by projected gradient ascent, then the maximiser
    of every node's linear bound.

    Parameters
    ----------
    net : ReLUNetwork
    input_box : Box
        Finite input box ``(n_in,)``.
    c : array_like, shape ``(n_out,)``
        Objective weights on the network's outputs.
    d : float
        Objective offset.
    time_limit : float, optional
        Wall-clock seconds (> 0); the search stops at the last batch that fits.
    gap_abs, gap_rel : float
        Stop when ``upper - lower <= gap_abs`` or ``(upper - lower) / max(1, |lower|) <= gap_rel``.
    node_limit : int, optional
        Most nodes bounded (>= 1).
    executor : concurrent.futures.Executor, optional
        Bounds each batch in two halves on the executor's workers.
    split : {"auto", "input", "relu"}
        What a node is split on: ``"input"`` halves the input box along one dimension
        while the node has a free unstable neuron (then its pattern LP closes it);
        ``"relu"`` fixes one unstable neuron; ``"auto"`` is ``"input"`` for networks
        with at most 8 inputs (measured on 3 to 5 inputs: 20x
        to 1000x fewer nodes than ReLU splits), ``"relu"`` beyond.
    branching : {"babsr", "width"}
        The neuron a ReLU split fixes; see :data:`BRANCHING_RULES`.
    stop_at : float, optional
        Decide only which side of ``stop_at`` the maximum lies on: stop as soon as an
        incumbent reaches ``value >= stop_at`` (status ``OBJECTIVE_TARGET``) or the
        certified ``upper_bound`` falls below it (``OBJECTIVE_BOUND``); nodes whose bound is
        below ``stop_at`` are dropped without closing their gap. Both bounds stay valid.

    Returns
    -------
    BabResult
        ``status`` is ``OPTIMAL`` only when the gap closed.

    References
    ----------
    Bunel et al., "Branch and Bound for Piecewise Linear Neural Network Verification",
    JMLR 21, 2020; Wang et al., "Beta-CROWN: Efficient Bound Propagation with Per-neuron
    Split Constraints for Neural Network Robustness Verification", NeurIPS 2021.
    """
    box, cv, dv, tl, ga, gr, nl, st = _check_args(
        net, input_box, c, d, time_limit, gap_abs, gap_rel, node_limit, executor, split, branching, stop_at
    )
    return _search(net, box, cv, dv, tl, ga, gr, nl, executor, _input_split(net, split), branching, "max", st)


def minimize(
    net: ReLUNetwork,
    input_box: Box,
    c: ArrayLike,
    d: float = 0.0,
    *,
    time_limit: float | None = None,
    gap_abs: float = 1e-6,
    gap_rel: float = 1e-6,
    node_limit: int | None = None,
    executor: Executor | None = None,
    split: str = "auto",
    branching: str = "babsr",
    stop_at: float | None = None,
) -> BabResult:
    r"""The minimum of :math:`c^\top f(x) + d` over ``input_box``: :func:`maximize` of its negation.

    Parameters and returns as :func:`maximize`; the result has ``sense="min"``,
    ``upper_bound == value`` and a certified ``lower_bound``. With ``stop_at``, the search
    stops once ``value <= stop_at`` (``OBJECTIVE_TARGET``) or ``lower_bound > stop_at``
    (``OBJECTIVE_BOUND``).
    """
    box, cv, dv, tl, ga, gr, nl, st = _check_args(
        net, input_box, c, d, time_limit, gap_abs, gap_rel, node_limit, executor, split, branching, stop_at
    )
    tau = None if st is None else -st
    return _search(net, box, -cv, -dv, tl, ga, gr, nl, executor, _input_split(net, split), branching, "min", tau)


def _input_split(net: ReLUNetwork, split: str) -> bool:
    return split == "input" or (split == "auto" and net.n_in <= _INPUT_SPLIT_DIMS)


def _search(
    net: ReLUNetwork,
    box: Box,
    c: FloatArray,
    d: float,
    time_limit: float | None,
    gap_abs: float,
    gap_rel: float,
    node_limit: int | None,
    executor: Executor | None,
    input_split: bool,
    rule: str,
    sense: Literal["max", "min"],
    stop_at: float | None = None,
) -> BabResult:
    """Best-first search maximising ``g``; ``stop_at`` is in the internal (max) sense."""
    t0 = time.perf_counter()
    keep_freed_memory()  # the nodes' numpy temporaries: see milpreach.core.memory
    # an incumbent at or above `target` ends the search; a node bounded below `floor` is dropped
    target = math.inf if stop_at is None else stop_at
    floor = -math.inf if stop_at is None else stop_at
    prep = _Prep(net, c, d)
    prep.input_split = input_split
    xlo, xhi = np.array(box.lower), np.array(box.upper)
    rng = np.random.default_rng(0)

    # incumbent: cheap attacks from the centre, corners and random points
    starts = _start_points(xlo, xhi, rng)
    vals = prep.value(starts)
    top = starts[np.argsort(-vals)[:16]]
    climbed = _ascend(prep, top, xlo, xhi, 30)
    cand = np.vstack([starts, climbed])
    cv = prep.value(cand)
    k = int(np.argmax(cv))
    inc_x, inc = cand[k].copy(), float(cv[k])

    def tol() -> float:
        return max(gap_abs, gap_rel * max(1.0, abs(inc)))

    info: dict[str, Any] = {"leaf_lps": 0, "lp_failures": 0, "max_depth": 0}
    if inc >= target:  # an attack already decided it: no bounding at all
        info["open_bound"] = math.inf if sense == "max" else -math.inf
        return _result(net, c, d, inc_x, math.inf, SolveStatus.OBJECTIVE_TARGET, 0, t0, sense, info)
    if prep.H == 0:  # an affine network: the maximum is at the vertex the signs of w_L pick
        inc_x = np.where(prep.wL >= 0.0, xhi, xlo)
        return _result(net, c, d, inc_x, -math.inf, SolveStatus.OPTIMAL, 1, t0, sense, info)
    N = prep.N
    root = _Nodes(
        xlo[None, :].copy(),
        xhi[None, :].copy(),
        np.full((1, N), -np.inf),
        np.full((1, N), np.inf),
        np.zeros((1, N), dtype=np.int8),
        np.zeros((1, N)),
        np.zeros((1, N)),
        np.zeros(1, dtype=np.int32),
    )
    _intermediate(prep, root, 0)
    # the adaptive CROWN slopes as the starting alpha
    root.alpha = (root.hi > -root.lo).astype(np.float64)
    root = _bound(prep, root, prep.H, _ROOT_ITERS, rule)  # start = H: intermediates done
    info["root_bound"] = float(root.ub[0]) if sense == "max" else -float(root.ub[0])
    info["root_unstable"] = int(((root.lo < 0) & (root.hi > 0)).sum())
    nodes_done = 1

    heap: list[tuple[float, int, int, int]] = []  # (-ub, tiebreak, chunk id, row)
    chunks: dict[int, list[Any]] = {}  # id -> [nodes, rows left]
    counter = itertools.count()
    pruned_max = -math.inf  # the largest bound of a node dropped within the tolerance
    stuck = -math.inf  # bounds of nodes no method could close (failed leaf LPs)

    def offer(X: FloatArray) -> None:
        nonlocal inc, inc_x
        v = prep.value(X)
        k = int(np.argmax(v))
        if v[k] > inc:
            inc, inc_x = float(v[k]), X[k].copy()

    def file(batch: _Nodes) -> None:
        """Close the leaves of a bounded batch by LP, push the rest, track what was dropped."""
        nonlocal pruned_max, stuck
        offer(batch.xstar)
        info["max_depth"] = max(info["max_depth"], int(batch.depth.max(initial=0)))
        live = (batch.ub > inc + tol()) & (batch.ub >= floor)
        dropped = batch.ub[~live]
        if dropped.size:
            pruned_max = max(pruned_max, float(dropped.max()))
        for r in np.flatnonzero(live & (batch.branch < 0)):
            info["leaf_lps"] += 1
            status, val, x = _leaf_lp(prep, batch, int(r))
            if status is SolveStatus.OPTIMAL and x is not None:
                offer(x[None, :])
                pruned_max = max(pruned_max, min(val, float(batch.ub[r])))
            elif status is SolveStatus.INFEASIBLE:
                pass  # an empty pattern region
            else:
                info["lp_failures"] += 1
                stuck = max(stuck, float(batch.ub[r]))
            live[r] = False
        rows = np.flatnonzero(live)
        if rows.size == 0:
            return
        cid = next(counter)
        chunks[cid] = [batch, rows.size]
        for r in rows:
            heapq.heappush(heap, (-float(batch.ub[r]), next(counter), cid, int(r)))

    file(root)
    status = SolveStatus.OPTIMAL
    per_parent_s = 0.0  # the last batch's seconds per parent: the next batch is sized to fit
    while heap:
        if -heap[0][0] - inc <= tol() and stuck - inc <= tol():
            break
        if inc >= target:
            status = SolveStatus.OBJECTIVE_TARGET
            break
        elapsed = time.perf_counter() - t0
        if node_limit is not None and nodes_done >= node_limit:
            status = SolveStatus.NODE_LIMIT
            break
        budget = _BATCH if node_limit is None else max(1, min(_BATCH, (node_limit - nodes_done) // 2))
        if time_limit is not None:
            # a batch's cost grows with its size (a small one overestimates the cost per parent)
            left = time_limit - elapsed
            fits = budget if per_parent_s <= 0.0 else int(left / per_parent_s)
            if left <= 0.0 or fits < 1:
                status = SolveStatus.TIME_LIMIT
                break
            budget = min(budget, fits)
        picks: dict[int, tuple[_Nodes, list[int]]] = {}
        n_picked = 0
        while heap and n_picked < budget:
            negub, _, cid, r = heapq.heappop(heap)
            chunk = chunks[cid]
            chunk[1] -= 1
            if -negub <= inc + tol() or -negub < floor:
                pruned_max = max(pruned_max, -negub)
            else:
                picks.setdefault(cid, (chunk[0], []))[1].append(r)
                n_picked += 1
            if chunk[1] == 0:
                del chunks[cid]
        if not picks:
            continue
        tb = time.perf_counter()
        parents = _Nodes.cat([nodes.take(np.array(rows)) for nodes, rows in picks.values()])
        children, start = _children(prep, parents)
        bounded = _bound_batch(prep, children, start, _NODE_ITERS, rule, executor)
        nodes_done += bounded.lo.shape[0]
        file(bounded)
        per_parent_s = (time.perf_counter() - tb) / parents.lo.shape[0]
        picks.clear()
    open_bound = max((-e[0] for e in heap), default=-math.inf)
    info["open_bound"] = open_bound if sense == "max" else -open_bound
    dropped = max(open_bound, pruned_max, stuck)
    if status is SolveStatus.OPTIMAL and stuck - inc > tol():
        status = SolveStatus.UNKNOWN  # leaf LPs failed: their nodes keep an open CROWN bound
    elif status is SolveStatus.OPTIMAL and stop_at is not None and max(open_bound, pruned_max) - inc > tol():
        status = SolveStatus.OBJECTIVE_BOUND  # nodes were dropped below stop_at, their gaps open
    elif status is SolveStatus.OBJECTIVE_TARGET and max(dropped, inc) - inc <= tol():
        status = SolveStatus.OPTIMAL
    return _result(net, c, d, np.clip(inc_x, xlo, xhi), dropped, status, nodes_done, t0, sense, info)


def _children(prep: _Prep, parents: _Nodes) -> tuple[_Nodes, int]:
    """Two children per parent, and the first hidden layer whose bounds they must recompute.

    A neuron split gives the neuron fixed active, then inactive (layers after its own
    change); an input split (``branch >= N``) the lower, then the upper half of the box
    (every layer changes).
    """
    B = parents.lo.shape[0]
    N = prep.N
    kids = _Nodes.cat([parents, parents])
    kids.depth = kids.depth + 1
    first, second = np.arange(B), np.arange(B, 2 * B)
    neuron = np.flatnonzero(parents.branch < N)
    if neuron.size:
        col = parents.branch[neuron]
        a, i = first[neuron], second[neuron]
        kids.split[a, col] = 1
        kids.split[i, col] = -1
        kids.lo[a, col] = np.maximum(kids.lo[a, col], 0.0)
        kids.hi[i, col] = np.minimum(kids.hi[i, col], 0.0)
        kids.beta[a, col] = 0.0
        kids.beta[i, col] = 0.0
    box = np.flatnonzero(parents.branch >= N)
    if box.size:
        dim = parents.branch[box] - N
        mid = (parents.xlo[box, dim] + parents.xhi[box, dim]) / 2.0
        kids.xhi[first[box], dim] = mid
        kids.xlo[second[box], dim] = mid
        return kids, 0
    return kids, int(prep.layer_of[parents.branch].min()) + 1


def _result(
    net: ReLUNetwork,
    c: FloatArray,
    d: float,
    x: FloatArray,
    open_bound: float,
    status: SolveStatus,
    nodes: int,
    t0: float,
    sense: Literal["max", "min"],
    info: dict[str, Any],
) -> BabResult:
    """The result in the caller's sense, the incumbent re-simulated with ``net.forward``."""
    value = float(c @ net.forward(x)) + d
    upper = max(value, open_bound)
    gap = relative_gap(value, upper, "max")
    elapsed = time.perf_counter() - t0
    if sense == "max":
        return BabResult(value, x, value, upper, status, gap, nodes, elapsed, "max", info)
    return BabResult(-value, x, -upper, -value, status, gap, nodes, elapsed, "min", info)
