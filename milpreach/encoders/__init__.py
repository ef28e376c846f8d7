"""Exact encodings: the backend-neutral MILP model and the big-M encoding of an unrolled NNDM.

``encode(dyn, horizon, x0, controls)`` lowers the graph IR to a :class:`MILPModel` with an
:class:`EncodingMap` back to (step, layer, neuron, role); ``condense(...)`` gives the same
MILP with its equalities and stable neurons substituted (what exact reach solves);
``encode_network(net, box)`` encodes a plain network the same way.
"""

from milpreach.encoders.bigm import DEFAULT_BIG_M_LIMIT
from milpreach.encoders.condensed import CondensedEncoding, condense
from milpreach.encoders.encoding import (
    BOUND_METHODS,
    ROLES,
    ColumnInfo,
    Encoding,
    EncodingMap,
    EncodingStats,
    encode,
)
from milpreach.encoders.network import NetworkEncoding, encode_network
from milpreach.milp.model import MILPModel

__all__ = [
    "BOUND_METHODS",
    "DEFAULT_BIG_M_LIMIT",
    "ROLES",
    "ColumnInfo",
    "CondensedEncoding",
    "Encoding",
    "EncodingMap",
    "EncodingStats",
    "MILPModel",
    "NetworkEncoding",
    "condense",
    "encode",
    "encode_network",
]
