"""Exceptions raised by milpreach.

Each one subclasses the builtin it refines, so ``except ValueError`` still catches a
:class:`ShapeError` and ``except RuntimeError`` a :class:`SolverError`.
"""

from __future__ import annotations

__all__ = [
    "BigMError",
    "InfeasibleError",
    "MilpreachError",
    "MissingDependencyError",
    "ShapeError",
    "SolverError",
    "UnsupportedLayerError",
    "UnsupportedSpecError",
    "ValidationError",
]


class MilpreachError(Exception):
    """Base class of every exception raised on purpose by milpreach."""


class ValidationError(MilpreachError, ValueError):
    """An argument has the right type and shape but a value that is not allowed."""


class ShapeError(MilpreachError, ValueError):
    """An array has the wrong number of dimensions or the wrong shape."""


class UnsupportedLayerError(MilpreachError, NotImplementedError):
    """A layer or ONNX operator that :class:`~milpreach.ReLUNetwork` cannot represent."""


class UnsupportedSpecError(MilpreachError, NotImplementedError):
    """A VNN-LIB construct outside the subset :func:`~milpreach.analysis.vnnlib.parse_vnnlib` reads."""


class BigMError(MilpreachError, ValueError):
    """A big-M constant would be infinite, NaN or above the configured limit."""


class SolverError(MilpreachError, RuntimeError):
    """A solver failed, or returned a status that does not support the requested answer."""


class InfeasibleError(SolverError):
    """The problem handed to a solver has no feasible point."""


class MissingDependencyError(MilpreachError, ImportError):
    """An optional dependency is not installed; the message names the extra to install."""
