"""The array operations the bound formulas are written against, and their numpy implementation.

CROWN's relaxation and backward step (:mod:`milpreach.bounds.crown`) and the substitution
of Theorem 1 (:mod:`milpreach.bounds.recursion`) take an ``ops`` argument, so one source of
each formula serves numpy (batched, below) and CasADi (``control/ipopt/casadi_ops.py``).

Conventions of :class:`NumpyOps`: a coefficient matrix is ``(batch, rows, cols)`` (or
``(rows, cols)`` for one the same for every box, or with more leading axes), a vector
``(batch, n)``. Comparisons (``<``, ``>``), ``+``, ``-``, ``*`` and ``/`` are the arrays'
own operators, elementwise.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from milpreach.core.validation import FloatArray

__all__ = ["NUMPY", "ArrayOps", "NumpyOps"]


class ArrayOps:
    """The operations a bound formula may use beyond the arithmetic operators.

    ``M`` is a coefficient matrix (rows of linear bounds), ``v`` a vector, ``W`` a constant
    numpy matrix and ``w`` a constant numpy vector. An implementation accepts numpy arrays
    wherever it accepts its own values (constants of the network).
    """

    def __repr__(self) -> str:
        return f"{type(self).__name__}()"

    def asarray(self, a: FloatArray) -> Any:
        """A numpy constant as this implementation's value."""
        raise NotImplementedError

    def where(self, cond: Any, a: Any, b: Any) -> Any:
        """``a`` where ``cond`` holds, else ``b``, elementwise (``a``, ``b`` may be floats)."""
        raise NotImplementedError

    def logical_and(self, a: Any, b: Any) -> Any:
        """Elementwise ``a and b`` of two conditions."""
        raise NotImplementedError

    def pos(self, a: Any) -> Any:
        """``max(a, 0)``, elementwise."""
        raise NotImplementedError

    def neg(self, a: Any) -> Any:
        """``min(a, 0)``, elementwise."""
        raise NotImplementedError

    def abs(self, a: Any) -> Any:
        """``|a|``, elementwise."""
        raise NotImplementedError

    def scale_cols(self, M: Any, v: Any) -> Any:
        r"""``M diag(v)``: column ``k`` of ``M`` times ``v_k``."""
        raise NotImplementedError

    def rowdot(self, M: Any, v: Any) -> Any:
        """``M v``, a vector with one entry per row of ``M``."""
        raise NotImplementedError

    def pick_slopes(self, M: Any, pos: Any, lower: Any, upper: Any) -> Any:
        r"""``M diag(lower) + M^+ diag(upper - lower)`` with ``pos = M^+``: each entry times the slope its sign picks.

        ``pos`` is consumed: an implementation may overwrite it.
        """
        return self.scale_cols(M, lower) + self.scale_cols(pos, upper - lower)

    def mul_const(self, M: Any, W: FloatArray) -> Any:
        """``M W`` for a constant matrix ``W``."""
        raise NotImplementedError

    def dot_const(self, M: Any, w: FloatArray) -> Any:
        """``M w`` for a constant vector ``w``."""
        raise NotImplementedError

    def matmul(self, M: Any, S: Any) -> Any:
        """``M S`` of two coefficient matrices."""
        raise NotImplementedError

    def hcat(self, parts: Sequence[Any]) -> Any:
        """Matrices side by side (columns appended)."""
        raise NotImplementedError

    def vcat(self, parts: Sequence[Any]) -> Any:
        """Matrices stacked (rows appended)."""
        raise NotImplementedError

    def cols(self, M: Any, start: int, stop: int | None = None) -> Any:
        """Columns ``start:stop`` of ``M``."""
        raise NotImplementedError

    def rows(self, M: Any, start: int, stop: int | None = None) -> Any:
        """Rows ``start:stop`` of ``M``."""
        raise NotImplementedError


class NumpyOps(ArrayOps):
    """:class:`ArrayOps` on batched numpy arrays (the leading axes are the batch)."""

    @staticmethod
    def asarray(a: FloatArray) -> Any:
        return a

    @staticmethod
    def where(cond: Any, a: Any, b: Any) -> Any:
        return np.where(cond, a, b)

    @staticmethod
    def logical_and(a: Any, b: Any) -> Any:
        return np.logical_and(a, b)

    @staticmethod
    def abs(a: Any) -> Any:
        return np.abs(a)

    @staticmethod
    def pos(a: Any) -> Any:
        return np.maximum(a, 0.0)

    @staticmethod
    def neg(a: Any) -> Any:
        return np.minimum(a, 0.0)

    @staticmethod
    def scale_cols(M: Any, v: Any) -> Any:
        return M * v[..., None, :]

    @staticmethod
    def pick_slopes(M: Any, pos: Any, lower: Any, upper: Any) -> Any:
        # two (batch, m, n) temporaries instead of four (pos scaled in place): these
        # products are memory-bound, and the largest arrays of a batched CROWN pass
        d = (upper - lower)[..., None, :]
        scaled = np.multiply(pos, d, out=pos) if pos.ndim >= d.ndim else pos * d
        out = M * lower[..., None, :]
        out += scaled
        return out

    @staticmethod
    def rowdot(M: Any, v: Any) -> Any:
        if M.ndim == 2:  # the same rows for every box
            return v @ M.T
        # a batched matrix-vector product (faster than the equivalent einsum)
        return (M @ v[..., None])[..., 0]

    @staticmethod
    def mul_const(M: Any, W: FloatArray) -> Any:
        # one product over the flattened batch (a single GEMM, not one per box)
        return (M.reshape(-1, M.shape[-1]) @ W).reshape(*M.shape[:-1], W.shape[1])

    @staticmethod
    def dot_const(M: Any, w: FloatArray) -> Any:
        return (M.reshape(-1, M.shape[-1]) @ w).reshape(M.shape[:-1])

    @staticmethod
    def matmul(M: Any, S: Any) -> Any:
        return M @ S

    @staticmethod
    def hcat(parts: Sequence[Any]) -> Any:
        return np.concatenate(parts, axis=-1)

    @staticmethod
    def vcat(parts: Sequence[Any]) -> Any:
        return np.concatenate(parts, axis=-2)

    @staticmethod
    def cols(M: Any, start: int, stop: int | None = None) -> Any:
        return M[..., start:stop]

    @staticmethod
    def rows(M: Any, start: int, stop: int | None = None) -> Any:
        return M[..., start:stop, :]


#: The numpy operations, the default ``ops`` of every bound formula.
NUMPY = NumpyOps()
