"""CROWN: backward linear bound propagation through a ReLU network.

Zhang, Weng, Chen, Hsieh, Daniel, "Efficient Neural Network Robustness Certification with
General Activation Functions", NeurIPS 2018 (``method="CROWN"`` in auto_LiRPA).
"""

from __future__ import annotations

import weakref
from collections.abc import Sequence
from typing import Any

import numpy as np

from milpreach.bounds._checks import check_domain
from milpreach.bounds.linear import LinearBounds
from milpreach.bounds.ops import NUMPY, ArrayOps
from milpreach.core.network import ReLUNetwork
from milpreach.core.sets import Box
from milpreach.core.validation import FloatArray

__all__ = [
    "Relaxation",
    "affine_back",
    "backward",
    "concretize",
    "crown",
    "crown_preactivations",
    "relu_back",
    "relu_relaxation",
]

# Per hidden layer: (upper slope, upper intercept, lower slope), each (batch, n_i).
Relaxation = tuple[FloatArray, FloatArray, FloatArray]


def relu_relaxation(lo: Any, hi: Any, ops: ArrayOps = NUMPY) -> Relaxation:
    r"""The CROWN linear relaxation of ``relu`` on ``[lo, hi]``, entrywise.

    Unstable neurons (:math:`l < 0 < u`): upper line :math:`\frac{u}{u-l}(h - l)`, lower
    line :math:`\alpha h` with the adaptive slope :math:`\alpha = 1` if :math:`u > -l`,
    else 0. Active neurons (:math:`l \ge 0`) are the identity, inactive
    (:math:`u \le 0`) zero. ``ops`` (:mod:`milpreach.bounds.ops`) chooses the arrays:
    numpy by default, CasADi expressions for IPOPT (where each case is an ``if_else``).
    """
    unstable = ops.logical_and(lo < 0.0, hi > 0.0)
    active = ops.where(lo >= 0.0, 1.0, 0.0)
    # a safe denominator: the unstable branch is only selected where hi > lo
    denom = ops.where(unstable, hi - lo, 1.0)
    su = ops.where(unstable, hi / denom, active)
    tu = ops.where(unstable, -hi * lo / denom, 0.0)
    sl = ops.where(unstable, ops.where(hi > -lo, 1.0, 0.0), active)
    return su, tu, sl


def relu_back(lam: Any, bias: Any, relax: Relaxation, ops: ArrayOps = NUMPY) -> tuple[Any, Any]:
    r"""Upper-bound rows on a ReLU's output, pushed back onto its input: one CROWN step.

    ``lam h + bias`` bounds a quantity from above for :math:`h = \operatorname{relu}(z)`;
    a positive coefficient takes the upper line (slope ``su``, intercept ``tu``), a
    negative one the lower line (slope ``sl``), so the returned ``(lam', bias')`` bound it
    from above in :math:`z`. Lower bounds travel as upper bounds of their negation.
    """
    su, tu, sl = relax
    pos = ops.pos(lam)
    bias = bias + ops.rowdot(pos, tu)
    # the positive part switches to the upper slope (pos is not read again: the op may reuse it)
    return ops.pick_slopes(lam, pos, sl, su), bias


def affine_back(lam: Any, bias: Any, W: FloatArray, b: FloatArray, ops: ArrayOps = NUMPY) -> tuple[Any, Any]:
    """Rows ``lam y + bias`` with ``y = W z + b``, rewritten in ``z``: ``(lam W, bias + lam b)``."""
    return ops.mul_const(lam, W), bias + ops.dot_const(lam, b)


def backward(
    weights: Sequence[FloatArray],
    biases: Sequence[FloatArray],
    relax: Sequence[Relaxation],
    lam: Any,
    bias: Any,
    top: int,
    ops: ArrayOps = NUMPY,
    *,
    keep_first: bool = False,
) -> tuple[Any, Any]:
    """Upper-bound rows on the output of hidden layer ``top``'s ReLU, pushed back to the network input.

    Through ReLU ``i`` (:func:`relu_back` with ``relax[i]``) and affine layer ``i``
    (:func:`affine_back`) for ``i = top, ..., 0``. With ``keep_first`` the last affine
    layer is left out: the rows are then in the first pre-activation ``W_0 z + b_0``.
    """
    for i in range(top, -1, -1):
        lam, bias = relu_back(lam, bias, relax[i], ops)
        if i > 0 or not keep_first:
            lam, bias = affine_back(lam, bias, weights[i], biases[i], ops)
    return lam, bias


def concretize(A: Any, b: Any, c: Any, r: Any, upper: bool, ops: ArrayOps = NUMPY) -> Any:
    r"""The extreme of ``A z + b`` over the box ``c ± r``: :math:`A c + b \pm |A| r`."""
    mid = ops.rowdot(A, c) + b
    spread = ops.rowdot(ops.abs(A), r)
    return mid + spread if upper else mid - spread


class _Constants:
    """Per-network arrays of the backward pass (the same for every box; built once per network)."""

    __slots__ = ("W", "W0T", "abs_W0T", "b", "bias0", "lam0", "lam0_split")

    def __init__(self, net: ReLUNetwork) -> None:
        self.W = [np.asarray(w) for w in net.weights]
        self.b = [np.asarray(b) for b in net.biases]
        # layer j's pass starts from [W_j; -W_j] (upper bounds of the output and of its
        # negation) with bias [b_j; -b_j]
        self.lam0 = [np.concatenate([w, -w]) for w in self.W]
        # [max(L, 0), min(L, 0)]: the first step back in one product (see _backward)
        self.lam0_split = [np.concatenate([np.maximum(lam, 0.0), np.minimum(lam, 0.0)], axis=1) for lam in self.lam0]
        self.bias0 = [np.concatenate([b, -b]) for b in self.b]
        self.W0T = self.W[0].T
        self.abs_W0T = np.abs(self.W[0]).T


_CONSTANTS: weakref.WeakKeyDictionary[ReLUNetwork, _Constants] = weakref.WeakKeyDictionary()


def _constants(net: ReLUNetwork) -> _Constants:
    # a network's arrays are read-only, so its constants never go stale
    found = _CONSTANTS.get(net)
    if found is None:
        found = _CONSTANTS[net] = _Constants(net)
    return found


def _backward(
    net: _Constants, j: int, relax: list[Relaxation], batch: int
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    r"""Linear bounds ``(A_lo, b_lo, A_up, b_up)`` of affine layer ``j``'s output in the network input.

    ``relax[i]`` is the relaxation of hidden layer ``i`` (< j); the shapes are
    ``(batch, m, n_in)`` and ``(batch, m)``. A lower bound of ``g`` is minus an upper
    bound of ``-g``: one upper pass (:func:`backward`) starts from
    :math:`\Lambda = [W_j; -W_j]`, the same for every box. When the layer is wider than
    the input, its first step back through hidden layer :math:`i = j - 1` (:func:`relu_back`
    then :func:`affine_back` with :math:`\Lambda^\pm` known) is taken re-associated,

    .. math:: \Lambda^+ \operatorname{diag}(s_u) W_i + \Lambda^- \operatorname{diag}(s_l) W_i
              = [\Lambda^+\ \Lambda^-] \begin{bmatrix} \operatorname{diag}(s_u) W_i \\
                \operatorname{diag}(s_l) W_i \end{bmatrix},

    one matrix product for the whole batch (and likewise the bias), without the
    ``(batch, 2m, n)`` coefficients; the later steps, whose signs depend on the box, are
    :func:`backward`'s, every weight product over the flattened batch.
    """
    m = net.W[j].shape[0]
    if j == 0:  # no hidden layer before j: the bounds are the layer itself
        lam = np.broadcast_to(net.lam0[j], (batch, 2 * m, net.lam0[j].shape[1]))
        bias = np.broadcast_to(net.bias0[j], (batch, 2 * m))
        return -lam[:, m:], -bias[:, m:], lam[:, :m], bias[:, :m]
    Wi, bi = net.W[j - 1], net.b[j - 1]
    n, n_in = Wi.shape
    if m > n_in:
        # the scaled weights (2n, batch, n_in) are smaller than the coefficients (batch, 2m, n)
        su, tu, sl = relax[j - 1]
        Y = np.concatenate([su.T[:, :, None] * Wi[:, None, :], sl.T[:, :, None] * Wi[:, None, :]])
        lam = (net.lam0_split[j] @ Y.reshape(2 * n, batch * n_in)).reshape(2 * m, batch, n_in).transpose(1, 0, 2)
        bias = (net.lam0_split[j] @ np.concatenate([(tu + su * bi).T, (sl * bi).T])).T + net.bias0[j]
        lam, bias = backward(net.W, net.b, relax, lam, bias, j - 2)
    else:
        # few outputs (the last layer): the coefficients themselves are small
        lam, bias = backward(net.W, net.b, relax, net.lam0[j], net.bias0[j], j - 1)
    return -lam[:, m:], -bias[:, m:], lam[:, :m], bias[:, :m]


# Batches are bounded in chunks: (chunk, 2m, n) temporaries that stay in cache are several
# times faster than one pass over the whole batch (benchmarks/, scaling section).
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
    k = _constants(net)
    for j in range(net.n_layers - 1):
        if j == 0:  # the first layer is affine in the input: interval arithmetic is exact
            mid = c @ k.W0T + k.b[0]
            rad = r @ k.abs_W0T
            lo, hi = mid - rad, mid + rad
        else:
            A_lo, b_lo, A_up, b_up = _backward(k, j, relax, batch)
            lo = concretize(A_lo, b_lo, c, r, upper=False)
            hi = concretize(A_up, b_up, c, r, upper=True)
        pre.append((lo, hi))
        relax.append(relu_relaxation(lo, hi))
    out = _backward(k, net.n_layers - 1, relax, batch) if output else ()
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
