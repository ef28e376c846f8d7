"""Sets used as inputs, bounds and constraints: boxes, zonotopes and H-polytopes.

All are frozen values over read-only float64 arrays; operations return new sets.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from milpreach._validation import FloatArray, as_float_array, check_finite, readonly
from milpreach.errors import ShapeError, ValidationError

__all__ = ["Box"]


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
                f"lower = {lo[idx]!r} > upper = {hi[idx]!r}."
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
            raise ValidationError(f"`radius` must be >= 0; got {r.min()!r}.")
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
        return cls._trusted(
            np.concatenate([b.lower for b in boxes]), np.concatenate([b.upper for b in boxes])
        )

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
