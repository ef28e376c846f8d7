"""Validation shared by the bound methods."""

from __future__ import annotations

from typing import Any

from milpreach.core.errors import ShapeError
from milpreach.core.network import ReLUNetwork
from milpreach.core.sets import Box


def check_domain(net: Any, box: Any, name: str = "box") -> None:
    """``net`` is a ReLUNetwork and ``box`` a Box of its input dimension."""
    if not isinstance(net, ReLUNetwork):
        raise TypeError(f"`net` must be a ReLUNetwork; got {type(net).__name__}.")
    if not isinstance(box, Box):
        raise TypeError(f"`{name}` must be a milpreach Box; got {type(box).__name__}.")
    if box.dim != net.n_in:
        raise ShapeError(f"`{name}` has dimension {box.dim}; expected {net.n_in} to match the network's inputs.")
