r"""The big-M formulation of :math:`z = \max(\hat z, 0)` given pre-activation bounds.

One function classifies neurons (active, inactive, unstable) and checks the big-M
constants; another writes the four rows of each unstable neuron.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from milpreach.core.errors import BigMError
from milpreach.core.validation import FloatArray

__all__ = ["DEFAULT_BIG_M_LIMIT", "NeuronSplit", "bigm_rows", "split_neurons"]

#: Largest big-M constant accepted by default. Beyond it the LP relaxation is so weak and
#: so badly scaled that solver tolerances (1e-6) stop meaning anything.
DEFAULT_BIG_M_LIMIT = 1e6


@dataclass(frozen=True)
class NeuronSplit:
    """Neurons of one layer by the sign of their pre-activation bounds.

    Attributes
    ----------
    active : ndarray of int
        :math:`l \\ge 0`: the ReLU is the identity, :math:`z = \\hat z`.
    inactive : ndarray of int
        :math:`u \\le 0`: the ReLU is zero, :math:`z = 0`.
    unstable : ndarray of int
        :math:`l < 0 < u`: one binary each.
    """

    active: NDArray[np.intp]
    inactive: NDArray[np.intp]
    unstable: NDArray[np.intp]


def split_neurons(
    lower: FloatArray,
    upper: FloatArray,
    *,
    limit: float = DEFAULT_BIG_M_LIMIT,
    where: str = "layer 0",
) -> NeuronSplit:
    """Classify the neurons of one layer and check every big-M constant.

    Parameters
    ----------
    lower, upper : ndarray, shape ``(n,)``
        Pre-activation bounds :math:`l \\le \\hat z \\le u`.
    limit : float
        Largest allowed :math:`\\max(|l|, u)` of an unstable neuron.
    where : str
        How to name the layer in messages (``"step 0, layer 2"``).

    Raises
    ------
    BigMError
        For a non-finite bound, ``lower > upper``, or a constant above ``limit``; the
        message names the neuron, its bounds and a fix.
    """
    lo = np.asarray(lower, dtype=np.float64)
    hi = np.asarray(upper, dtype=np.float64)
    bad = ~(np.isfinite(lo) & np.isfinite(hi))
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise BigMError(
            f"big-M encoding of {where}, neuron {i} needs finite pre-activation bounds; "
            f"got [{lo[i]:.6g}, {hi[i]:.6g}]. Pass a bounded `x0`/`controls` box or compute bounds first."
        )
    crossed = lo > hi
    if crossed.any():
        i = int(np.flatnonzero(crossed)[0])
        raise BigMError(
            f"big-M encoding of {where}, neuron {i} got pre-activation bounds [{lo[i]:.6g}, {hi[i]:.6g}] with "
            "lower > upper; the bounds are inconsistent (are they from the same `x0`/`controls`?)."
        )
    unstable = (lo < 0.0) & (hi > 0.0)
    big = unstable & (np.maximum(-lo, hi) > limit)
    if big.any():
        i = int(np.flatnonzero(big)[0])
        raise BigMError(
            f"big-M encoding of {where}, neuron {i} needs a big-M constant of {max(-lo[i], hi[i]):.6g}, above "
            f"`big_m_limit` = {limit:.6g} (pre-activation bounds [{lo[i]:.6g}, {hi[i]:.6g}]). "
            'Shrink the `x0`/`controls` boxes, use tighter bounds (bounds="crown" or "obbt"), '
            "or raise `big_m_limit`."
        )
    return NeuronSplit(
        active=np.flatnonzero(lo >= 0.0),
        inactive=np.flatnonzero(hi <= 0.0),
        unstable=np.flatnonzero(unstable),
    )


def bigm_rows(
    pre: NDArray[np.intp],
    post: NDArray[np.intp],
    delta: NDArray[np.intp],
    lower: FloatArray,
    upper: FloatArray,
) -> tuple[NDArray[np.intp], NDArray[np.intp], FloatArray, FloatArray, FloatArray]:
    r"""The rows of the big-M ReLU for unstable neurons, as COO triplets.

    For each unstable neuron with pre-activation column :math:`\hat z`, output column
    :math:`z` (bounds :math:`[0, u]`) and binary column :math:`\delta`:

    .. math::
        z - \hat z \ge 0, \qquad
        z - u\,\delta \le 0, \qquad
        z - \hat z - l\,\delta \le -l

    i.e. :math:`z \ge \hat z`, :math:`z \le u \delta` and
    :math:`z \le \hat z - l (1 - \delta)`; with :math:`z \ge 0` (a column bound),
    :math:`\delta = 1` forces :math:`z = \hat z \ge 0` and :math:`\delta = 0` forces
    :math:`z = 0 \ge \hat z`.

    Parameters
    ----------
    pre, post, delta : ndarray of int, shape ``(k,)``
        Column indices, one per unstable neuron.
    lower, upper : ndarray, shape ``(k,)``
        Their pre-activation bounds (:math:`l < 0 < u`).

    Returns
    -------
    rows, cols, vals : ndarray
        COO entries with row indices local to this block (``0 .. 3k - 1``, three rows
        per neuron, in the order above).
    row_lower, row_upper : ndarray, shape ``(3k,)``

    References
    ----------
    Tjeng, Xiao, Tedrake, "Evaluating Robustness of Neural Networks with Mixed Integer
    Programming", ICLR 2019 (eq. 6); OMLT's ``ReluBigMFormulation`` (Ceccon et al., "OMLT:
    Optimization & Machine Learning Toolkit", JMLR 23, 2022).
    """
    k = pre.size
    base = 3 * np.arange(k)
    r0, r1, r2 = base, base + 1, base + 2
    rows = np.concatenate([r0, r0, r1, r1, r2, r2, r2])
    cols = np.concatenate([post, pre, post, delta, post, pre, delta])
    ones = np.ones(k)
    vals = np.concatenate([ones, -ones, ones, -upper, ones, -ones, -lower])
    row_lower = np.empty(3 * k)
    row_upper = np.empty(3 * k)
    row_lower[r0], row_upper[r0] = 0.0, np.inf
    row_lower[r1], row_upper[r1] = -np.inf, 0.0
    row_lower[r2], row_upper[r2] = -np.inf, -lower
    return rows, cols, vals, row_lower, row_upper
