"""Relaxed, sound bounds: IBP, CROWN, the paper's recursion and unrolled CROWN.

Every method shares one calling convention: ``method(net, box)``.
"""

from milpreach.bounds.crown import crown
from milpreach.bounds.ibp import ibp
from milpreach.bounds.linear import LinearBounds

__all__ = ["LinearBounds", "crown", "ibp"]
