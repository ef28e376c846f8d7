"""CROWN: backward linear bound propagation through a ReLU network.

Zhang, Weng, Chen, Hsieh, Daniel, "Efficient Neural Network Robustness Certification with
General Activation Functions", NeurIPS 2018 (``method="CROWN"`` in auto_LiRPA).
"""

from __future__ import annotations

import numpy as np

from milpreach._validation import FloatArray
from milpreach.bounds._checks import check_domain
from milpreach.bounds.linear import LinearBounds
from milpreach.network import ReLUNetwork
from milpreach.sets import Box

__all__ = ["Relaxation", "crown", "crown_preactivations", "relu_relaxation"]

# Per hidden layer: (upper slope, upper intercept, lower slope), each (batch, n_i).
Relaxation = tuple[FloatArray, FloatArray, FloatArray]


def relu_relaxation(lo: FloatArray, hi: FloatArray) -> Relaxation:
    r"""The CROWN linear relaxation of ``relu`` on ``[lo, hi]``, entrywise.

    Unstable neurons (:math:`l < 0 < u`): upper line :math:`\frac{u}{u-l}(h - l)`, lower
    line :math:`\alpha h` with the adaptive slope :math:`\alpha = 1` if :math:`u > -l`,
    else 0. Active neurons (:math:`l \ge 0`) are the identity, inactive
    (:math:`u \le 0`) zero.
    """
    unstable = (lo < 0.0) & (hi > 0.0)
    active = (lo >= 0.0).astype(np.float64)
    denom = np.where(unstable, hi - lo, 1.0)
    su = np.where(unstable, hi / denom, active)
    tu = np.where(unstable, -hi * lo / denom, 0.0)
    sl = np.where(unstable, (hi > -lo).astype(np.float64), active)
    return su, tu, sl


def _backward(
    net: ReLUNetwork, j: int, relax: list[Relaxation], batch: int
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """Linear bounds of affine layer ``j``'s output in the network input.

    ``relax[i]`` is the relaxation of hidden layer ``i`` (< j). Returns
    ``(A_lo, b_lo, A_up, b_up)`` of shapes ``(batch, m, n_in)`` and ``(batch, m)``.
    """
    W = net.weights[j]
    A_up = np.broadcast_to(W, (batch, *W.shape))
    A_lo = A_up
    b_up = np.broadcast_to(net.biases[j], (batch, W.shape[0])).copy()
    b_lo = b_up.copy()
    for i in range(j - 1, -1, -1):
        su, tu, sl = relax[i]
        su3, sl3 = su[:, None, :], sl[:, None, :]
        pos_u, neg_u = np.maximum(A_up, 0.0), np.minimum(A_up, 0.0)
        pos_l, neg_l = np.maximum(A_lo, 0.0), np.minimum(A_lo, 0.0)
        # upper bound: positive coefficients take the upper line, negative the lower line
        b_up += np.matmul(pos_u, tu[:, :, None])[:, :, 0]
        b_lo += np.matmul(neg_l, tu[:, :, None])[:, :, 0]
        lam_up = pos_u * su3 + neg_u * sl3
        lam_lo = pos_l * sl3 + neg_l * su3
        Wi, bi = net.weights[i], net.biases[i]
        b_up += lam_up @ bi
        b_lo += lam_lo @ bi
        A_up = lam_up @ Wi
        A_lo = lam_lo @ Wi
    return np.array(A_lo), b_lo, np.array(A_up), b_up


def _concretize(A: FloatArray, b: FloatArray, c: FloatArray, r: FloatArray, upper: bool) -> FloatArray:
    mid = np.matmul(A, c[:, :, None])[:, :, 0] + b
    spread = np.matmul(np.abs(A), r[:, :, None])[:, :, 0]
    return mid + spread if upper else mid - spread


def crown_preactivations(
    net: ReLUNetwork, lower: FloatArray, upper: FloatArray
) -> tuple[list[tuple[FloatArray, FloatArray]], list[Relaxation], tuple[FloatArray, ...]]:
    """CROWN on batched, trusted input ``(batch, n_in)`` arrays.

    Returns the pre-activation bounds ``[(lo_i, hi_i)]`` of every hidden layer (each from
    CROWN on the prefix network), their relaxations, and the output bounds
    ``(A_lo, b_lo, A_up, b_up)``.
    """
    batch = lower.shape[0]
    c = (lower + upper) / 2.0
    r = (upper - lower) / 2.0
    pre: list[tuple[FloatArray, FloatArray]] = []
    relax: list[Relaxation] = []
    W0, b0 = net.weights[0], net.biases[0]
    for j in range(net.n_layers - 1):
        if j == 0:  # the first layer is affine in the input: interval arithmetic is exact
            mid = c @ W0.T + b0
            rad = r @ np.abs(W0).T
            lo, hi = mid - rad, mid + rad
        else:
            A_lo, b_lo, A_up, b_up = _backward(net, j, relax, batch)
            lo = _concretize(A_lo, b_lo, c, r, upper=False)
            hi = _concretize(A_up, b_up, c, r, upper=True)
        pre.append((lo, hi))
        relax.append(relu_relaxation(lo, hi))
    out = _backward(net, net.n_layers - 1, relax, batch)
    return pre, relax, out


def crown(net: ReLUNetwork, box: Box) -> LinearBounds:
    r"""CROWN linear bounds of ``net`` over ``box``.

    Intermediate (pre-activation) bounds of every ReLU layer come from CROWN on the
    prefix network; unstable neurons use the upper line :math:`\frac{u}{u-l}(h-l)` and
    the adaptive lower line (slope 1 if :math:`u > -l`, else 0); the side of each
    neuron's relaxation is chosen by the sign of the back-propagated coefficient.

    Parameters
    ----------
    net : ReLUNetwork
    box : Box
        Input box ``(n_in,)``, or a batch ``(batch, n_in)`` bounded in one vectorized call.

    Returns
    -------
    LinearBounds
        ``A_lo z + b_lo <= net(z) <= A_up z + b_up`` for all ``z`` in ``box``; shapes
        ``(n_out, n_in)``/``(n_out,)``, with a leading batch axis for a batch.

    Notes
    -----
    ``.box()`` of the result concretizes as :math:`A c \pm |A| r + b`.
    """
    check_domain(net, box)
    lo, hi = box.lower, box.upper
    single = lo.ndim == 1
    if single:
        lo, hi = lo[None, :], hi[None, :]
    _, _, (A_lo, b_lo, A_up, b_up) = crown_preactivations(net, lo, hi)
    if single:
        A_lo, b_lo, A_up, b_up = A_lo[0], b_lo[0], A_up[0], b_up[0]
    return LinearBounds(A_lo, b_lo, A_up, b_up, box)
