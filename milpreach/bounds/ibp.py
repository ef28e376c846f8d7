"""Interval bound propagation (IBP): interval arithmetic through every layer.

Gowal et al., "On the Effectiveness of Interval Bound Propagation", 2018.
"""

from __future__ import annotations

import numpy as np

from milpreach.bounds._checks import check_domain
from milpreach.core.network import ReLUNetwork
from milpreach.core.sets import Box
from milpreach.core.validation import FloatArray

__all__ = ["ibp", "ibp_preactivations"]


def ibp_preactivations(
    net: ReLUNetwork, lower: FloatArray, upper: FloatArray
) -> tuple[list[tuple[FloatArray, FloatArray]], tuple[FloatArray, FloatArray]]:
    """Interval bounds of every hidden pre-activation and of the output (trusted input)."""
    c = (lower + upper) / 2.0
    r = (upper - lower) / 2.0
    pre: list[tuple[FloatArray, FloatArray]] = []
    last = net.n_layers - 1
    for i, (W, b) in enumerate(zip(net.weights, net.biases, strict=True)):
        mid = c @ W.T + b
        rad = r @ np.abs(W).T
        lo, hi = mid - rad, mid + rad
        if i == last:
            return pre, (lo, hi)
        pre.append((lo, hi))
        lo, hi = np.maximum(lo, 0.0), np.maximum(hi, 0.0)
        c, r = (lo + hi) / 2.0, (hi - lo) / 2.0
    raise AssertionError("unreachable")  # pragma: no cover


def ibp(net: ReLUNetwork, box: Box) -> Box:
    """Interval bounds of ``net`` over ``box``.

    Parameters
    ----------
    net : ReLUNetwork
    box : Box
        Input box, ``(n_in,)`` or a batch ``(batch, n_in)``.

    Returns
    -------
    Box
        Output bounds, ``(n_out,)`` or ``(batch, n_out)``.
    """
    check_domain(net, box)
    _, (lo, hi) = ibp_preactivations(net, box.lower, box.upper)
    return Box._trusted(lo, hi)
