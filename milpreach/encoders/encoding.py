r"""The exact encoding of an NNDM unrolled over a horizon, lowered from the graph IR.

:func:`encode` walks :class:`~milpreach.core.graph.HorizonGraph` in topological order: affine
nodes become equality rows, ReLU nodes the big-M formulation, with pre-activation bounds
from a chosen bound method; the result is a :class:`MILPModel` and an
:class:`EncodingMap` back to (step, layer, neuron, role).
"""

from __future__ import annotations

import importlib
import time
import weakref
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any, NamedTuple

import highspy
import numpy as np
import scipy.sparse as sp
from numpy.typing import ArrayLike, NDArray

from milpreach.bounds.crown import crown_preactivations
from milpreach.bounds.reach import reach_boxes
from milpreach.core.errors import ShapeError, ValidationError
from milpreach.core.graph import HorizonGraph, Node, build_graph
from milpreach.core.nndm import NNDM
from milpreach.core.sets import Box
from milpreach.core.validation import FloatArray, as_float_array, check_positive_float, check_positive_int, readonly
from milpreach.encoders.bigm import DEFAULT_BIG_M_LIMIT, bigm_rows, split_neurons
from milpreach.milp.model import MILPModel
from milpreach.solvers.highs import HighsSolver, new_highs

__all__ = ["BOUND_METHODS", "ROLES", "ColumnInfo", "Encoding", "EncodingMap", "EncodingStats", "encode"]

#: Column roles: state, nominal control, perturbation, pre-activation, ReLU output, binary.
ROLES = ("x", "u", "w", "pre", "post", "delta")

#: Names accepted by ``encode(bounds=...)``.
BOUND_METHODS = ("ibp", "crown", "unrolled", "obbt")

_NO_LAYER = -1

#: The unrolled graphs built so far, per NNDM (immutable) and horizon: the encoders read them
#: and never change them, and rebuilding one is a noticeable part of a small exact hull.
_GRAPHS: weakref.WeakKeyDictionary[NNDM, dict[int, HorizonGraph]] = weakref.WeakKeyDictionary()


def _unrolled_graph(dyn: NNDM, horizon: int) -> HorizonGraph:
    """:func:`~milpreach.core.graph.build_graph` of ``(dyn, horizon)``, built once (read-only use)."""
    per_dyn = _GRAPHS.setdefault(dyn, {})
    graph = per_dyn.get(horizon)
    if graph is None:
        graph = per_dyn[horizon] = build_graph(dyn, horizon)
    return graph


class ColumnInfo(NamedTuple):
    """What a column of an encoding stands for."""

    step: int
    layer: int  # hidden layer for pre/post/delta; -1 for x/u/w
    neuron: int  # coordinate within the node
    role: str


# ---------------------------------------------------------------------- the map
@dataclass(frozen=True, eq=False)
class EncodingMap:
    """The map from solver columns back to ``(step, layer, neuron, role)``, and its inverse.

    Attributes
    ----------
    step, layer, neuron : ndarray of int, shape ``(n_cols,)``
        For each column; ``layer`` is -1 for ``x``/``u``/``w`` columns.
    role : ndarray of str, shape ``(n_cols,)``
        One of :data:`ROLES`.

    Notes
    -----
    :meth:`columns` gives, for a node, one entry per coordinate: the column holding it,
    or -1 when the value is the constant 0 and has no column (the output of a neuron
    that is never active, or ``w`` when the encoding has no perturbation). The output
    of an always-active neuron *is* its pre-activation column, so ``columns("post", ...)``
    may return a column whose own role is ``"pre"``.
    """

    step: NDArray[np.intp]
    layer: NDArray[np.intp]
    neuron: NDArray[np.intp]
    role: NDArray[np.str_]
    _index: Mapping[tuple[str, int, int], NDArray[np.intp]] = field(repr=False)

    def __len__(self) -> int:
        return int(self.step.shape[0])

    def describe(self, col: int) -> ColumnInfo:
        """The ``(step, layer, neuron, role)`` of column ``col``."""
        if not 0 <= col < len(self):
            raise ValidationError(f"`col` must lie in [0, {len(self)}); got {col}.")
        return ColumnInfo(int(self.step[col]), int(self.layer[col]), int(self.neuron[col]), str(self.role[col]))

    def columns(self, role: str, step: int, layer: int | None = None) -> NDArray[np.intp]:
        """Columns of one node: ``role`` at ``step`` (and hidden ``layer`` for pre/post/delta).

        Returns
        -------
        ndarray of int, shape ``(dim,)``
            -1 where the value is the constant 0 (see the class notes).
        """
        if role not in ROLES:
            raise ValidationError(f"`role` must be one of {list(ROLES)}; got {role!r}.")
        key = (role, int(step), _NO_LAYER if layer is None else int(layer))
        if key not in self._index:
            where = f"step {step}" + ("" if layer is None else f", layer {layer}")
            raise ValidationError(f"the encoding has no {role!r} node at {where}.")
        return self._index[key].copy()

    def value(self, x: ArrayLike, role: str, step: int, layer: int | None = None) -> FloatArray:
        """The values of one node in the solution ``x`` (0 where the map holds -1)."""
        cols = self.columns(role, step, layer)
        v = np.asarray(x, dtype=np.float64)
        out = np.zeros(cols.shape)
        have = cols >= 0
        out[have] = v[cols[have]]
        return out

    def of_role(self, role: str) -> NDArray[np.intp]:
        """Every column whose own role is ``role``."""
        return np.flatnonzero(self.role == role)


@dataclass(frozen=True)
class EncodingStats:
    """Size of an encoding and how many neurons the bounds made stable.

    ``layers`` holds ``(step, layer, active, inactive, unstable)`` per hidden layer.
    """

    n_cols: int
    n_rows: int
    n_binaries: int
    n_relu: int
    n_active: int
    n_inactive: int
    n_unstable: int
    layers: tuple[tuple[int, int, int, int, int], ...]
    bounds: str
    bounds_time: float
    build_time: float


# ---------------------------------------------------------------------- the encoding
@dataclass(frozen=True, eq=False)
class Encoding:
    r"""An NNDM unrolled over ``horizon`` steps as a big-M MILP.

    Variables: :math:`x_0 \in X_0`, :math:`u_i \in U_i`, (with ``eps``)
    :math:`w_i \in [-\epsilon, \epsilon]`; for every step :math:`i` and hidden layer
    :math:`l` the pre-activations :math:`\hat z_{i,l}`, outputs :math:`z_{i,l}` and, for
    unstable neurons, binaries :math:`\delta_{i,l}`; the states :math:`x_1..x_N`.
    Constraints (the graph's affine nodes as equalities, the ReLUs in big-M form):

    .. math::
        \hat z_{i,0} &= W_x x_i + W_u (u_i + w_i) + b_0, \qquad
        \hat z_{i,l} = W_l z_{i,l-1} + b_l, \\
        x_{i+1} &= x_i + dt\,(W_L z_{i,L-1} + b_L), \\
        z_{i,l,j} &= \hat z_{i,l,j} \quad (l_j \ge 0), \qquad z_{i,l,j} = 0 \quad (u_j \le 0), \\
        z &\ge 0,\; z \ge \hat z,\; z \le u\,\delta,\; z \le \hat z - l\,(1 - \delta),\;
        \delta \in \{0, 1\} \quad (l_j < 0 < u_j),

    with :math:`[l, u]` the pre-activation bounds of the chosen bound method (also the
    columns' bounds). Relaxing :math:`\delta \in [0, 1]` gives the LP (triangle)
    relaxation (:meth:`relaxed`).

    Attributes
    ----------
    dyn : NNDM
    horizon : int
    graph : HorizonGraph
        The IR the encoding was lowered from (shared by the encodings of the same NNDM and
        horizon: read it, do not change it).
    model : MILPModel
        Objective zero; set one per solve (e.g. :meth:`state_objective`).
    map : EncodingMap
    x0 : Box
    controls : tuple of Box
        ``U_0..U_{N-1}``, the boxes of ``u_i``.
    eps : ndarray, shape ``(n_u,)``, or None
        Radius of ``w_i``; None when the encoding has no perturbation columns.
    node_bounds : dict of Node to Box
        The bounds used: every pre-activation ``("z", i, l)`` and state ``("x", i)`` node
        (after OBBT when ``bounds="obbt"``).
    stats : EncodingStats

    References
    ----------
    Tjeng, Xiao, Tedrake, "Evaluating Robustness of Neural Networks with Mixed Integer
    Programming", ICLR 2019; OMLT's big-M ReLU formulation (Ceccon et al., JMLR 2022).
    """

    dyn: NNDM
    horizon: int
    graph: HorizonGraph
    model: MILPModel
    map: EncodingMap
    x0: Box
    controls: tuple[Box, ...]
    eps: FloatArray | None
    node_bounds: Mapping[Node, Box]
    stats: EncodingStats

    # ------------------------------------------------------------------ facts
    @property
    def n_binaries(self) -> int:
        """Number of binary columns (unstable neurons)."""
        return self.stats.n_binaries

    def state_columns(self, k: int) -> NDArray[np.intp]:
        """Columns of ``x_k``, shape ``(n_x,)``."""
        return self.map.columns("x", self._step(k, self.horizon, "k"))

    def preactivation_bounds(self, step: int, layer: int) -> Box:
        """The bounds ``[l, u]`` of hidden layer ``layer`` of step ``step``."""
        return self.node_bounds[("z", step, layer)]

    def state_bounds(self, k: int) -> Box:
        """The relaxed box of ``x_k`` used as its column bounds."""
        return self.node_bounds[("x", self._step(k, self.horizon, "k"))]

    @staticmethod
    def _step(k: Any, last: int, name: str) -> int:
        if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or not 0 <= k <= last:
            raise ValidationError(f"`{name}` must be an integer in [0, {last}]; got {k!r}.")
        return int(k)

    def step_columns(self, role: str, first: int, last: int | None = None) -> NDArray[np.intp]:
        """Own columns with role ``role`` at steps ``first..last`` (inclusive; to the end when None)."""
        last = self.horizon if last is None else last
        sel = (self.map.role == role) & (self.map.step >= first) & (self.map.step <= last)
        return np.flatnonzero(sel)

    # ------------------------------------------------------------------ objectives and inputs
    def state_objective(self, k: int, j: int) -> FloatArray:
        """The objective vector ``c`` with ``c' x = x_k[j]``, shape ``(n_cols,)``."""
        cols = self.state_columns(k)
        if isinstance(j, bool) or not isinstance(j, (int, np.integer)) or not 0 <= j < cols.size:
            raise ValidationError(f"`j` must be an integer in [0, {cols.size}); got {j!r}.")
        c = np.zeros(self.model.n_cols)
        c[cols[j]] = 1.0
        return c

    def _inputs(self, x0: ArrayLike, us: ArrayLike, ws: ArrayLike | None) -> tuple[FloatArray, FloatArray, FloatArray]:
        nx, nu, N = self.dyn.state_dim, self.dyn.control_dim, self.horizon
        x = as_float_array("x0", x0).reshape(-1)
        if x.shape != (nx,):
            raise ShapeError(f"`x0` has shape {x.shape}; expected ({nx},).")
        U = as_float_array("us", us)
        if U.ndim == 1 and nu == 1:
            U = U[:, None]
        if U.shape != (N, nu):
            raise ShapeError(f"`us` has shape {U.shape}; expected ({N}, {nu}).")
        if ws is None:
            W = np.zeros((N, nu))
        else:
            W = as_float_array("ws", ws)
            if W.ndim == 1 and nu == 1:
                W = W[:, None]
            if W.shape != (N, nu):
                raise ShapeError(f"`ws` has shape {W.shape}; expected ({N}, {nu}).")
            if self.eps is None and np.any(W != 0):
                raise ValidationError(
                    "`ws` must be zero: this encoding has no perturbation (it was built with eps=None)."
                )
        return x, U, W

    def input_values(
        self, x0: ArrayLike, us: ArrayLike, ws: ArrayLike | None = None
    ) -> tuple[NDArray[np.intp], FloatArray]:
        """The input columns and the values that fix them to ``(x0, us, ws)``.

        Set both column bounds of ``cols`` to ``vals`` to pin the inputs, e.g.
        ``solver.set_col_bounds(cols, vals, vals)``.
        """
        x, U, W = self._inputs(x0, us, ws)
        cols = [self.map.columns("x", 0)]
        vals = [x]
        for i in range(self.horizon):
            cols.append(self.map.columns("u", i))
            vals.append(U[i])
            wc = self.map.columns("w", i)
            if (wc >= 0).any():
                cols.append(wc)
                vals.append(W[i])
        c, v = np.concatenate(cols), np.concatenate(vals)
        keep = c >= 0
        return c[keep], v[keep]

    def fix_inputs(self, x0: ArrayLike, us: ArrayLike, ws: ArrayLike | None = None) -> MILPModel:
        """The model with its inputs pinned to ``(x0, us, ws)`` (column bounds lo = hi)."""
        cols, vals = self.input_values(x0, us, ws)
        lo, hi = np.array(self.model.col_lower), np.array(self.model.col_upper)
        lo[cols] = vals
        hi[cols] = vals
        return self.model.with_col_bounds(lo, hi)

    def assignment(self, x0: ArrayLike, us: ArrayLike, ws: ArrayLike | None = None) -> FloatArray:
        """The full column vector of the trajectory from ``(x0, us, ws)``, by a forward pass.

        Feasible for the model whenever the inputs lie in their boxes (every bound is
        sound); handy as a warm start. Shape ``(n_cols,)``.
        """
        x, U, W = self._inputs(x0, us, ws)
        values: dict[Node, FloatArray] = {("x", 0): x}
        for i in range(self.horizon):
            values[("u", i)] = U[i]
            values[("w", i)] = W[i]
        out = self.graph.evaluate(values)
        col = np.zeros(self.model.n_cols)

        def put(cols: NDArray[np.intp], v: FloatArray) -> None:
            have = cols >= 0
            col[cols[have]] = v[have]

        for node, v in out.items():
            kind = node[0]
            if kind == "x":
                put(self.map.columns("x", node[1]), v)
            elif kind in ("u", "w"):
                put(self.map.columns(kind, node[1]), v)
            elif kind == "z":
                put(self.map.columns("pre", node[1], node[2]), v)
                put(self.map.columns("delta", node[1], node[2]), (v > 0).astype(np.float64))
            elif kind == "a":
                put(self.map.columns("post", node[1], node[2]), v)
        return col

    # ------------------------------------------------------------------ reading solutions
    def states(self, x: ArrayLike) -> FloatArray:
        """The encoded states ``x_0..x_N`` of a solution, shape ``(N + 1, n_x)``."""
        return np.stack([self.map.value(x, "x", k) for k in range(self.horizon + 1)])

    def inputs(self, x: ArrayLike) -> tuple[FloatArray, FloatArray, FloatArray]:
        """``(x0, us, ws)`` of a solution: shapes ``(n_x,)``, ``(N, n_u)``, ``(N, n_u)``."""
        x0 = self.map.value(x, "x", 0)
        us = np.stack([self.map.value(x, "u", i) for i in range(self.horizon)])
        ws = np.stack([self.map.value(x, "w", i) for i in range(self.horizon)])
        return x0, us, ws

    def simulate(self, x: ArrayLike) -> FloatArray:
        """Re-simulate a solution's inputs with ``NNDM.rollout``: states ``(N + 1, n_x)``."""
        x0, us, ws = self.inputs(x)
        return self.dyn.rollout(x0, us, ws)

    def state_error(self, x: ArrayLike, upto: int | None = None) -> float:
        """Largest ``|encoded - simulated|`` over the states ``x_0..x_upto`` of a solution.

        The simulation is ``NNDM.rollout`` (hence ``net.forward``) on the solution's own
        inputs: an exact encoding reproduces it up to solver tolerances.
        """
        upto = self.horizon if upto is None else self._step(upto, self.horizon, "upto")
        diff = np.abs(self.states(x)[: upto + 1] - self.simulate(x)[: upto + 1])
        return float(diff.max())

    # ------------------------------------------------------------------ variants and emitters
    def relaxed(self) -> Encoding:
        """The LP (triangle) relaxation: the same encoding with every binary in [0, 1]."""
        return replace(self, model=self.model.relax())

    def to_highs(self, options: Mapping[str, Any] | None = None) -> HighsSolver:
        """A :class:`~milpreach.solvers.highs.HighsSolver` built once from :attr:`model`."""
        return HighsSolver(self.model, options)

    def to_scipy(self) -> dict[str, Any]:
        """Keyword arguments for ``scipy.optimize.milp`` (objective :attr:`model.c`)."""
        return self.model.to_scipy()

    def to_cvxpy(self) -> tuple[dict[str, Any], list[Any]]:
        """The encoding as cvxpy objects to compose with your own problem.

        Returns
        -------
        variables : dict
            ``"columns"``: the expression of all columns; ``"x"``: list of ``x_0..x_N``
            expressions ``(n_x,)``; ``"u"``, ``"w"``: lists of ``(n_u,)`` expressions
            (``"w"`` is empty without perturbation columns).
        constraints : list of cvxpy.Constraint

        Examples
        --------
        >>> import cvxpy as cp  # doctest: +SKIP
        >>> v, cons = enc.to_cvxpy()  # doctest: +SKIP
        >>> cp.Problem(cp.Maximize(v["x"][1][0]), cons).solve(solver="HIGHS")  # doctest: +SKIP
        """
        xall, constraints = self.model.to_cvxpy()
        variables: dict[str, Any] = {"columns": xall}
        variables["x"] = [xall[self.map.columns("x", k)] for k in range(self.horizon + 1)]
        variables["u"] = [xall[self.map.columns("u", i)] for i in range(self.horizon)]
        variables["w"] = [xall[self.map.columns("w", i)] for i in range(self.horizon)] if self.eps is not None else []
        return variables, constraints

    def __repr__(self) -> str:
        s = self.stats
        return (
            f"Encoding(horizon={self.horizon}, bounds={s.bounds!r}, cols={s.n_cols}, rows={s.n_rows}, "
            f"binaries={s.n_binaries}, stable={s.n_active + s.n_inactive}/{s.n_relu})"
        )


# ---------------------------------------------------------------------- bounds
def _meet(a: Box, b_lo: FloatArray, b_hi: FloatArray) -> Box:
    """Intersection of two sound boxes of one quantity (rounding can cross them: keep valid)."""
    lo, hi = np.maximum(a.lower, b_lo), np.minimum(a.upper, b_hi)
    return Box._trusted(np.minimum(lo, hi), np.maximum(lo, hi))


def _net_controls(controls: Sequence[Box], eps: FloatArray | None) -> list[Box]:
    """Boxes of the network's control input ``u_i + w_i``."""
    if eps is None:
        return list(controls)
    return [Box._trusted(U.lower - eps, U.upper + eps) for U in controls]


def _crown_bounds(
    graph: HorizonGraph, bounds: dict[Node, Box], x0: Box, net_controls: list[Box], final_state: bool = True
) -> dict[Node, Box]:
    """IBP boxes tightened by per-step and recursion reach (states) and CROWN (pre-activations).

    Without ``final_state`` the box of ``x_N`` stays IBP's: no pre-activation depends on it,
    so an encoding that needs no column bound for ``x_N`` skips its reach (all of it at N = 1).
    """
    dyn, N = graph.dyn, graph.horizon
    last = N if final_state else N - 1
    per = reach_boxes(dyn, x0, net_controls[:last], "per-step").boxes if last else ()
    rec = reach_boxes(dyn, x0, net_controls[:last], "recursion").boxes if last else ()
    for i in range(1, last + 1):
        s = _meet(bounds[("x", i)], per[i - 1].lower, per[i - 1].upper)
        bounds[("x", i)] = _meet(s, rec[i - 1].lower, rec[i - 1].upper)
    if dyn.net.n_layers > 1:
        lo = np.stack([np.concatenate([bounds[("x", i)].lower, net_controls[i].lower]) for i in range(N)])
        hi = np.stack([np.concatenate([bounds[("x", i)].upper, net_controls[i].upper]) for i in range(N)])
        pre, _, _ = crown_preactivations(dyn.net, lo, hi, output=False)
        for layer, (plo, phi) in enumerate(pre):
            for i in range(N):
                bounds[("z", i, layer)] = _meet(bounds[("z", i, layer)], plo[i], phi[i])
    return bounds


def _unrolled_bounds(graph: HorizonGraph, inputs: dict[Node, Box], bounds: dict[Node, Box]) -> dict[Node, Box]:
    try:
        module = importlib.import_module("milpreach.bounds.unrolled")
        fn = module.graph_crown_preactivations
    except (ImportError, AttributeError):
        raise ValidationError(
            'bounds="unrolled" needs milpreach.bounds.unrolled.graph_crown_preactivations, which this '
            'installation does not have; use bounds="crown".'
        ) from None
    for node, box in fn(graph, inputs).items():
        if node in bounds:
            bounds[node] = _meet(bounds[node], box.lower, box.upper)
    return bounds


def _custom_bounds(graph: HorizonGraph, given: Mapping[Any, Any], bounds: dict[Node, Box]) -> dict[Node, Box]:
    for node, value in given.items():
        if node not in bounds or node == ("x", 0):
            raise ValidationError(
                f"`bounds` has an entry for {node!r}; expected pre-activation nodes ('z', step, layer) or "
                "state nodes ('x', step >= 1)."
            )
        lo, hi = (value.lower, value.upper) if isinstance(value, Box) else value
        lo = np.asarray(lo, dtype=np.float64)
        hi = np.asarray(hi, dtype=np.float64)
        dim = graph.dim(node)
        if lo.shape != (dim,) or hi.shape != (dim,):
            raise ShapeError(f"`bounds[{node!r}]` has shapes {lo.shape}, {hi.shape}; expected ({dim},) each.")
        if np.isnan(lo).any() or np.isnan(hi).any():
            raise ValidationError(f"`bounds[{node!r}]` holds NaN.")
        bounds[node] = Box._trusted(np.maximum(bounds[node].lower, lo), np.minimum(bounds[node].upper, hi))
    return bounds


def _node_bounds(
    graph: HorizonGraph,
    method: Any,
    x0: Box,
    controls: list[Box],
    eps: FloatArray | None,
    final_state: bool = True,
) -> tuple[dict[Node, Box], str]:
    inputs = graph.input_boxes(x0, controls, eps)
    ibp = graph.interval_bounds(inputs)
    bounds = {n: b for n, b in ibp.items() if graph.op(n) == "affine"}
    bounds[("x", 0)] = x0
    if isinstance(method, Mapping):
        return _custom_bounds(graph, method, bounds), "custom"
    if method == "ibp":
        return bounds, "ibp"
    net_controls = _net_controls(controls, eps)
    bounds = _crown_bounds(graph, bounds, x0, net_controls, final_state)
    if method == "unrolled":
        bounds = _unrolled_bounds(graph, inputs, bounds)
    return bounds, str(method)


# ---------------------------------------------------------------------- building
class _Builder:
    """Accumulates columns and COO rows; can push what it has to a live HiGHS LP (OBBT)."""

    def __init__(self) -> None:
        self.lo: list[FloatArray] = []
        self.hi: list[FloatArray] = []
        self.integer: list[NDArray[np.int8]] = []
        self.meta: list[tuple[NDArray[np.intp], int, int, str]] = []  # (neurons, step, layer, role)
        self.n_cols = 0
        self.rows: list[NDArray[np.intp]] = []
        self.cols: list[NDArray[np.intp]] = []
        self.vals: list[FloatArray] = []
        self.row_lo: list[FloatArray] = []
        self.row_hi: list[FloatArray] = []
        self.n_rows = 0
        self._pushed_cols = 0
        self._pushed_rows = 0
        self._pushed_parts = (0, 0)  # (column parts, row parts) already pushed

    def add_cols(
        self,
        lo: FloatArray,
        hi: FloatArray,
        step: int,
        layer: int,
        role: str,
        neurons: NDArray[np.intp] | None = None,
        integer: bool = False,
    ) -> NDArray[np.intp]:
        k = lo.size
        idx = np.arange(self.n_cols, self.n_cols + k)
        self.lo.append(np.array(lo, dtype=np.float64))  # copies: OBBT tightens them in place
        self.hi.append(np.array(hi, dtype=np.float64))
        self.integer.append(np.full(k, 1 if integer else 0, dtype=np.int8))
        self.meta.append((np.arange(k) if neurons is None else neurons, step, layer, role))
        self.n_cols += k
        return idx

    def add_rows(
        self, rows: NDArray[np.intp], cols: NDArray[np.intp], vals: FloatArray, lo: FloatArray, hi: FloatArray
    ) -> None:
        self.rows.append(rows + self.n_rows)
        self.cols.append(cols)
        self.vals.append(vals)
        self.row_lo.append(lo)
        self.row_hi.append(hi)
        self.n_rows += lo.size

    def set_col_bounds(self, cols: NDArray[np.intp], lo: FloatArray, hi: FloatArray) -> None:
        """Tighten columns already added (used by OBBT before the LP sees them again)."""
        starts = np.cumsum([0] + [a.size for a in self.lo])
        for c, a, b in zip(cols, lo, hi, strict=True):
            part = int(np.searchsorted(starts, c, side="right") - 1)
            self.lo[part][c - starts[part]] = a
            self.hi[part][c - starts[part]] = b

    def push(self, h: highspy.Highs) -> None:
        """Add the columns and rows not yet in ``h`` (all continuous: an LP relaxation)."""
        cpart, rpart = self._pushed_parts
        if len(self.lo) > cpart:
            lo = np.concatenate(self.lo[cpart:])
            hi = np.concatenate(self.hi[cpart:])
            h.addVars(lo.size, lo, hi)
        if len(self.row_lo) > rpart:
            r = np.concatenate(self.rows[rpart:]) - self._pushed_rows
            c = np.concatenate(self.cols[rpart:])
            v = np.concatenate(self.vals[rpart:])
            rlo = np.concatenate(self.row_lo[rpart:])
            rhi = np.concatenate(self.row_hi[rpart:])
            M = sp.csr_array((v, (r, c)), shape=(rlo.size, self.n_cols))
            M.sum_duplicates()
            M.sort_indices()
            h.addRows(
                rlo.size, rlo, rhi, int(M.nnz), M.indptr[:-1].astype(np.int32), M.indices.astype(np.int32), M.data
            )
            self._pushed_rows = self.n_rows
        self._pushed_parts = (len(self.lo), len(self.row_lo))

    def model(self) -> MILPModel:
        n, m = self.n_cols, self.n_rows
        empty_i = np.zeros(0, dtype=np.intp)
        r = np.concatenate(self.rows) if self.rows else empty_i
        c = np.concatenate(self.cols) if self.cols else empty_i
        v = np.concatenate(self.vals) if self.vals else np.zeros(0)
        A = sp.csr_array((v, (r, c)), shape=(m, n))
        return MILPModel(
            np.zeros(n),
            A,
            np.concatenate(self.row_lo) if self.row_lo else np.zeros(0),
            np.concatenate(self.row_hi) if self.row_hi else np.zeros(0),
            np.concatenate(self.lo),
            np.concatenate(self.hi),
            np.concatenate(self.integer),
        )

    def encoding_map(self, index: dict[tuple[str, int, int], NDArray[np.intp]]) -> EncodingMap:
        neurons = np.concatenate([m[0] for m in self.meta]).astype(np.intp)
        step = np.concatenate([np.full(m[0].size, m[1]) for m in self.meta]).astype(np.intp)
        layer = np.concatenate([np.full(m[0].size, m[2]) for m in self.meta]).astype(np.intp)
        role = np.concatenate([np.full(m[0].size, m[3], dtype="<U5") for m in self.meta])
        frozen = {k: readonly(v) for k, v in index.items()}  # type: ignore[arg-type]
        return EncodingMap(readonly(step), readonly(layer), readonly(neurons), role, frozen)  # type: ignore[arg-type]


def _affine_rows(
    graph: HorizonGraph, node: Node, out_cols: NDArray[np.intp], col_of: dict[Node, NDArray[np.intp]]
) -> tuple[NDArray[np.intp], NDArray[np.intp], FloatArray, FloatArray]:
    r"""COO of :math:`v - \sum_p W_p p = b` for affine node ``v`` (constant-zero inputs dropped)."""
    m = graph.dim(node)
    rows = [np.arange(m)]
    cols = [out_cols]
    vals = [np.ones(m)]
    for p, W in graph.in_edges(node):
        pc = col_of[p]
        have = np.flatnonzero(pc >= 0)
        if have.size == 0:
            continue
        Wk = np.asarray(W)[:, have]
        r, k = np.nonzero(Wk)
        rows.append(r)
        cols.append(pc[have][k])
        vals.append(-Wk[r, k])
    b = np.asarray(graph.bias(node), dtype=np.float64)
    return np.concatenate(rows), np.concatenate(cols), np.concatenate(vals), b


def _obbt_tighten(
    h: highspy.Highs, cols: NDArray[np.intp], lo: FloatArray, hi: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """Min and max each column over the LP in ``h``; keep whichever bound is tighter."""
    lo, hi = lo.copy(), hi.copy()
    for j, c in enumerate(cols):
        for sign in (1.0, -1.0):
            h.changeColCost(int(c), sign)
            h.run()
            if h.getModelStatus() == highspy.HighsModelStatus.kOptimal:
                v = sign * h.getInfo().objective_function_value
                # Pad by the LP tolerances so a dual-feasibility error cannot cut a true value.
                pad = 1e-7 * (1.0 + abs(v))
                if sign > 0:
                    lo[j] = max(lo[j], v - pad)
                else:
                    hi[j] = min(hi[j], v + pad)
            h.changeColCost(int(c), 0.0)
        if lo[j] > hi[j]:
            lo[j] = hi[j] = (lo[j] + hi[j]) / 2.0
        h.changeColBounds(int(c), float(lo[j]), float(hi[j]))
    return lo, hi


def _check_horizon_inputs(dyn: Any, horizon: Any, x0: Any, controls: Any) -> tuple[int, Box, list[Box]]:
    """The validated ``(N, x0 box, one control box per step)`` of an encoder's public inputs."""
    if not isinstance(dyn, NNDM):
        raise TypeError(f"`dyn` must be an NNDM; got {type(dyn).__name__}.")
    N = check_positive_int("horizon", horizon)
    box0 = _check_box("x0", x0, dyn.state_dim)
    nu = dyn.control_dim
    if isinstance(controls, Box):
        return N, box0, [_check_box("controls", controls, nu)] * N
    ctrl = [_check_box(f"controls[{i}]", b, nu) for i, b in enumerate(list(controls))]
    if len(ctrl) != N:
        raise ShapeError(f"`controls` has {len(ctrl)} boxes; expected {N} (one per step) or a single Box.")
    return N, box0, ctrl


def _check_bounds_choice(bounds: Any) -> None:
    """``bounds`` is a name of :data:`BOUND_METHODS` or a mapping of node boxes."""
    if not (isinstance(bounds, Mapping) or (isinstance(bounds, str) and bounds in BOUND_METHODS)):
        raise ValidationError(f"`bounds` must be one of {list(BOUND_METHODS)} or a mapping; got {bounds!r}.")


def _check_box(name: str, box: Any, dim: int) -> Box:
    if not isinstance(box, Box):
        arr = as_float_array(name, box)
        if arr.ndim != 1:
            raise ShapeError(f"`{name}` must be a Box or a point of shape ({dim},); got shape {arr.shape}.")
        box = Box.point(arr) if np.all(np.isfinite(arr)) else None
        if box is None:
            raise ValidationError(
                f"`{name}` must be bounded (finite); got {arr.tolist()}. The big-M encoding needs finite boxes."
            )
    if box.is_batch:
        raise ShapeError(f"`{name}` must be a single Box; got a batch of {box.batch_size}.")
    if box.dim != dim:
        raise ShapeError(f"`{name}` has dimension {box.dim}; expected {dim}.")
    if not (np.all(np.isfinite(box.lower)) and np.all(np.isfinite(box.upper))):
        raise ValidationError(
            f"`{name}` must be bounded (finite); got [{box.lower.tolist()}, {box.upper.tolist()}]. "
            "The big-M encoding needs finite boxes."
        )
    return box


def encode(
    dyn: NNDM,
    horizon: int,
    x0: Box | ArrayLike,
    controls: Box | Sequence[Box],
    eps: float | ArrayLike | None = None,
    bounds: str | Mapping[Node, Any] = "crown",
    *,
    big_m_limit: float = DEFAULT_BIG_M_LIMIT,
) -> Encoding:
    r"""Encode ``dyn`` unrolled over ``horizon`` steps as a big-M MILP.

    The NNDM is lowered by :func:`~milpreach.core.graph.build_graph` and the encoder walks
    ``HorizonGraph.order``: inputs become columns, affine nodes equality rows, ReLU
    nodes the big-M formulation below (stable neurons get no binary):

    .. math::
        l \ge 0:\; z = \hat z; \qquad u \le 0:\; z = 0; \qquad
        l < 0 < u:\; z \ge 0,\; z \ge \hat z,\; z \le u\,\delta,\;
        z \le \hat z - l\,(1-\delta),\; \delta \in \{0, 1\}.

    Parameters
    ----------
    dyn : NNDM
    horizon : int
        ``N >= 1``.
    x0 : Box or array_like, shape ``(n_x,)``
        Initial state set (a point is a degenerate box). Must be finite.
    controls : Box or sequence of Box
        ``U_i`` (one box for every step, or ``N`` boxes). With ``eps=None`` the box that
        ``u_i + w_i`` ranges over (``w_i`` is 0 and has no columns); with ``eps`` the box
        of ``u_i`` alone.
    eps : float or array_like, shape ``(n_u,)``, optional
        With a value, ``w_i \in [-eps, eps]`` are separate columns (the MPC adversary
        needs ``u`` and ``w`` apart).
    bounds : {"ibp", "crown", "unrolled", "obbt"} or mapping
        Pre-activation bounds (the big-M constants). ``"ibp"``: interval arithmetic over
        the graph. ``"crown"``: CROWN per step over state boxes from the per-step and
        recursion reach (intersected with IBP). ``"unrolled"``: additionally intersected
        with the one-shot CROWN of the whole horizon graph. ``"obbt"``: ``"crown"`` then
        tightened layer by layer by LP (HiGHS): min and max of each unstable
        pre-activation over the LP relaxation built so far. A mapping of node
        (``("z", i, l)`` or ``("x", i)``) to a Box or ``(lower, upper)`` supplies
        bounds you computed yourself; they must be sound (they are intersected with IBP).
    big_m_limit : float
        Largest allowed big-M constant (default 1e6).

    Returns
    -------
    Encoding

    Raises
    ------
    BigMError
        When a big-M constant is not finite or exceeds ``big_m_limit``.

    References
    ----------
    Tjeng, Xiao, Tedrake, "Evaluating Robustness of Neural Networks with Mixed Integer
    Programming", ICLR 2019; Ceccon et al., "OMLT: Optimization & Machine Learning
    Toolkit", JMLR 2022 (big-M ReLU formulation).
    """
    N, box0, ctrl = _check_horizon_inputs(dyn, horizon, x0, controls)
    nu = dyn.control_dim
    epsv: FloatArray | None = None
    if eps is not None:
        e = as_float_array("eps", eps)
        if not np.all(np.isfinite(e)) or np.any(e < 0):
            raise ValidationError(f"`eps` must be a finite number >= 0; got {e.item() if e.ndim == 0 else e.tolist()}.")
        try:
            epsv = readonly(np.broadcast_to(e, (nu,)).copy())
        except ValueError:
            raise ShapeError(f"`eps` has shape {e.shape}; expected a scalar or ({nu},).") from None
    _check_bounds_choice(bounds)
    limit = check_positive_float("big_m_limit", big_m_limit)

    t0 = time.perf_counter()
    graph = _unrolled_graph(dyn, N)
    node_bounds, method_name = _node_bounds(graph, bounds, box0, ctrl, epsv)
    t_bounds = time.perf_counter() - t0

    b = _Builder()
    col_of: dict[Node, NDArray[np.intp]] = {}
    index: dict[tuple[str, int, int], NDArray[np.intp]] = {}
    lp: highspy.Highs | None = None
    if bounds == "obbt":
        lp = new_highs()
        # Only costs change between OBBT solves, so the basis stays primal feasible: primal simplex.
        lp.setOptionValue("simplex_strategy", 4)
    layers: list[tuple[int, int, int, int, int]] = []
    for node in graph.order:
        op = graph.op(node)
        kind = node[0]
        if op == "input":
            step = node[1]
            if kind == "x":
                cols = b.add_cols(box0.lower, box0.upper, 0, _NO_LAYER, "x")
                index[("x", 0, _NO_LAYER)] = cols
            elif kind == "u":
                cols = b.add_cols(ctrl[step].lower, ctrl[step].upper, step, _NO_LAYER, "u")
                index[("u", step, _NO_LAYER)] = cols
            else:
                if epsv is None:
                    cols = np.full(nu, -1, dtype=np.intp)
                else:
                    cols = b.add_cols(-epsv, epsv, step, _NO_LAYER, "w")
                index[("w", step, _NO_LAYER)] = cols
            col_of[node] = cols
        elif op == "affine":
            box = node_bounds[node]
            if kind == "z":
                step, layer = node[1], node[2]
                cols = b.add_cols(box.lower, box.upper, step, layer, "pre")
                index[("pre", step, layer)] = cols
            else:
                step = node[1]
                cols = b.add_cols(box.lower, box.upper, step, _NO_LAYER, "x")
                index[("x", step, _NO_LAYER)] = cols
            r, c, v, rhs = _affine_rows(graph, node, cols, col_of)
            b.add_rows(r, c, v, rhs, rhs)
            col_of[node] = cols
        else:  # relu
            step, layer = node[1], node[2]
            src = graph.relu_input(node)
            pre_cols = col_of[src]
            box = node_bounds[src]
            lo, hi = np.array(box.lower), np.array(box.upper)
            if lp is not None:
                unstable = np.flatnonzero((lo < 0) & (hi > 0))
                if unstable.size:
                    b.push(lp)
                    tl, th = _obbt_tighten(lp, pre_cols[unstable], lo[unstable], hi[unstable])
                    lo[unstable], hi[unstable] = tl, th
                    b.set_col_bounds(pre_cols[unstable], tl, th)
                    node_bounds[src] = Box._trusted(lo, hi)
            split = split_neurons(lo, hi, limit=limit, where=f"step {step}, layer {layer}")
            post = np.full(lo.size, -1, dtype=np.intp)
            delta = np.full(lo.size, -1, dtype=np.intp)
            post[split.active] = pre_cols[split.active]
            k = split.unstable
            if k.size:
                post[k] = b.add_cols(np.zeros(k.size), hi[k], step, layer, "post", neurons=k)
                delta[k] = b.add_cols(np.zeros(k.size), np.ones(k.size), step, layer, "delta", neurons=k, integer=True)
                r, c, v, rl, rh = bigm_rows(pre_cols[k], post[k], delta[k], lo[k], hi[k])
                b.add_rows(r, c, v, rl, rh)
            index[("post", step, layer)] = post
            index[("delta", step, layer)] = delta
            col_of[node] = post
            layers.append((step, layer, int(split.active.size), int(split.inactive.size), int(k.size)))
    model = b.model()
    emap = b.encoding_map(index)
    t_build = time.perf_counter() - t0 - t_bounds
    stats = EncodingStats(
        n_cols=model.n_cols,
        n_rows=model.n_rows,
        n_binaries=model.n_integer,
        n_relu=sum(a + i + u for _, _, a, i, u in layers),
        n_active=sum(a for _, _, a, _, _ in layers),
        n_inactive=sum(i for _, _, _, i, _ in layers),
        n_unstable=sum(u for _, _, _, _, u in layers),
        layers=tuple(layers),
        bounds=method_name,
        bounds_time=t_bounds,
        build_time=t_build,
    )
    return Encoding(
        dyn=dyn,
        horizon=N,
        graph=graph,
        model=model,
        map=emap,
        x0=box0,
        controls=tuple(ctrl),
        eps=epsv,
        node_bounds=node_bounds,
        stats=stats,
    )
