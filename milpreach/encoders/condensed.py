r"""The big-M encoding with its equalities eliminated: only inputs and unstable neurons remain.

Every affine node of the unrolled NNDM is an affine function of the free inputs and of the
outputs of the unstable ReLUs before it, so substituting the equality rows leaves a MILP
with ``n_free + 2 n_unstable`` columns and ``3 n_unstable`` rows: the same feasible set
projected, ~5x smaller for HiGHS (whose LP re-solves cost in proportion, see
``benchmarks/exact.py``). Its LP relaxation only lacks the pre-activation bounds of stable
neurons (``stable_rows`` puts them back; equal LP optima on the shipped models), and
optional rows of the ideal ReLU formulation tighten it.
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from functools import cached_property
from typing import Any

import numpy as np
import scipy.sparse as sp
from numpy.typing import ArrayLike, NDArray

from milpreach.bounds.reach import reach_boxes
from milpreach.core.errors import ShapeError, ValidationError
from milpreach.core.graph import Node
from milpreach.core.nndm import NNDM
from milpreach.core.sets import Box
from milpreach.core.validation import FloatArray, check_positive_float, readonly
from milpreach.encoders.bigm import DEFAULT_BIG_M_LIMIT, split_neurons
from milpreach.encoders.encoding import (
    EncodingStats,
    _check_bounds_choice,
    _check_horizon_inputs,
    _node_bounds,
    _unrolled_graph,
    encode,
)
from milpreach.milp.model import MILPModel

__all__ = ["CondensedEncoding", "condense"]


#: One hidden layer's unstable neurons in :meth:`CondensedEncoding._forward`: (neurons, z columns, delta columns).
_Block = tuple[NDArray[np.intp], NDArray[np.intp], NDArray[np.intp]]


@dataclass(frozen=True, eq=False)
class CondensedEncoding:
    r"""An NNDM unrolled over ``horizon`` steps as a big-M MILP in its free inputs and unstable neurons.

    Columns: the free inputs :math:`v` (the coordinates of :math:`x_0` and of every
    :math:`u_i` whose box has width > 0; fixed coordinates are constants), then the output
    :math:`z_n` of every unstable neuron :math:`n` (bounds :math:`[0, u_n]`), then its binary
    :math:`\delta_n`. Every pre-activation is an affine expression
    :math:`\hat z_n = a_n^\top y + c_n` of the columns before it (stable neurons
    substituted: :math:`z = \hat z` when :math:`l \ge 0`, :math:`z = 0` when :math:`u \le 0`),
    and so is every state, :math:`x_k = S_k y + s_k`. Rows, three per unstable neuron:

    .. math::
        z_n - a_n^\top y \ge c_n, \qquad z_n - u_n \delta_n \le 0, \qquad
        z_n - a_n^\top y - l_n \delta_n \le c_n - l_n,

    i.e. :math:`z \ge \hat z`, :math:`z \le u\delta`, :math:`z \le \hat z - l(1-\delta)` with
    :math:`z \ge 0`: the rows of :func:`~milpreach.encoders.encode` after eliminating its
    equalities. With ``stable_rows``, also :math:`l_n \le \hat z_n \le u_n` for the stable
    neurons of hidden layers after the first (the column bounds of the full encoding; they
    are implied by the MILP but can tighten its LP relaxation).

    With ``ideal_inputs = K > 0``, every unstable neuron whose pre-activation depends on
    ``2..K`` columns also gets rows of the ideal formulation of a ReLU over the box of
    those columns (Anderson, Huchette, Ma, Tjandraatmadja, Vielma, "Strong mixed-integer
    programming formulations for trained neural networks", Math. Programming 2020,
    Theorem 1): with :math:`\breve L_i, \breve U_i` the bounds of column :math:`i` ordered
    by the sign of :math:`a_i` (:math:`\breve L_i = L_i` when :math:`a_i \ge 0`, else
    :math:`U_i`, and the other way round for :math:`\breve U_i`),

    .. math::
        z_n \le \sum_{i \in I} a_i \big(y_i - \breve L_i (1 - \delta_n)\big)
        + \Big(c_n + \sum_{i \notin I} a_i \breve U_i\Big) \delta_n

    for the subsets :math:`I = \{i\}` and :math:`I = \operatorname{supp}(a_n) \setminus \{i\}`
    (the empty and the full subset are the big-M rows, with interval bounds): ``2 K`` rows
    at most per neuron, within a total budget. They hold at every point of the MILP (its
    columns lie in their boxes) and cut its LP relaxation: on the shipped DubinsCar
    (N = 1) the branch and bound needs 16 LPs instead of 36. The other subsets of the
    ideal formulation cut no further LPs there and slow every LP down.

    Attributes
    ----------
    dyn : NNDM
    horizon : int
    x0 : Box
    controls : tuple of Box
        The box of each step's network control input ``u_i + w_i``.
    model : MILPModel
        Objective zero; see :meth:`state_objective`.
    input_index : ndarray of int, shape ``(n_x + N n_u,)``
        For ``[x_0; u_0; ..; u_{N-1}]``: the column of each coordinate, or -1 when fixed.
    input_value : ndarray, shape ``(n_x + N n_u,)``
        The fixed value of each fixed coordinate (0 for free ones).
    input_lower, input_upper : ndarray, shape ``(n_x + N n_u,)``
        The box of ``[x_0; u_0; ..; u_{N-1}]``.
    state_A : ndarray, shape ``(N + 1, n_x, n_cols)``
    state_b : ndarray, shape ``(N + 1, n_x)``
        :math:`x_k = S_k y + s_k`.
    neurons : ndarray of int, shape ``(n_unstable, 3)``
        ``(step, layer, neuron)`` of each unstable neuron, in column order.
    blocks : tuple of (int, int)
        For hidden layer ``l`` of step ``i`` (entry ``i * (L - 1) + l``): the range of
        rows of :attr:`neurons` that are its unstable neurons.
    z_cols, delta_cols : ndarray of int, shape ``(n_unstable,)``
    pre_A : ndarray, shape ``(n_unstable, n_cols)``
    pre_b : ndarray, shape ``(n_unstable,)``
        The pre-activation :math:`\hat z_n = a_n^\top y + c_n` of each unstable neuron.
    row_neuron : ndarray of int, shape ``(n_rows,)``
        For each row that bounds an unstable neuron's output from above
        (:math:`z \le u\delta`, :math:`z \le \hat z - l(1 - \delta)` and its ideal rows),
        the neuron's index; -1 for the other rows.
    node_bounds : dict of Node to Box
        Pre-activation bounds used (and state bounds ``("x", k)`` where computed).
    stats : EncodingStats
        ``n_cols``/``n_rows`` of the condensed model; neuron counts as in :func:`encode`.
    """

    dyn: NNDM
    horizon: int
    x0: Box
    controls: tuple[Box, ...]
    model: MILPModel
    input_index: NDArray[np.intp]
    input_value: FloatArray
    input_lower: FloatArray
    input_upper: FloatArray
    state_A: FloatArray
    state_b: FloatArray
    neurons: NDArray[np.intp]
    blocks: tuple[tuple[int, int], ...]
    z_cols: NDArray[np.intp]
    delta_cols: NDArray[np.intp]
    pre_A: FloatArray
    pre_b: FloatArray
    row_neuron: NDArray[np.intp]
    node_bounds: Mapping[Node, Box]
    stats: EncodingStats

    @property
    def n_binaries(self) -> int:
        """Number of binary columns (unstable neurons)."""
        return int(self.delta_cols.size)

    def state_objective(self, k: int, j: int) -> tuple[FloatArray, float]:
        """``(c, offset)`` with ``c' y + offset = x_k[j]``, ``c`` of shape ``(n_cols,)``."""
        if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or not 0 <= k <= self.horizon:
            raise ValidationError(f"`k` must be an integer in [0, {self.horizon}]; got {k!r}.")
        nx = self.dyn.state_dim
        if isinstance(j, bool) or not isinstance(j, (int, np.integer)) or not 0 <= j < nx:
            raise ValidationError(f"`j` must be an integer in [0, {nx}); got {j!r}.")
        return np.array(self.state_A[k, j]), float(self.state_b[k, j])

    def state_box(self, k: int) -> tuple[FloatArray, FloatArray]:
        """A sound relaxed box ``(lower, upper)`` of ``x_k``: the column bounds :func:`encode` gives it.

        For ``k = N`` with CROWN-based bounds, the per-step and recursion reach are computed
        here, on demand: :func:`condense` skips them (no neuron depends on ``x_N``).
        """
        box = self.node_bounds[("x", k)]
        lo, hi = np.array(box.lower), np.array(box.upper)
        if k == self.horizon and self.stats.bounds in ("crown", "unrolled"):
            for method in ("per-step", "recursion"):
                r = reach_boxes(self.dyn, self.x0, list(self.controls), method).boxes[k - 1]
                lo, hi = np.maximum(lo, r.lower), np.minimum(hi, r.upper)
        return np.minimum(lo, hi), np.maximum(lo, hi)

    def _check_point(self, y: ArrayLike) -> FloatArray:
        v = np.asarray(y, dtype=np.float64).reshape(-1)
        if v.shape != (self.model.n_cols,):
            raise ShapeError(f"`y` has shape {v.shape}; expected ({self.model.n_cols},).")
        return v

    def states(self, y: ArrayLike) -> FloatArray:
        """The encoded states ``x_0..x_N`` of a column vector, shape ``(N + 1, n_x)``."""
        return self.state_A @ self._check_point(y) + self.state_b

    def inputs(self, y: ArrayLike) -> tuple[FloatArray, FloatArray]:
        """``(x0, us)`` of a column vector: shapes ``(n_x,)`` and ``(N, n_u)`` (``us`` holds ``u_i + w_i``)."""
        full = self._input_vector(self._check_point(y))
        nx = self.dyn.state_dim
        return full[:nx], full[nx:].reshape(self.horizon, self.dyn.control_dim)

    def _input_vector(self, v: FloatArray) -> FloatArray:
        # the free inputs are the first columns, in input order
        full = np.array(self.input_value)
        free = self.input_index >= 0
        full[free] = v[: self.n_free]
        return full

    @property
    def n_free(self) -> int:
        """Number of free input columns (the first columns of :attr:`model`)."""
        return self.model.n_cols - 2 * self.n_binaries

    def simulate(self, y: ArrayLike) -> FloatArray:
        """``NNDM.rollout`` of a column vector's inputs: states ``(N + 1, n_x)``."""
        x0, us = self.inputs(y)
        return self.dyn.rollout(x0, us)

    def assignment(self, x0: ArrayLike, us: ArrayLike) -> FloatArray:
        """The column vector of the trajectory from ``(x0, us)`` by a forward pass, shape ``(n_cols,)``.

        Feasible for :attr:`model` when the inputs lie in their boxes (the bounds are
        sound): every ``z`` is the ReLU of its pre-activation and every ``delta`` its sign.
        Inputs are clipped to their boxes first (HiGHS may leave them a rounding error out).
        """
        nx, nu = self.dyn.state_dim, self.dyn.control_dim
        x = np.asarray(x0, dtype=np.float64).reshape(-1)
        full = np.concatenate([x, np.asarray(us, dtype=np.float64).reshape(-1)])
        if full.shape != self.input_value.shape:
            raise ShapeError(
                f"`x0` and `us` hold {full.size} values; expected {nx} + {self.horizon} x {nu} = "
                f"{self.input_value.size}."
            )
        return self._forward(full)

    @cached_property
    def _forward_plan(self) -> tuple[NDArray[np.intp], list[_Block]]:
        """The free input coordinates, and for each block of :attr:`blocks` its (neurons, z columns,
        delta columns): the index arrays :meth:`_forward` reads, cut once."""
        neuron, zc, dc = self.neurons[:, 2], self.z_cols, self.delta_cols
        blocks = [(neuron[a:b], zc[a:b], dc[a:b]) for a, b in self.blocks]
        return np.flatnonzero(self.input_index >= 0), blocks

    def _forward(self, full: FloatArray) -> FloatArray:
        """:meth:`assignment` from the input vector ``[x_0; u_0; ..; u_{N-1}]`` (trusted)."""
        # Called on every branch-and-bound node's LP point: kept to a few numpy calls a layer.
        nx, nu = self.dyn.state_dim, self.dyn.control_dim
        free, blocks = self._forward_plan
        full = np.minimum(np.maximum(full, self.input_lower), self.input_upper)
        y = np.zeros(self.model.n_cols)
        y[: free.size] = full[free]
        Ws, bs = self.dyn.net.weights, self.dyn.net.biases
        dt = self.dyn.dt
        h = full[: nx + nu]
        x = h[:nx]
        block = iter(blocks)
        for i in range(self.horizon):
            if i:
                h = np.concatenate([x, full[nx + i * nu : nx + (i + 1) * nu]])
            for W, b in zip(Ws[:-1], bs[:-1], strict=True):
                h = W @ h + b
                neurons, zc, dc = next(block)
                if neurons.size:
                    pre = h[neurons]
                    y[zc] = np.maximum(pre, 0.0)
                    y[dc] = pre > 0.0
                np.maximum(h, 0.0, out=h)
            x = x + dt * (Ws[-1] @ h + bs[-1])
        return y

    def forward_from(self, y: ArrayLike) -> FloatArray:
        """The trajectory of a column vector's inputs (an LP point's, say) as a column vector.

        ``assignment(*inputs(y))`` without the checks: a feasible point of :attr:`model`.
        """
        return self._forward(self._input_vector(np.asarray(y, dtype=np.float64)))

    def violation(self, y: ArrayLike, upto: int | None = None) -> float:
        """Largest violation of a row, column bound or integrality by the column vector ``y``.

        With ``upto``, integrality is required only of the binaries of steps ``< upto``
        (those of later steps may be relaxed, as :func:`reach_exact` does for ``x_upto``).
        """
        v = self._check_point(y)
        return float(self._violations(v[None], np.array([self.horizon if upto is None else upto]))[0])

    def _violations(self, Y: FloatArray, upto: NDArray[np.intp]) -> FloatArray:
        """:meth:`violation` of each row of ``Y`` ``(S, n_cols)`` (trusted), with its own ``upto[s]``."""
        m = self.model
        act = (m.A @ Y.T).T  # (S, n_rows)
        worst = np.maximum.reduce(
            [
                np.max(m.row_lower - act, axis=1, initial=0.0),
                np.max(act - m.row_upper, axis=1, initial=0.0),
                np.max(m.col_lower - Y, axis=1, initial=0.0),
                np.max(Y - m.col_upper, axis=1, initial=0.0),
            ]
        )
        d = Y[:, self.delta_cols]
        required = self.neurons[:, 0][None, :] < upto[:, None]  # binaries that must be integral
        return np.maximum(worst, np.max(required * np.abs(d - np.round(d)), axis=1, initial=0.0))

    def __repr__(self) -> str:
        s = self.stats
        return (
            f"CondensedEncoding(horizon={self.horizon}, bounds={s.bounds!r}, cols={s.n_cols}, rows={s.n_rows}, "
            f"binaries={s.n_binaries}, stable={s.n_active + s.n_inactive}/{s.n_relu})"
        )


def condense(
    dyn: NNDM,
    horizon: int,
    x0: Box | ArrayLike,
    controls: Box | Sequence[Box],
    bounds: str | Mapping[Node, Any] = "crown",
    *,
    stable_rows: bool = False,
    ideal_inputs: int = 0,
    big_m_limit: float = DEFAULT_BIG_M_LIMIT,
) -> CondensedEncoding:
    r"""The big-M encoding of ``dyn`` over ``horizon`` steps with its equalities eliminated.

    Same arguments and bounds as :func:`~milpreach.encoders.encode` (with ``eps=None``:
    ``controls`` are the boxes of ``u_i + w_i``); see :class:`CondensedEncoding` for the
    formulation. ``stable_rows`` adds the range rows of stable neurons past the first
    hidden layer; ``ideal_inputs`` (an int >= 0) the ideal-formulation rows of neurons with
    at most that many input columns (0: none).

    Returns
    -------
    CondensedEncoding

    Raises
    ------
    BigMError
        When a big-M constant is not finite or exceeds ``big_m_limit``.
    """
    N, box0, ctrl = _check_horizon_inputs(dyn, horizon, x0, controls)
    _check_bounds_choice(bounds)
    limit = check_positive_float("big_m_limit", big_m_limit)

    t0 = time.perf_counter()
    if bounds == "obbt":
        # OBBT tightens layer by layer over the LP of the full encoding built so far.
        node_bounds: dict[Node, Box] = dict(encode(dyn, N, box0, ctrl, bounds="obbt", big_m_limit=limit).node_bounds)
        name = "obbt"
    else:
        # The state x_N is not an input of any neuron: its relaxed box is not needed here.
        node_bounds, name = _node_bounds(_unrolled_graph(dyn, N), bounds, box0, ctrl, None, final_state=False)
    t_bounds = time.perf_counter() - t0
    if isinstance(ideal_inputs, bool) or not isinstance(ideal_inputs, (int, np.integer)) or ideal_inputs < 0:
        raise ValidationError(f"`ideal_inputs` must be an integer >= 0; got {ideal_inputs!r}.")
    return _assemble(dyn, N, box0, ctrl, node_bounds, name, stable_rows, int(ideal_inputs), limit, t_bounds, t0)


_IDEAL_BUDGET_BASE = 200
_IDEAL_BUDGET_PER_NEURON = 12


def _ideal_rows(
    pre_A: FloatArray,
    pre_b: FloatArray,
    z_cols: NDArray[np.intp],
    delta_cols: NDArray[np.intp],
    col_lo: FloatArray,
    col_hi: FloatArray,
    max_inputs: int,
) -> tuple[FloatArray, FloatArray, NDArray[np.intp]]:
    """Rows ``R y <= rhs`` of the ideal ReLU formulation (see :class:`CondensedEncoding`), dense,
    and the neuron of each row."""
    n = pre_A.shape[1]
    support = pre_A != 0.0
    sizes = support.sum(axis=1)
    # Past this many rows the LPs slow down more than the cuts save (on random NNDMs).
    budget = _IDEAL_BUDGET_BASE + _IDEAL_BUDGET_PER_NEURON * pre_A.shape[0]
    chosen = []
    for k, s in enumerate(sizes.tolist()):
        if s < 2 or s > max_inputs or 2 * s > budget:
            continue  # with one input the two big-M rows are already the whole ideal formulation
        budget -= 2 * s
        chosen.append(k)
    rows: list[FloatArray] = []
    rhs: list[FloatArray] = []
    owner: list[NDArray[np.intp]] = []
    picked = np.asarray(chosen, dtype=np.intp)
    for s in np.unique(sizes[picked]).tolist():
        ks = picked[sizes[picked] == s]  # neurons with s inputs: one batch of rows
        cols = np.nonzero(support[ks])[1].reshape(ks.size, s)  # their input columns, sorted
        a = pre_A[ks[:, None], cols]  # (g, s)
        lo_b = np.where(a >= 0, col_lo[cols], col_hi[cols])
        hi_b = np.where(a >= 0, col_hi[cols], col_lo[cols])
        # the subsets of one input and of all inputs but one: 2 s rows (the whole family has
        # 2^s - 2; on the shipped models the rest cut no further LPs and slow every LP down)
        eye = np.eye(s)
        masks = eye if s == 2 else np.concatenate([eye, 1.0 - eye])  # (r, s): the subsets I
        r = masks.shape[0]
        block = np.zeros((ks.size, r, n))
        g, rr = np.arange(ks.size)[:, None], np.arange(r)[None, :]
        block[g, rr, z_cols[ks][:, None]] = 1.0
        block[g[:, :, None], rr[:, :, None], cols[:, None, :]] = -masks[None] * a[:, None, :]
        inside = np.einsum("rs,gs->gr", masks, a * lo_b)
        outside = np.einsum("rs,gs->gr", 1.0 - masks, a * hi_b)
        block[g, rr, delta_cols[ks][:, None]] = -(inside + pre_b[ks][:, None] + outside)
        rows.append(block.reshape(-1, n))
        rhs.append(-inside.reshape(-1))
        owner.append(np.repeat(ks, r))
    if not rows:
        return np.zeros((0, n)), np.zeros(0), np.zeros(0, dtype=np.intp)
    who = np.concatenate(owner)
    order = np.argsort(who, kind="stable")  # neuron by neuron, as the columns are ordered
    return np.concatenate(rows)[order], np.concatenate(rhs)[order], who[order]


def _csr(dense: FloatArray) -> sp.csr_array:
    """The canonical CSR of a dense matrix (int32 sorted indices, no stored zeros)."""
    rows, cols = np.nonzero(dense)
    indptr = np.zeros(dense.shape[0] + 1, dtype=np.int32)
    np.cumsum(np.bincount(rows, minlength=dense.shape[0]), out=indptr[1:])
    return sp.csr_array((dense[rows, cols], cols.astype(np.int32), indptr), shape=dense.shape)


def _assemble(
    dyn: NNDM,
    N: int,
    box0: Box,
    ctrl: list[Box],
    node_bounds: dict[Node, Box],
    name: str,
    stable_rows: bool,
    ideal_inputs: int,
    limit: float,
    t_bounds: float,
    t0: float,
) -> CondensedEncoding:
    net = dyn.net
    nx, nu, L = dyn.state_dim, dyn.control_dim, net.n_layers
    in_lo = np.concatenate([box0.lower, *(U.lower for U in ctrl)])
    in_hi = np.concatenate([box0.upper, *(U.upper for U in ctrl)])
    free = in_hi > in_lo
    n_free = int(free.sum())
    input_index = np.full(in_lo.size, -1, dtype=np.intp)
    input_index[free] = np.arange(n_free)
    input_value = np.where(free, 0.0, in_lo)

    splits = {}
    layers: list[tuple[int, int, int, int, int]] = []
    blocks: list[tuple[int, int]] = []
    for i in range(N):
        for layer in range(L - 1):
            box = node_bounds[("z", i, layer)]
            s = split_neurons(box.lower, box.upper, limit=limit, where=f"step {i}, layer {layer}")
            splits[(i, layer)] = s
            layers.append((i, layer, int(s.active.size), int(s.inactive.size), int(s.unstable.size)))
            start = blocks[-1][1] if blocks else 0
            blocks.append((start, start + int(s.unstable.size)))
    m = sum(s.unstable.size for s in splits.values())
    n = n_free + 2 * m
    z_cols = n_free + np.arange(m)
    delta_cols = n_free + m + np.arange(m)

    # Affine expressions (A, b): value = A @ y + b, A of shape (dim, n).
    X_A = np.zeros((nx, n))
    X_A[np.flatnonzero(free[:nx]), input_index[:nx][free[:nx]]] = 1.0
    X_b = input_value[:nx].copy()
    state_A = np.zeros((N + 1, nx, n))
    state_b = np.zeros((N + 1, nx))
    state_A[0], state_b[0] = X_A, X_b
    row_blocks: list[FloatArray] = []
    rlo_blocks: list[FloatArray] = []
    rhi_blocks: list[FloatArray] = []
    neurons: list[NDArray[np.intp]] = []
    z_lo_hi: list[FloatArray] = []
    pre_rows: list[FloatArray] = []
    owners: list[NDArray[np.intp]] = []  # row_neuron of each block of row_blocks
    pre_rhs: list[FloatArray] = []
    pos = 0
    for i in range(N):
        sl = slice(nx + i * nu, nx + (i + 1) * nu)
        U_A = np.zeros((nu, n))
        f = free[sl]
        U_A[np.flatnonzero(f), input_index[sl][f]] = 1.0
        U_b = input_value[sl]
        W0 = net.weights[0]
        H_A = W0[:, :nx] @ X_A + W0[:, nx:] @ U_A
        H_b = W0[:, :nx] @ X_b + W0[:, nx:] @ U_b + net.biases[0]
        for layer in range(L - 1):
            box = node_bounds[("z", i, layer)]
            lo, hi = box.lower, box.upper
            s = splits[(i, layer)]
            k = s.unstable
            if stable_rows and layer > 0:
                stable = np.concatenate([s.active, s.inactive])
                row_blocks.append(H_A[stable])
                owners.append(np.full(stable.size, -1))
                rlo_blocks.append(lo[stable] - H_b[stable])
                rhi_blocks.append(hi[stable] - H_b[stable])
            if k.size:
                ids = pos + np.arange(k.size)
                owners += [np.full(k.size, -1), ids, ids]
                zc = z_cols[pos : pos + k.size]
                dc = delta_cols[pos : pos + k.size]
                a = H_A[k]
                # z - a.y >= c;  z - u delta <= 0;  z - a.y - l delta <= c - l
                r0 = -a.copy()
                r0[np.arange(k.size), zc] += 1.0
                r1 = np.zeros_like(a)
                r1[np.arange(k.size), zc] = 1.0
                r1[np.arange(k.size), dc] = -hi[k]
                r2 = r0.copy()
                r2[np.arange(k.size), dc] -= lo[k]
                row_blocks += [r0, r1, r2]
                rlo_blocks += [H_b[k], np.full(k.size, -np.inf), np.full(k.size, -np.inf)]
                rhi_blocks += [np.full(k.size, np.inf), np.zeros(k.size), H_b[k] - lo[k]]
                neurons.append(np.column_stack([np.full(k.size, i), np.full(k.size, layer), k]))
                pre_rows.append(a)
                pre_rhs.append(H_b[k])
                z_lo_hi.append(hi[k])
            P_A = H_A.copy()
            P_b = H_b.copy()
            P_A[s.inactive] = 0.0
            P_b[s.inactive] = 0.0
            if k.size:
                P_A[k] = 0.0
                P_A[k, z_cols[pos : pos + k.size]] = 1.0
                P_b[k] = 0.0
                pos += k.size
            W, b = net.weights[layer + 1], net.biases[layer + 1]
            H_A, H_b = W @ P_A, W @ P_b + b
        if L == 1:  # no hidden layer: x+ = x + dt (W [x; u] + b)
            W0 = net.weights[0]
            H_A = W0[:, :nx] @ X_A + W0[:, nx:] @ U_A
            H_b = W0[:, :nx] @ X_b + W0[:, nx:] @ U_b + net.biases[0]
        X_A = X_A + dyn.dt * H_A
        X_b = X_b + dyn.dt * H_b
        state_A[i + 1], state_b[i + 1] = X_A, X_b

    col_lo = np.concatenate([in_lo[free], np.zeros(2 * m)])
    col_hi = np.concatenate([in_hi[free], np.concatenate(z_lo_hi) if z_lo_hi else np.zeros(0), np.ones(m)])
    if ideal_inputs and pre_rows:
        rows, rhs, owner = _ideal_rows(
            np.concatenate(pre_rows), np.concatenate(pre_rhs), z_cols, delta_cols, col_lo, col_hi, ideal_inputs
        )
        row_blocks.append(rows)
        owners.append(owner)
        rlo_blocks.append(np.full(rhs.size, -np.inf))
        rhi_blocks.append(rhs)
    dense = np.concatenate(row_blocks) if row_blocks else np.zeros((0, n))
    rlo = np.concatenate(rlo_blocks) if rlo_blocks else np.zeros(0)
    rhi = np.concatenate(rhi_blocks) if rhi_blocks else np.zeros(0)
    integrality = np.concatenate([np.zeros(n_free + m, dtype=np.int8), np.ones(m, dtype=np.int8)])
    # Canonical arrays by construction (finite, ordered bounds; sorted CSR): no re-validation.
    model = MILPModel._trusted(
        c=np.zeros(n),
        A=_csr(dense),
        row_lower=rlo,
        row_upper=rhi,
        col_lower=col_lo,
        col_upper=col_hi,
        integrality=integrality,
        P=None,
        offset=0.0,
    )
    t_build = time.perf_counter() - t0 - t_bounds
    stats = EncodingStats(
        n_cols=model.n_cols,
        n_rows=model.n_rows,
        n_binaries=m,
        n_relu=sum(a + b + c for _, _, a, b, c in layers),
        n_active=sum(a for _, _, a, _, _ in layers),
        n_inactive=sum(b for _, _, _, b, _ in layers),
        n_unstable=m,
        layers=tuple(layers),
        bounds=name,
        bounds_time=t_bounds,
        build_time=t_build,
    )
    nrn = np.concatenate(neurons).astype(np.intp) if neurons else np.zeros((0, 3), dtype=np.intp)
    return CondensedEncoding(
        dyn=dyn,
        horizon=N,
        x0=box0,
        controls=tuple(ctrl),
        model=model,
        input_index=readonly(input_index),  # type: ignore[arg-type]
        input_value=readonly(input_value),
        input_lower=readonly(in_lo),
        input_upper=readonly(in_hi),
        state_A=readonly(state_A),
        state_b=readonly(state_b),
        neurons=readonly(nrn),  # type: ignore[arg-type]
        blocks=tuple(blocks),
        z_cols=readonly(z_cols),  # type: ignore[arg-type]
        delta_cols=readonly(delta_cols),  # type: ignore[arg-type]
        pre_A=readonly(np.concatenate(pre_rows) if pre_rows else np.zeros((0, n))),
        pre_b=readonly(np.concatenate(pre_rhs) if pre_rhs else np.zeros(0)),
        row_neuron=readonly(np.concatenate(owners).astype(np.intp) if owners else np.zeros(0, dtype=np.intp)),  # type: ignore[arg-type]
        node_bounds=node_bounds,
        stats=stats,
    )
