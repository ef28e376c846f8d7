"""Exact encodings: the backend-neutral MILP model and the big-M encoding of an unrolled NNDM.

``encode(dyn, horizon, x0, controls)`` lowers the graph IR to a :class:`MILPModel` with an
:class:`EncodingMap` back to (step, layer, neuron, role).
"""

from milpreach.encoders.bigm import DEFAULT_BIG_M_LIMIT
from milpreach.encoders.encoding import (
    BOUND_METHODS,
    ROLES,
    ColumnInfo,
    Encoding,
    EncodingMap,
    EncodingStats,
    encode,
)
from milpreach.encoders.model import MILPModel

__all__ = [
    "BOUND_METHODS",
    "DEFAULT_BIG_M_LIMIT",
    "ROLES",
    "ColumnInfo",
    "Encoding",
    "EncodingMap",
    "EncodingStats",
    "MILPModel",
    "encode",
]
