r"""The big-M MILP of one plain ReLU network over an input box (no horizon, no NNDM).

The model whose optimum :func:`milpreach.analysis.bab.maximize` computes by branch and bound;
the reference that HiGHS's or SCIP's MIP solver is checked and timed against.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from numpy.typing import ArrayLike, NDArray

from milpreach.bounds._checks import check_domain
from milpreach.bounds.crown import crown_preactivations
from milpreach.core.errors import ShapeError
from milpreach.core.network import ReLUNetwork
from milpreach.core.sets import Box
from milpreach.core.validation import FloatArray, as_float_array, check_positive_float
from milpreach.encoders.bigm import DEFAULT_BIG_M_LIMIT, bigm_rows, split_neurons
from milpreach.milp.model import MILPModel

__all__ = ["NetworkEncoding", "encode_network"]


@dataclass(frozen=True, eq=False)
class NetworkEncoding:
    """A network's big-M MILP and where its inputs and outputs are.

    Attributes
    ----------
    model : MILPModel
        Zero objective; set one with :meth:`objective`.
    input_columns, output_columns : ndarray of int, shapes ``(n_in,)``, ``(n_out,)``
    n_binaries : int
        One binary per neuron unstable under the CROWN pre-activation bounds.
    """

    model: MILPModel
    input_columns: NDArray[np.intp]
    output_columns: NDArray[np.intp]
    n_binaries: int

    def objective(self, c: ArrayLike, d: float = 0.0) -> MILPModel:
        """The model minimising ``c . y + d`` (negate ``c`` and ``d`` to maximise)."""
        cv = as_float_array("c", c)
        if cv.shape != self.output_columns.shape:
            raise ShapeError(f"`c` has shape {cv.shape}; expected {self.output_columns.shape} (one weight per output).")
        full = np.zeros(self.model.n_cols)
        full[self.output_columns] = cv
        return self.model.with_objective(full, offset=float(d))


def encode_network(net: ReLUNetwork, box: Box, *, big_m_limit: float = DEFAULT_BIG_M_LIMIT) -> NetworkEncoding:
    r"""Encode :math:`y = f(x)`, :math:`x \in` ``box``, as a big-M MILP.

    Columns per hidden layer: the pre-activations :math:`\hat z`, the outputs :math:`z`
    and one binary :math:`\delta` per unstable neuron; rows
    :math:`\hat z = W z_{prev} + b` and, per neuron, with CROWN bounds :math:`[l, u]`,

    .. math::
        l \ge 0:\; z = \hat z; \qquad u \le 0:\; z = 0; \qquad
        l < 0 < u:\; z \ge \hat z,\; z \le u\,\delta,\; z \le \hat z - l\,(1-\delta),\; z \ge 0.

    Parameters
    ----------
    net : ReLUNetwork
    box : Box
        Finite input box ``(n_in,)``.
    big_m_limit : float
        Largest allowed big-M constant.

    References
    ----------
    Tjeng, Xiao, Tedrake, "Evaluating Robustness of Neural Networks with Mixed Integer
    Programming", ICLR 2019.
    """
    check_domain(net, box)
    limit = check_positive_float("big_m_limit", big_m_limit)
    if box.lower.ndim != 1:
        raise ShapeError(f"`box` must be a single box (n_in,); got a batch of shape {box.lower.shape}.")
    pre, _, _ = crown_preactivations(net, box.lower[None, :], box.upper[None, :], output=False)
    col_lo: list[FloatArray] = [box.lower]
    col_hi: list[FloatArray] = [box.upper]
    row_lo: list[FloatArray] = []
    row_hi: list[FloatArray] = []
    n = net.n_in
    prev = np.arange(n)
    integer: list[NDArray[np.intp]] = []

    def add_cols(lo: FloatArray, hi: FloatArray) -> NDArray[np.intp]:
        nonlocal n
        cols = np.arange(n, n + lo.shape[0])
        n += lo.shape[0]
        col_lo.append(lo)
        col_hi.append(hi)
        return cols

    blocks: list[tuple[NDArray[np.intp], NDArray[np.intp], FloatArray]] = []
    n_rows = 0

    def put(r: NDArray[np.intp], c: NDArray[np.intp], v: FloatArray, lo: FloatArray, hi: FloatArray) -> None:
        nonlocal n_rows
        blocks.append((r + n_rows, c, v))
        n_rows += lo.shape[0]
        row_lo.append(lo)
        row_hi.append(hi)

    last = net.n_layers - 1
    n_bin = 0
    for i, (W, b) in enumerate(zip(net.weights, net.biases, strict=True)):
        m = W.shape[0]
        if i < last:
            lo, hi = pre[i][0][0], pre[i][1][0]
            zhat = add_cols(lo, hi)
        else:
            zhat = add_cols(np.full(m, -np.inf), np.full(m, np.inf))
        # zhat - W prev = b
        wr, wc = np.nonzero(W)
        r = np.concatenate([np.arange(m), wr])
        c = np.concatenate([zhat, prev[wc]])
        v = np.concatenate([np.ones(m), -W[wr, wc]])
        put(r, c, v, np.array(b), np.array(b))
        if i == last:
            out = zhat
            break
        split = split_neurons(lo, hi, limit=limit, where=f"layer {i}")
        z = add_cols(np.zeros(m), np.maximum(hi, 0.0))
        # active: z = zhat; inactive: z = 0 (its upper bound)
        act = split.active
        put(
            np.concatenate([np.arange(act.size)] * 2),
            np.concatenate([z[act], zhat[act]]),
            np.concatenate([np.ones(act.size), -np.ones(act.size)]),
            np.zeros(act.size),
            np.zeros(act.size),
        )
        un = split.unstable
        if un.size:
            delta = add_cols(np.zeros(un.size), np.ones(un.size))
            integer.append(delta)
            br, bc, bv, blo, bhi = bigm_rows(zhat[un], z[un], delta, lo[un], hi[un])
            put(br, bc, bv, blo, bhi)
            n_bin += un.size
        prev = z
    rr = np.concatenate([blk[0] for blk in blocks])
    cc = np.concatenate([blk[1] for blk in blocks])
    vv = np.concatenate([blk[2] for blk in blocks])
    A = sp.csr_array((vv, (rr, cc)), shape=(n_rows, n))
    integrality = np.zeros(n, dtype=np.int8)
    if integer:
        integrality[np.concatenate(integer)] = 1
    model = MILPModel(
        np.zeros(n),
        A,
        np.concatenate(row_lo),
        np.concatenate(row_hi),
        np.concatenate(col_lo),
        np.concatenate(col_hi),
        integrality,
    )
    return NetworkEncoding(model, np.arange(net.n_in), out, n_bin)
