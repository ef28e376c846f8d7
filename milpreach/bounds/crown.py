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
    # A lower bound of g is minus an upper bound of -g: stack [W; -W] and run one upper pass.
    W = net.weights[j]
    m = W.shape[0]
    lam = np.broadcast_to(np.concatenate([W, -W]), (batch, 2 * m, W.shape[1]))
    bias = np.broadcast_to(np.concatenate([net.biases[j], -net.biases[j]]), (batch, 2 * m)).copy()
    for i in range(j - 1, -1, -1):
        su, tu, sl = relax[i]
        pos = np.maximum(lam, 0.0)
        # positive coefficients take the upper line, negative ones the lower line
        bias += np.matmul(pos, tu[:, :, None])[:, :, 0]
        lam = lam * sl[:, None, :] + pos * (su - sl)[:, None, :]
        bias += lam @ net.biases[i]
        lam = lam @ net.weights[i]
    lam = np.asarray(lam)
    return -lam[:, m:], -bias[:, m:], lam[:, :m], bias[:, :m]


def _concretize(A: FloatArray, b: FloatArray, c: FloatArray, r: FloatArray, upper: bool) -> FloatArray:
    mid = np.matmul(A, c[:, :, None])[:, :, 0] + b
    spread = np.matmul(np.abs(A), r[:, :, None])[:, :, 0]
    return mid + spread if upper else mid - spread


# Batches are bounded in chunks: (chunk, 2m, n) temporaries that stay in cache are several
# times faster than one pass over the whole batch (measured in benchmarks/).
_CHUNK = 128


def crown_preactivations(
    net: ReLUNetwork, lower: FloatArray, upper: FloatArray, output: bool = True
) -> tuple[list[tuple[FloatArray, FloatArray]], list[Relaxation], tuple[FloatArray, ...]]:
    """CROWN on batched, trusted input ``(batch, n_in)`` arrays.

    Returns the pre-activation bounds ``[(lo_i, hi_i)]`` of every hidden layer (each from
    CROWN on the prefix network), their relaxations, and the output bounds
    ``(A_lo, b_lo, A_up, b_up)`` (empty with ``output=False``: callers that only need the
    pre-activations, like the big-M encoders, skip that last backward pass).
    """
    batch = lower.shape[0]
    if batch > _CHUNK:
        starts = range(0, batch, _CHUNK)
        parts = [crown_preactivations(net, lower[i : i + _CHUNK], upper[i : i + _CHUNK], output) for i in starts]
        n_hidden = net.n_layers - 1
        cat = np.concatenate
        pre_c = [(cat([p[0][h][0] for p in parts]), cat([p[0][h][1] for p in parts])) for h in range(n_hidden)]
        relax_c = [
            (cat([p[1][h][0] for p in parts]), cat([p[1][h][1] for p in parts]), cat([p[1][h][2] for p in parts]))
            for h in range(n_hidden)
        ]
        out_c = tuple(cat([p[2][s] for p in parts]) for s in range(4)) if output else ()
        return pre_c, relax_c, out_c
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
    out = _backward(net, net.n_layers - 1, relax, batch) if output else ()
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
