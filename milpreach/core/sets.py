"""Sets used as inputs, bounds and constraints: boxes, zonotopes and H-polytopes.

All are frozen values over read-only float64 arrays; operations return new sets.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from milpreach.core import tolerances as tol
from milpreach.core.errors import ShapeError, SolverError, ValidationError
from milpreach.core.validation import (
    FloatArray,
    as_float_array,
    as_vector,
    check_finite,
    check_positive_int,
    readonly,
)

__all__ = ["Box", "HPolytope", "Zonotope", "pontryagin_difference", "shrunk_box"]


@dataclass(frozen=True, eq=False)
class Box:
    r"""An axis-aligned box :math:`\{x : l \le x \le u\}`, or a batch of boxes.

    Parameters
    ----------
    lower, upper : array_like, shape ``(n,)`` or ``(batch, n)``
        Finite bounds with ``lower <= upper`` entrywise. A batch of boxes shares one
        dimension ``n``; the bound methods accept one and return batched results.
    """

    lower: FloatArray
    upper: FloatArray

    def __init__(self, lower: ArrayLike, upper: ArrayLike) -> None:
        lo = as_float_array("lower", lower)
        hi = as_float_array("upper", upper)
        if lo.ndim == 0:
            lo = lo.reshape(1)
        if hi.ndim == 0:
            hi = hi.reshape(1)
        if lo.ndim not in (1, 2) or lo.shape[-1] == 0:
            raise ShapeError(f"`lower` must have shape (n,) or (batch, n) with n >= 1; got {lo.shape}.")
        if lo.shape != hi.shape:
            raise ShapeError(f"`lower` has shape {lo.shape} but `upper` has shape {hi.shape}; expected equal shapes.")
        check_finite("lower", lo)
        check_finite("upper", hi)
        bad = lo > hi
        if bad.any():
            idx = tuple(int(i) for i in np.argwhere(bad)[0])
            raise ValidationError(
                f"`lower` must be <= `upper`; at index {idx if len(idx) > 1 else idx[0]} "
                f"lower = {float(lo[idx])!r} > upper = {float(hi[idx])!r}."
            )
        object.__setattr__(self, "lower", readonly(np.ascontiguousarray(lo)))
        object.__setattr__(self, "upper", readonly(np.ascontiguousarray(hi)))

    @classmethod
    def _trusted(cls, lower: FloatArray, upper: FloatArray) -> Box:
        """Build without validation, for inner code whose arrays are known good."""
        obj = object.__new__(cls)
        object.__setattr__(obj, "lower", readonly(np.ascontiguousarray(lower, dtype=np.float64)))
        object.__setattr__(obj, "upper", readonly(np.ascontiguousarray(upper, dtype=np.float64)))
        return obj

    # ------------------------------------------------------------------ constructors
    @classmethod
    def point(cls, x: ArrayLike) -> Box:
        """The degenerate box ``{x}``."""
        arr = as_float_array("x", x)
        return cls(arr, arr)

    @classmethod
    def linf(cls, center: ArrayLike, radius: ArrayLike) -> Box:
        """The box ``center ± radius`` (an l∞ ball when ``radius`` is a scalar)."""
        c = as_float_array("center", center)
        r = as_float_array("radius", radius)
        check_finite("radius", r)
        if (r < 0).any():
            raise ValidationError(f"`radius` must be >= 0; got {float(r.min())!r}.")
        r = np.broadcast_to(r, c.shape) if c.ndim else r
        return cls(c - r, c + r)

    @classmethod
    def product(cls, *boxes: Box) -> Box:
        """Cartesian product: the box of the concatenated coordinates (batch sizes must agree)."""
        if not boxes:
            raise ValidationError("Box.product needs at least one box; got none.")
        batched = [b for b in boxes if b.is_batch]
        if batched:
            n = batched[0].batch_size
            if any(b.batch_size != n for b in batched):
                raise ShapeError("Box.product: batched boxes must share one batch size.")
            los = [np.broadcast_to(b.lower, (n, b.dim)) for b in boxes]
            his = [np.broadcast_to(b.upper, (n, b.dim)) for b in boxes]
            return cls._trusted(np.concatenate(los, axis=1), np.concatenate(his, axis=1))
        return cls._trusted(np.concatenate([b.lower for b in boxes]), np.concatenate([b.upper for b in boxes]))

    @classmethod
    def hull(cls, points: ArrayLike) -> Box:
        """The smallest box holding ``points`` of shape ``(m, n)``."""
        P = as_float_array("points", points)
        if P.ndim != 2 or P.shape[0] == 0:
            raise ShapeError(f"`points` must have shape (m, n) with m >= 1; got {P.shape}.")
        return cls(P.min(axis=0), P.max(axis=0))

    # ------------------------------------------------------------------ facts
    @property
    def dim(self) -> int:
        """Dimension ``n``."""
        return int(self.lower.shape[-1])

    @property
    def is_batch(self) -> bool:
        """True for a batch of boxes (arrays of shape ``(batch, n)``)."""
        return self.lower.ndim == 2

    @property
    def batch_size(self) -> int:
        """Number of boxes in a batch (1 for a single box)."""
        return int(self.lower.shape[0]) if self.is_batch else 1

    @property
    def center(self) -> FloatArray:
        """Midpoint ``(l + u) / 2``."""
        return readonly((self.lower + self.upper) / 2.0)

    @property
    def radius(self) -> FloatArray:
        """Half-width ``(u - l) / 2``."""
        return readonly((self.upper - self.lower) / 2.0)

    @property
    def widths(self) -> FloatArray:
        """Side lengths ``u - l``."""
        return readonly(self.upper - self.lower)

    def volume(self) -> Any:
        """Product of the side lengths (the area in 2-D); an array for a batch."""
        v = np.prod(self.upper - self.lower, axis=-1)
        return float(v) if not self.is_batch else v

    def vertices(self) -> FloatArray:
        """The ``2**n`` corners of a single box, shape ``(2**n, n)``."""
        if self.is_batch:
            raise ShapeError("Box.vertices is defined for a single box; got a batch.")
        n = self.dim
        bits = ((np.arange(2**n)[:, None] >> np.arange(n)) & 1).astype(bool)
        return np.where(bits, self.upper, self.lower)

    def sample(self, m: int, rng: np.random.Generator | int | None = None) -> FloatArray:
        """``m`` points drawn uniformly from a single box, shape ``(m, n)``."""
        gen = np.random.default_rng(rng)
        return self.lower + (self.upper - self.lower) * gen.random((m, self.dim))

    def __getitem__(self, index: Any) -> Box:
        """Box ``index`` of a batch (or a sub-batch for a slice)."""
        if not self.is_batch:
            raise ShapeError("indexing a Box selects from a batch; this box is not a batch.")
        return Box._trusted(self.lower[index], self.upper[index])

    def coords(self, index: Any) -> Box:
        """The box of the coordinates selected by ``index`` (a projection)."""
        return Box._trusted(self.lower[..., index], self.upper[..., index])

    def contains(self, x: ArrayLike, tol: float = 0.0) -> Any:
        """Whether ``x`` (shape ``(n,)`` or ``(m, n)``) lies in the box, up to ``tol``."""
        X = np.asarray(x, dtype=np.float64)
        ok = (self.lower - tol <= X) & (self.upper + tol >= X)
        res = ok.all(axis=-1)
        return bool(res) if res.ndim == 0 else res

    def contains_box(self, other: Box, tol: float = 0.0) -> bool:
        """Whether ``other`` lies inside this box, up to ``tol``."""
        return bool(np.all(other.lower >= self.lower - tol) and np.all(other.upper <= self.upper + tol))

    def intersection(self, other: Box) -> Box | None:
        """The intersection, or None when it is empty."""
        lo = np.maximum(self.lower, other.lower)
        hi = np.minimum(self.upper, other.upper)
        if np.any(lo > hi):
            return None
        return Box._trusted(lo, hi)

    def union_hull(self, other: Box) -> Box:
        """The smallest box holding both boxes."""
        return Box._trusted(np.minimum(self.lower, other.lower), np.maximum(self.upper, other.upper))

    def translate(self, offset: ArrayLike) -> Box:
        """The box shifted by ``offset``."""
        d = np.asarray(offset, dtype=np.float64)
        return Box._trusted(self.lower + d, self.upper + d)

    def __repr__(self) -> str:
        if self.is_batch:
            return f"Box(batch={self.batch_size}, dim={self.dim})"
        lo, hi = (np.array2string(a, precision=4) for a in (self.lower, self.upper))
        return f"Box(lower={lo}, upper={hi})"


# ====================================================================== helpers
def _directions(name: str, direction: ArrayLike, n: int) -> tuple[FloatArray, bool]:
    """Canonical ``(k, n)`` directions and whether a single ``(n,)`` direction was given."""
    D = as_float_array(name, direction)
    if D.ndim == 1 and D.shape[0] == n:
        D, single = D[None, :], True
    elif D.ndim == 2 and D.shape[1] == n:
        single = False
    else:
        raise ShapeError(f"`{name}` has shape {D.shape}; expected ({n},) or (k, {n}).")
    check_finite(name, D)
    return np.ascontiguousarray(D), single


def _single_box(name: str, box: Box) -> Box:
    if box.is_batch:
        raise ShapeError(f"`{name}` must be a single Box; got a batch of {box.batch_size} boxes.")
    return box


def _support(S: Box | Zonotope | HPolytope, D: FloatArray) -> FloatArray:
    """Support function of ``S`` in each row of ``D`` (shape ``(k, n)``), shape ``(k,)``."""
    if isinstance(S, Box):
        return np.asarray(D @ S.center + np.abs(D) @ S.radius, dtype=np.float64)
    if isinstance(S, Zonotope):
        return np.asarray(D @ S.center + np.abs(D @ S.generators).sum(axis=1), dtype=np.float64)
    if isinstance(S, HPolytope):
        return np.array([_lp_max(S.H, S.h, d) for d in D], dtype=np.float64)
    raise TypeError(f"expected a Box, Zonotope or HPolytope; got {type(S).__name__}.")


def _lp_max(H: FloatArray, h: FloatArray, d: FloatArray) -> float:
    r"""``max d.x s.t. H x <= h`` by HiGHS: ``+inf`` when unbounded, ``-inf`` when infeasible."""
    from scipy.optimize import linprog

    n = d.shape[0]
    if H.shape[0] == 0:  # all of R^n
        return 0.0 if not d.any() else math.inf
    res = linprog(-d, A_ub=H, b_ub=h, bounds=[(None, None)] * n, method="highs")
    if res.status == 0:
        return float(-res.fun) + 0.0  # + 0.0 turns -0.0 into 0.0
    # HiGHS may answer "infeasible or unbounded"; a pure feasibility LP tells them apart.
    feas = linprog(np.zeros(n), A_ub=H, b_ub=h, bounds=[(None, None)] * n, method="highs")
    if feas.status == 2:
        return -math.inf
    if feas.status == 0 and res.status in (2, 3):
        return math.inf
    raise SolverError(f"HiGHS could not solve a support-function LP: status {res.status}, {res.message!r}.")


def _same_dim(op: str, a: Any, b: Any) -> None:
    if a.dim != b.dim:
        raise ShapeError(f"{op}: the sets have dimensions {a.dim} and {b.dim}; expected equal dimensions.")


# ====================================================================== zonotopes
@dataclass(frozen=True, eq=False)
class Zonotope:
    r"""A zonotope :math:`\{c + G \xi : \xi \in [-1, 1]^m\}`.

    Parameters
    ----------
    center : array_like, shape ``(n,)``
        The center ``c``.
    generators : array_like, shape ``(n, m)``
        One generator per column; ``m = 0`` (shape ``(n, 0)``) is the point ``{c}``.

    Notes
    -----
    Zonotopes are closed under linear maps and Minkowski sums, which is why the tube-MPC
    sets (sums of images of the disturbance set) are kept in this form. Support
    functions are closed-form: :math:`h(d) = c^\top d + \lVert G^\top d \rVert_1`.
    """

    center: FloatArray
    generators: FloatArray

    def __init__(self, center: ArrayLike, generators: ArrayLike) -> None:
        c = as_vector("center", center)
        if c.shape[0] == 0:
            raise ShapeError("`center` must have length n >= 1; got an empty array.")
        G = as_float_array("generators", generators)
        n = c.shape[0]
        if G.ndim != 2 or G.shape[0] != n:
            raise ShapeError(
                f"`generators` has shape {G.shape}; expected ({n}, m) to match the {n}-dimensional `center`."
            )
        check_finite("generators", G)
        object.__setattr__(self, "center", readonly(c))
        object.__setattr__(self, "generators", readonly(np.ascontiguousarray(G)))

    @classmethod
    def _trusted(cls, center: FloatArray, generators: FloatArray) -> Zonotope:
        """Build without validation, for inner code whose arrays are known good."""
        obj = object.__new__(cls)
        object.__setattr__(obj, "center", readonly(np.ascontiguousarray(center, dtype=np.float64)))
        object.__setattr__(obj, "generators", readonly(np.ascontiguousarray(generators, dtype=np.float64)))
        return obj

    @classmethod
    def from_box(cls, box: Box) -> Zonotope:
        """The box as a zonotope: one axis-aligned generator per side of nonzero width."""
        b = _single_box("box", box)
        keep = b.radius > 0
        return cls._trusted(b.center, np.diag(b.radius)[:, keep])

    # ------------------------------------------------------------------ facts
    @property
    def dim(self) -> int:
        """Dimension ``n``."""
        return int(self.center.shape[0])

    @property
    def n_generators(self) -> int:
        """Number of generators ``m``."""
        return int(self.generators.shape[1])

    def __repr__(self) -> str:
        return f"Zonotope(dim={self.dim}, n_generators={self.n_generators})"

    def support(self, direction: ArrayLike) -> Any:
        r"""Support function :math:`h(d) = \max_{x \in Z} d^\top x = c^\top d + \sum_j |g_j^\top d|`.

        Parameters
        ----------
        direction : array_like, shape ``(n,)`` or ``(k, n)``

        Returns
        -------
        float or ndarray of shape ``(k,)``
        """
        D, single = _directions("direction", direction, self.dim)
        h = _support(self, D)
        return float(h[0]) if single else h

    def interval_hull(self) -> Box:
        """The smallest box holding the zonotope: ``c ± sum_j |g_j|``."""
        r = np.abs(self.generators).sum(axis=1)
        return Box._trusted(self.center - r, self.center + r)

    def linear_map(self, M: ArrayLike) -> Zonotope:
        """The image ``{M x : x in Z}`` for ``M`` of shape ``(p, n)``."""
        A = as_float_array("M", M)
        if A.ndim != 2 or A.shape[1] != self.dim:
            raise ShapeError(f"`M` has shape {A.shape}; expected (p, {self.dim}) to act on this {self.dim}-D zonotope.")
        check_finite("M", A)
        return Zonotope._trusted(A @ self.center, A @ self.generators)

    def translate(self, offset: ArrayLike) -> Zonotope:
        """The zonotope shifted by ``offset`` of shape ``(n,)``."""
        d = as_vector("offset", offset, self.dim)
        return Zonotope._trusted(self.center + d, self.generators)

    def scale(self, factor: float) -> Zonotope:
        """The image under ``x -> factor * x`` (about the origin, not the center)."""
        f = float(factor)
        if not np.isfinite(f):
            raise ValidationError(f"`factor` must be a finite number; got {factor!r}.")
        return Zonotope._trusted(f * self.center, f * self.generators)

    def minkowski_sum(self, other: Zonotope | Box) -> Zonotope:
        """The Minkowski sum ``{x + y : x in self, y in other}`` (generators concatenated)."""
        if isinstance(other, Box):
            other = Zonotope.from_box(other)
        if not isinstance(other, Zonotope):
            raise TypeError(f"`other` must be a Zonotope or a Box; got {type(other).__name__}.")
        _same_dim("Zonotope.minkowski_sum", self, other)
        return Zonotope._trusted(
            self.center + other.center, np.concatenate([self.generators, other.generators], axis=1)
        )

    # ------------------------------------------------------------------ measure
    def volume(self) -> float:
        r"""The exact ``n``-dimensional volume (area in 2-D).

        Uses :math:`\operatorname{vol}(Z) = 2^n \sum_{S} |\det G_S|` over the ``n``-subsets
        ``S`` of the generators (the classical volume formula of zonotopes). The cost is
        :math:`O(m^3)` in 3-D and :math:`\binom{m}{n}` determinants
        in general (in 2-D the pairs are summed in :math:`O(m \log m)` after sorting the
        generators by angle). Zero when ``m < n`` or the generators do not span ``R^n``.
        """
        G = self.generators
        n, m = G.shape
        if m < n:
            return 0.0
        if n == 1:
            return float(2.0 * np.abs(G).sum())
        if n == 2:
            # With every generator turned into the upper half plane and sorted by angle,
            # g_i x g_j >= 0 for i < j, so the sum of |det| telescopes into prefix sums.
            flip = (G[1] < 0) | ((G[1] == 0) & (G[0] < 0))
            H = np.where(flip, -G, G)
            H = H[:, np.argsort(np.arctan2(H[1], H[0]), kind="stable")]
            px = np.cumsum(H[0]) - H[0]  # sum of x_i over i < j
            py = np.cumsum(H[1]) - H[1]
            return float(4.0 * np.abs(np.sum(H[1] * px - H[0] * py)))
        if n == 3:
            g = G.T
            cross = np.cross(g[:, None, :], g[None, :, :])  # (m, m, 3): g_j x g_k
            total = 0.0
            for i in range(m):
                total += float(np.abs(cross @ g[i]).sum())
            # ordered triples of distinct indices count each subset 3! = 6 times
            return 8.0 * total / 6.0
        total = 0.0
        combos = itertools.combinations(range(m), n)
        while True:
            chunk = np.array(list(itertools.islice(combos, 20_000)), dtype=np.intp)
            if chunk.size == 0:
                break
            sub = np.transpose(G[:, chunk], (1, 0, 2))  # (chunk, n, n)
            total += float(np.abs(np.linalg.det(sub)).sum())
        return float(2.0**n * total)

    # ------------------------------------------------------------------ order reduction
    def reduce_order(self, max_generators: int) -> Zonotope:
        """An outer approximation with at most ``max_generators`` generators.

        Girard's method (Girard, HSCC 2005): the generators with the smallest
        ``||g||_1 - ||g||_inf`` (the ones closest to axis-aligned, which a box covers
        with little loss) are replaced by their interval hull, ``n`` axis-aligned
        generators; the others are kept. The result contains the original zonotope.

        Parameters
        ----------
        max_generators : int
            At least ``n``; a zonotope with no more generators is returned unchanged.
        """
        k = check_positive_int("max_generators", max_generators)
        n, m = self.generators.shape
        if k < n:
            raise ValidationError(
                f"`max_generators` must be >= the dimension {n} (the boxed generators alone need {n}); got {k}."
            )
        if m <= k:
            return self
        G = self.generators
        score = np.abs(G).sum(axis=0) - np.abs(G).max(axis=0)
        order = np.argsort(score, kind="stable")  # ascending: boxed first
        n_boxed = m - (k - n)
        boxed, kept = order[:n_boxed], order[n_boxed:]
        box_gens = np.diag(np.abs(G[:, boxed]).sum(axis=1))
        return Zonotope._trusted(self.center, np.concatenate([G[:, np.sort(kept)], box_gens], axis=1))

    # ------------------------------------------------------------------ points
    def contains(self, x: ArrayLike, tol: float = 1e-9) -> Any:
        r"""Whether points lie in the zonotope, by one LP per point (HiGHS).

        A point ``x`` is inside when :math:`\min_{\xi \in [-1,1]^m} \lVert G\xi - (x - c)
        \rVert_\infty \le` ``tol``.

        Parameters
        ----------
        x : array_like, shape ``(n,)`` or ``(k, n)``
        tol : float
            Absolute tolerance on the residual.

        Returns
        -------
        bool or ndarray of bool, shape ``(k,)``
        """
        from scipy.optimize import linprog

        X, single = _directions("x", x, self.dim)
        n, m = self.generators.shape
        out = np.empty(X.shape[0], dtype=bool)
        if m == 0:
            out[:] = np.abs(X - self.center).max(axis=1) <= tol
            return bool(out[0]) if single else out
        G = self.generators
        ones = np.ones((n, 1))
        A_ub = np.block([[G, -ones], [-G, -ones]])  # G xi - y <= t and y - G xi <= t
        cost = np.zeros(m + 1)
        cost[-1] = 1.0
        bounds = [(-1.0, 1.0)] * m + [(0.0, None)]
        for i, y in enumerate(X - self.center):
            res = linprog(cost, A_ub=A_ub, b_ub=np.concatenate([y, -y]), bounds=bounds, method="highs")
            if res.status != 0:
                raise SolverError(f"HiGHS failed on a zonotope membership LP: {res.message!r}.")
            out[i] = res.fun <= tol
        return bool(out[0]) if single else out

    def sample(self, m: int, rng: np.random.Generator | int | None = None) -> FloatArray:
        r"""``m`` points ``c + G xi`` with ``xi`` uniform on :math:`[-1, 1]^{m_G}`, shape ``(m, n)``.

        The points lie in the zonotope but are not uniform on it (they concentrate near
        the center when there are many generators); :meth:`sample_vertices` draws corners.
        """
        k = check_positive_int("m", m)
        gen = np.random.default_rng(rng)
        xi = gen.uniform(-1.0, 1.0, size=(k, self.n_generators))
        return self.center + xi @ self.generators.T

    def sample_vertices(self, m: int, rng: np.random.Generator | int | None = None) -> FloatArray:
        """``m`` points ``c + G xi`` with random signs ``xi in {-1, 1}^m``: extreme-ish points, shape ``(m, n)``."""
        k = check_positive_int("m", m)
        gen = np.random.default_rng(rng)
        xi = gen.choice(np.array([-1.0, 1.0]), size=(k, self.n_generators))
        return self.center + xi @ self.generators.T

    def vertices(self) -> FloatArray:
        """The vertices of a 2-D zonotope in counter-clockwise order, shape ``(p, 2)``.

        Parallel generators are merged, so every returned point is a true vertex; a
        zonotope without nonzero generators returns its center, shape ``(1, 2)``.
        """
        if self.dim != 2:
            raise ShapeError(f"Zonotope.vertices is implemented for 2-D zonotopes; this one has dimension {self.dim}.")
        G = self.generators[:, np.abs(self.generators).sum(axis=0) > 0]
        if G.shape[1] == 0:
            return self.center[None, :].copy()
        # point every generator into the upper half plane, angle in [0, pi)
        flip = (G[1] < 0) | ((G[1] == 0) & (G[0] < 0))
        G = np.where(flip, -G, G)
        angle = np.arctan2(G[1], G[0])
        G = G[:, np.argsort(angle, kind="stable")]
        merged: list[FloatArray] = [G[:, 0].copy()]
        for g in G.T[1:]:
            last = merged[-1]
            scale = np.linalg.norm(last) * np.linalg.norm(g)
            if abs(last[0] * g[1] - last[1] * g[0]) <= tol.ROUNDING * scale:
                merged[-1] = last + g
            else:
                merged.append(g.copy())
        steps = 2.0 * np.array(merged)  # (p, 2)
        start = self.center - steps.sum(axis=0) / 2.0
        walk = np.concatenate([steps, -steps], axis=0)
        return start + np.concatenate([np.zeros((1, 2)), np.cumsum(walk, axis=0)[:-1]], axis=0)

    def to_hpolytope(self) -> HPolytope:
        r"""The H-representation of a full-dimensional zonotope.

        Each facet normal is orthogonal to ``n - 1`` generators (the generalized cross
        product), with offsets :math:`\pm n^\top c + \lVert G^\top n \rVert_1` (Althoff,
        Stursberg, Buss, CDC 2010). There are at most :math:`2\binom{m}{n-1}` facets.

        Raises
        ------
        ValidationError
            When the generators do not span ``R^n`` (the set has no interior).
        """
        G = self.generators
        n, m = G.shape
        if m < n or np.linalg.matrix_rank(G) < n:
            raise ValidationError(
                f"Zonotope.to_hpolytope needs a full-dimensional zonotope; its {m} generators span "
                f"a space of dimension {np.linalg.matrix_rank(G) if m else 0} < {n}."
            )
        if n == 1:
            normals = np.ones((1, 1))
        else:
            subsets = np.array(list(itertools.combinations(range(m), n - 1)), dtype=np.intp)
            sub = np.transpose(G[:, subsets], (1, 0, 2))  # (k, n, n-1)
            normals = np.empty((subsets.shape[0], n))
            for i in range(n):
                minor = np.delete(sub, i, axis=1)
                normals[:, i] = (-1.0) ** i * np.linalg.det(minor)
            norms = np.linalg.norm(normals, axis=1)
            keep = norms > 1e-12 * max(float(norms.max()), 1e-300)
            normals = normals[keep] / norms[keep, None]
            # parallel generator subsets give the same facet; keep one of each
            sign = np.sign(normals[np.arange(normals.shape[0]), np.argmax(np.abs(normals) > 1e-12, axis=1)])
            normals = normals * sign[:, None] + 0.0
            _, first = np.unique(np.round(normals, 12), axis=0, return_index=True)
            normals = normals[np.sort(first)]
        delta = np.abs(normals @ G).sum(axis=1)
        offset = normals @ self.center
        H = np.concatenate([normals, -normals], axis=0)
        h = np.concatenate([offset + delta, -offset + delta])
        return HPolytope._trusted(H, h)


# ====================================================================== H-polytopes
@dataclass(frozen=True, eq=False)
class HPolytope:
    r"""A polyhedron :math:`\{x : H x \le h\}` (bounded or not, possibly empty).

    Parameters
    ----------
    H : array_like, shape ``(k, n)``
        Constraint normals, one per row; ``k = 0`` is all of ``R^n``.
    h : array_like, shape ``(k,)``
        Offsets.

    Notes
    -----
    Support functions, emptiness and bounding boxes are LPs solved by HiGHS through
    :func:`scipy.optimize.linprog`.
    """

    H: FloatArray
    h: FloatArray

    def __init__(self, H: ArrayLike, h: ArrayLike) -> None:
        A = as_float_array("H", H)
        if A.ndim != 2 or A.shape[1] == 0:
            raise ShapeError(f"`H` must have shape (k, n) with n >= 1; got {A.shape}.")
        b = as_float_array("h", h)
        if b.ndim == 0:
            b = b.reshape(1)
        if b.shape != (A.shape[0],):
            k = A.shape[0]
            raise ShapeError(f"`h` has shape {b.shape}; expected ({k},) to match the {k} rows of `H`.")
        check_finite("H", A)
        check_finite("h", b)
        object.__setattr__(self, "H", readonly(np.ascontiguousarray(A)))
        object.__setattr__(self, "h", readonly(np.ascontiguousarray(b)))

    @classmethod
    def _trusted(cls, H: FloatArray, h: FloatArray) -> HPolytope:
        """Build without validation, for inner code whose arrays are known good."""
        obj = object.__new__(cls)
        object.__setattr__(obj, "H", readonly(np.ascontiguousarray(H, dtype=np.float64)))
        object.__setattr__(obj, "h", readonly(np.ascontiguousarray(h, dtype=np.float64)))
        return obj

    @classmethod
    def from_box(cls, box: Box) -> HPolytope:
        """The box as ``[I; -I] x <= [upper; -lower]``."""
        b = _single_box("box", box)
        eye = np.eye(b.dim)
        return cls._trusted(np.concatenate([eye, -eye]), np.concatenate([b.upper, -b.lower]))

    @property
    def dim(self) -> int:
        """Dimension ``n``."""
        return int(self.H.shape[1])

    @property
    def n_constraints(self) -> int:
        """Number of inequalities ``k``."""
        return int(self.H.shape[0])

    def __repr__(self) -> str:
        return f"HPolytope(dim={self.dim}, n_constraints={self.n_constraints})"

    def support(self, direction: ArrayLike) -> Any:
        r"""Support function :math:`h(d) = \sup_{Hx \le h} d^\top x`, one LP per direction.

        Parameters
        ----------
        direction : array_like, shape ``(n,)`` or ``(k, n)``

        Returns
        -------
        float or ndarray of shape ``(k,)``
            ``+inf`` where the polyhedron is unbounded in ``d``, ``-inf`` everywhere when it
            is empty.
        """
        D, single = _directions("direction", direction, self.dim)
        vals = _support(self, D)
        return float(vals[0]) if single else vals

    def contains(self, x: ArrayLike, tol: float = 0.0) -> Any:
        """Whether ``x`` (shape ``(n,)`` or ``(m, n)``) satisfies ``H x <= h + tol``."""
        X, single = _directions("x", x, self.dim)
        ok = np.asarray(np.all(self.h + tol >= X @ self.H.T, axis=1))
        return bool(ok[0]) if single else ok

    def is_empty(self) -> bool:
        """Whether no point satisfies ``H x <= h`` (a feasibility LP)."""
        return _lp_max(self.H, self.h, np.zeros(self.dim)) == -math.inf

    def intersect(self, other: HPolytope) -> HPolytope:
        """The intersection: both sets of inequalities stacked."""
        if not isinstance(other, HPolytope):
            raise TypeError(f"`other` must be an HPolytope; got {type(other).__name__}.")
        _same_dim("HPolytope.intersect", self, other)
        return HPolytope._trusted(np.concatenate([self.H, other.H]), np.concatenate([self.h, other.h]))

    def bounding_box(self) -> Box | None:
        """The smallest box holding the polytope (``2 n`` LPs); None when it is empty.

        Raises
        ------
        ValidationError
            When the polyhedron is unbounded.
        """
        eye = np.eye(self.dim)
        up = _support(self, eye)
        if np.any(up == -math.inf):
            return None
        lo = -_support(self, -eye)
        if np.any(np.isinf(up)) or np.any(np.isinf(lo)):
            axis = int(np.flatnonzero(np.isinf(up) | np.isinf(lo))[0])
            raise ValidationError(f"the polyhedron is unbounded along coordinate {axis}; it has no bounding box.")
        return Box._trusted(np.minimum(lo, up), np.maximum(lo, up))

    def chebyshev_center(self) -> tuple[FloatArray, float]:
        r"""The center and radius of the largest inscribed Euclidean ball.

        Solves :math:`\max r` s.t. :math:`H_i x + r \lVert H_i \rVert_2 \le h_i`, ``r >= 0``.

        Raises
        ------
        ValidationError
            When the polyhedron is empty or the radius is unbounded.
        """
        from scipy.optimize import linprog

        n = self.dim
        norms = np.linalg.norm(self.H, axis=1)
        cost = np.zeros(n + 1)
        cost[-1] = -1.0
        res = linprog(
            cost,
            A_ub=np.concatenate([self.H, norms[:, None]], axis=1),
            b_ub=self.h,
            bounds=[(None, None)] * n + [(0.0, None)],
            method="highs",
        )
        if res.status == 2:
            raise ValidationError("the polyhedron is empty; it has no Chebyshev center.")
        if res.status == 3:
            raise ValidationError("the polyhedron holds balls of every radius; its Chebyshev center is undefined.")
        if res.status != 0:
            raise SolverError(f"HiGHS failed on the Chebyshev-center LP: {res.message!r}.")
        return readonly(np.asarray(res.x[:n], dtype=np.float64)), float(res.x[-1])

    def pontryagin_difference(self, other: Box | Zonotope | HPolytope) -> HPolytope | None:
        r"""The Pontryagin difference :math:`P \ominus S = \{x : x + S \subseteq P\}`.

        Exact for a polyhedron ``P``: :math:`\{x : H_i x \le h_i - h_S(H_i)\}`, one support
        function of ``S`` per row. Returns None when the difference is empty.
        """
        result = pontryagin_difference(self, other)
        assert result is None or isinstance(result, HPolytope)
        return result


# ====================================================================== Pontryagin difference
def shrunk_box(lower: FloatArray, upper: FloatArray, up: FloatArray, down: FloatArray) -> Box | None:
    r"""``Box(lower, upper) ⊖ S`` from the supports of ``S``: ``up`` = :math:`h_S(e_i)`, ``down`` = :math:`h_S(-e_i)`.

    The box case of :func:`pontryagin_difference` for callers that already have the
    supports (no validation): None when a support is infinite or the bounds cross by more
    than ``1e-12`` times the scale of the box; bounds crossing by less meet at their midpoint.
    """
    hi = upper - up
    lo = lower + down
    if not (np.all(np.isfinite(hi)) and np.all(np.isfinite(lo))):
        return None  # S unbounded (or empty) along some axis
    cross = lo - hi
    if not np.any(cross > 0):  # the usual case: nothing crosses
        return Box._trusted(lo, hi)
    scale = 1.0 + np.maximum(np.abs(lower), np.abs(upper))
    if np.any(cross > tol.ROUNDING * scale):
        return None
    mid = np.where(cross > 0, (lo + hi) / 2.0, 0.0)
    return Box._trusted(np.where(cross > 0, mid, lo), np.where(cross > 0, mid, hi))


def pontryagin_difference(A: Box | HPolytope, B: Box | Zonotope | HPolytope) -> Box | HPolytope | None:
    r"""The Pontryagin difference :math:`A \ominus B = \{x : x + b \in A \;\forall b \in B\}`.

    Parameters
    ----------
    A : Box or HPolytope
        The set to shrink (a single box, not a batch).
    B : Box, Zonotope or HPolytope
        The set to shrink by; it need not contain the origin.

    Returns
    -------
    Box, HPolytope or None
        The same kind as ``A``: a Box :math:`[l_i + h_B(-e_i),\ u_i - h_B(e_i)]`, or the
        HPolytope :math:`\{x : H_i x \le h_i - h_B(H_i)\}`. Both are exact. **None when the
        difference is empty** (for an HPolytope, decided by an LP). A box whose bounds
        cross by no more than ``1e-12`` times the scale of the data is taken to be the
        degenerate box at their midpoint, so that ``A ⊖ A`` is the point it should be
        despite rounding.
    """
    if isinstance(B, Box):
        _single_box("B", B)
    if not isinstance(B, (Box, Zonotope, HPolytope)):
        raise TypeError(f"`B` must be a Box, Zonotope or HPolytope; got {type(B).__name__}.")
    if isinstance(A, Box):
        a = _single_box("A", A)
        _same_dim("pontryagin_difference", a, B)
        eye = np.eye(a.dim)
        return shrunk_box(a.lower, a.upper, _support(B, eye), _support(B, -eye))
    if isinstance(A, HPolytope):
        _same_dim("pontryagin_difference", A, B)
        shrink = _support(B, A.H) if A.n_constraints else np.zeros(0)
        if not np.all(np.isfinite(shrink)):
            return None
        out = HPolytope._trusted(A.H, A.h - shrink)
        return None if out.is_empty() else out
    raise TypeError(f"`A` must be a Box or an HPolytope; got {type(A).__name__}.")
