"""Linear bounds ``A_lo z + b_lo <= g(z) <= A_up z + b_up`` over a box domain.

The common result type of CROWN, the paper's recursion and the unrolled bounds.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from milpreach.core.sets import Box
from milpreach.core.validation import FloatArray, readonly

__all__ = ["LinearBounds", "concretize"]


def concretize(A: FloatArray, b: FloatArray, center: FloatArray, radius: FloatArray, upper: bool) -> FloatArray:
    """Max (``upper``) or min of ``A z + b`` over the box ``center ± radius``.

    ``A`` has shape ``(..., m, n)``; ``center``/``radius`` ``(..., n)``; returns ``(..., m)``.
    """
    mid = np.einsum("...mn,...n->...m", A, center) + b
    spread = np.einsum("...mn,...n->...m", np.abs(A), radius)
    return mid + spread if upper else mid - spread


@dataclass(frozen=True, eq=False)
class LinearBounds:
    r"""Sound linear bounds of a function ``g`` on a box ``domain``.

    .. math:: A_{lo} z + b_{lo} \le g(z) \le A_{up} z + b_{up} \quad \forall z \in \text{domain}

    Attributes
    ----------
    lower_A, upper_A : ndarray, shape ``(m, n)`` or ``(batch, m, n)``
    lower_b, upper_b : ndarray, shape ``(m,)`` or ``(batch, m)``
    domain : Box
        The input box (``n`` coordinates) on which the bounds hold.
    """

    lower_A: FloatArray
    lower_b: FloatArray
    upper_A: FloatArray
    upper_b: FloatArray
    domain: Box

    def __post_init__(self) -> None:
        for name in ("lower_A", "lower_b", "upper_A", "upper_b"):
            object.__setattr__(self, name, readonly(np.asarray(getattr(self, name), dtype=np.float64)))

    @classmethod
    def _trusted(
        cls, lower_A: FloatArray, lower_b: FloatArray, upper_A: FloatArray, upper_b: FloatArray, domain: Box
    ) -> LinearBounds:
        """Build from float64 arrays the caller made and no one else holds (inner code: the
        recursion builds two a step); they are made read-only, not copied."""
        obj = object.__new__(cls)
        for name, value in zip(
            ("lower_A", "lower_b", "upper_A", "upper_b"), (lower_A, lower_b, upper_A, upper_b), strict=True
        ):
            value.flags.writeable = False
            object.__setattr__(obj, name, value)
        object.__setattr__(obj, "domain", domain)
        return obj

    @property
    def n_out(self) -> int:
        """Number of bounded outputs ``m``."""
        return int(self.lower_A.shape[-2])

    @property
    def n_in(self) -> int:
        """Number of domain coordinates ``n``."""
        return int(self.lower_A.shape[-1])

    @property
    def is_batch(self) -> bool:
        """True when the bounds hold a batch of domains."""
        return self.lower_A.ndim == 3

    def box(self) -> Box:
        r"""Concretize over the domain: :math:`A c \pm |A| r + b` (interval arithmetic, Corollary 1)."""
        c, r = self.domain.center, self.domain.radius
        lo = concretize(self.lower_A, self.lower_b, c, r, upper=False)
        hi = concretize(self.upper_A, self.upper_b, c, r, upper=True)
        # Rounding can leave lo a hair above hi for (near-)exact bounds; keep the box valid.
        return Box._trusted(np.minimum(lo, hi), np.maximum(lo, hi))

    def evaluate(self, z: ArrayLike) -> tuple[FloatArray, FloatArray]:
        """The lower and upper linear functions at points ``z`` of shape ``(n,)`` or ``(k, n)``.

        Single (not batched) bounds only.
        """
        Z = np.asarray(z, dtype=np.float64)
        return Z @ self.lower_A.T + self.lower_b, Z @ self.upper_A.T + self.upper_b

    def __getitem__(self, index: int) -> LinearBounds:
        """Bounds ``index`` of a batch."""
        return LinearBounds(
            self.lower_A[index], self.lower_b[index], self.upper_A[index], self.upper_b[index], self.domain[index]
        )
