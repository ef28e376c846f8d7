"""The array operations of :mod:`milpreach.bounds.ops` on CasADi expressions (SX, MX or DM).

Passed as ``ops`` to the bound formulas of ``bounds/`` so that they build, from their one
source, the expressions IPOPT differentiates. Matrices are 2-D, vectors columns ``(n, 1)``;
numpy constants (the network's arrays) are accepted wherever an expression is.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import casadi as ca
import numpy as np

from milpreach.bounds.ops import ArrayOps
from milpreach.core.validation import FloatArray

__all__ = ["CASADI", "CasadiOps"]


def dm(a: Any) -> Any:
    """A numpy array as a ``casadi.DM`` (vectors as columns); CasADi values unchanged."""
    if isinstance(a, np.ndarray):
        return ca.DM(np.ascontiguousarray(a, dtype=np.float64))
    return a


class CasadiOps(ArrayOps):
    """:class:`~milpreach.bounds.ops.ArrayOps` on CasADi expressions.

    A choice by a symbolic condition is an ``if_else``: one expression graph serves every
    stability pattern, and its derivative is that of the branch in force.
    """

    @staticmethod
    def asarray(a: FloatArray) -> Any:
        return dm(a)

    @staticmethod
    def where(cond: Any, a: Any, b: Any) -> Any:
        return ca.if_else(dm(cond), a, b)

    @staticmethod
    def logical_and(a: Any, b: Any) -> Any:
        return ca.logic_and(a, b)

    @staticmethod
    def pos(a: Any) -> Any:
        return ca.fmax(dm(a), 0.0)

    @staticmethod
    def neg(a: Any) -> Any:
        return ca.fmin(dm(a), 0.0)

    @staticmethod
    def abs(a: Any) -> Any:
        return ca.fabs(dm(a))

    @staticmethod
    def scale_cols(M: Any, v: Any) -> Any:
        return ca.mtimes(dm(M), ca.diag(v))

    @staticmethod
    def rowdot(M: Any, v: Any) -> Any:
        return ca.mtimes(dm(M), v)

    @staticmethod
    def mul_const(M: Any, W: FloatArray) -> Any:
        return ca.mtimes(dm(M), dm(W))

    @staticmethod
    def dot_const(M: Any, w: FloatArray) -> Any:
        return ca.mtimes(dm(M), dm(w))

    @staticmethod
    def matmul(M: Any, S: Any) -> Any:
        return ca.mtimes(dm(M), dm(S))

    @staticmethod
    def hcat(parts: Sequence[Any]) -> Any:
        return ca.horzcat(*[dm(p) for p in parts])

    @staticmethod
    def vcat(parts: Sequence[Any]) -> Any:
        return ca.vertcat(*[dm(p) for p in parts])

    @staticmethod
    def cols(M: Any, start: int, stop: int | None = None) -> Any:
        return dm(M)[:, start:stop]

    @staticmethod
    def rows(M: Any, start: int, stop: int | None = None) -> Any:
        return dm(M)[start:stop, :]


#: The CasADi operations (``ops=CASADI`` in the formulas of ``bounds/``).
CASADI = CasadiOps()
