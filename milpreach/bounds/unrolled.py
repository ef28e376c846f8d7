"""One-shot CROWN over the NNDM unrolled as a horizon graph (``reach(method="unrolled")``).

Backward linear bound propagation on the DAG of :class:`~milpreach.core.graph.HorizonGraph`, from
any node to the graph inputs; its pre-activation bounds double as the MILP's big-M constants.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

from milpreach.bounds.crown import Relaxation, crown_preactivations, relu_back, relu_relaxation
from milpreach.bounds.linear import LinearBounds
from milpreach.bounds.recursion import ReachResult, _reach_per_step, _reach_recursion
from milpreach.core.errors import ShapeError, ValidationError
from milpreach.core.graph import HorizonGraph, Node, build_graph
from milpreach.core.nndm import NNDM
from milpreach.core.sets import Box
from milpreach.core.validation import FloatArray, readonly

__all__ = ["GraphBounds", "graph_crown", "graph_crown_preactivations", "reach_unrolled"]


class GraphBounds(NamedTuple):
    r"""Linear bounds of one graph node in the graph inputs.

    .. math::
        \sum_p \underline A_p\, p + \underline b \;\le\; v \;\le\; \sum_p \overline A_p\, p + \overline b
        \quad \text{for every input assignment in the input boxes,}

    the sums running over the input nodes ``p``. A named tuple, so it unpacks as
    ``A_lo, b_lo, A_up, b_up = graph_crown(...)``.

    Attributes
    ----------
    lower_A, upper_A : dict of Node to ndarray
        Per input node, shape ``(m, dim(p))``, or ``(batch, m, dim(p))`` for batched boxes.
        Every input node has an entry (zero when the target does not depend on it).
    lower_b, upper_b : ndarray, shape ``(m,)`` or ``(batch, m)``
    """

    lower_A: dict[Node, FloatArray]
    lower_b: FloatArray
    upper_A: dict[Node, FloatArray]
    upper_b: FloatArray

    def box(self, input_boxes: Mapping[Node, Box]) -> Box:
        r"""Concretize over the input boxes: :math:`\sum_p A_p c_p \pm |A_p| r_p + b`."""
        lo = np.array(self.lower_b, dtype=np.float64)
        hi = np.array(self.upper_b, dtype=np.float64)
        for p, A in self.lower_A.items():
            c, r = input_boxes[p].center, input_boxes[p].radius
            lo = lo + np.einsum("...mn,...n->...m", A, c) - np.einsum("...mn,...n->...m", np.abs(A), r)
            B = self.upper_A[p]
            hi = hi + np.einsum("...mn,...n->...m", B, c) + np.einsum("...mn,...n->...m", np.abs(B), r)
        return Box._trusted(np.minimum(lo, hi), np.maximum(lo, hi))


# ---------------------------------------------------------------------- internals
# Every array below carries a leading batch axis (size 1 for single boxes); the public
# functions add it on entry and drop it on exit.
_Centers = dict[Node, tuple[FloatArray, FloatArray]]
_Coeffs = dict[Node, FloatArray]


def _prepare(graph: Any, input_boxes: Any) -> tuple[_Centers, int, bool]:
    """Validate the input boxes; return their (center, radius), batch size and single flag."""
    if not isinstance(graph, HorizonGraph):
        raise TypeError(
            f"`graph` must be a HorizonGraph (see milpreach.core.graph.build_graph); got {type(graph).__name__}."
        )
    if not isinstance(input_boxes, Mapping):
        raise TypeError(
            f"`input_boxes` must be a mapping from input node to Box (see HorizonGraph.input_boxes); "
            f"got {type(input_boxes).__name__}."
        )
    sizes = set()
    for p in graph.inputs:
        if p not in input_boxes:
            raise ValidationError(f"`input_boxes` has no box for input node {p!r}; expected one per graph input.")
        box = input_boxes[p]
        if not isinstance(box, Box):
            raise TypeError(f"`input_boxes[{p!r}]` must be a milpreach Box; got {type(box).__name__}.")
        if box.dim != graph.dim(p):
            raise ShapeError(f"`input_boxes[{p!r}]` has dimension {box.dim}; expected {graph.dim(p)}.")
        if box.is_batch:
            sizes.add(box.batch_size)
    if len(sizes) > 1:
        raise ShapeError(f"batched `input_boxes` must share one batch size; got sizes {sorted(sizes)}.")
    batch = sizes.pop() if sizes else 1
    centers: _Centers = {}
    for p in graph.inputs:
        box = input_boxes[p]
        c = np.broadcast_to(np.atleast_2d(box.center), (batch, box.dim))
        r = np.broadcast_to(np.atleast_2d(box.radius), (batch, box.dim))
        centers[p] = (c, r)
    return centers, batch, batch == 1 and not any(input_boxes[p].is_batch for p in graph.inputs)


@dataclass(frozen=True, eq=False)
class _Plan:
    """The graph flattened into plain dicts once, so the backward passes do no graph lookups."""

    graph: HorizonGraph
    position: dict[Node, int]
    op: dict[Node, str]
    bias: dict[Node, FloatArray]
    edges: dict[Node, list[tuple[Node, FloatArray]]]
    relu_input: dict[Node, Node]

    @classmethod
    def of(cls, graph: HorizonGraph) -> _Plan:
        op = {n: graph.op(n) for n in graph.order}
        return cls(
            graph,
            {n: i for i, n in enumerate(graph.order)},
            op,
            {n: graph.bias(n) for n in graph.order if op[n] == "affine"},
            {n: list(graph.in_edges(n)) for n in graph.order if op[n] == "affine"},
            {n: graph.relu_input(n) for n in graph.order if op[n] == "relu"},
        )


def _accumulate(store: _Coeffs, node: Node, M: FloatArray) -> None:
    # Never ``+=``: the first matrix stored may be a broadcast (read-only) view.
    store[node] = store[node] + M if node in store else M


def _backward(
    plan: _Plan, target: Node, relax: Mapping[Node, Relaxation], batch: int
) -> tuple[_Coeffs, FloatArray, _Coeffs, FloatArray]:
    r"""Back-substitute the identity at ``target`` down to the graph inputs.

    Visiting nodes in reverse topological order guarantees that a node's coefficient has
    received the contribution of every successor before it is split by sign (``x_i`` feeds
    both ``z_{i,0}`` and the skip connection of ``x_{i+1}``). ``relax`` maps each
    pre-activation node ``("z", i, l)`` to its ReLU relaxation. Returns the coefficients
    of every input node, each ``(batch, m, dim)``, and the biases ``(batch, m)``.

    The lower and the upper bound travel stacked in one array ``(2, batch, m, dim)`` as
    upper bounds (index 0 of the negation, 1 of the node itself), so that each affine edge
    is a single matrix product and each ReLU one :func:`~milpreach.bounds.crown.relu_back`.
    """
    graph = plan.graph
    m = graph.dim(target)
    eye = np.eye(m)
    lam: _Coeffs = {target: np.broadcast_to(np.stack([-eye, eye])[:, None], (2, batch, m, m))}
    bias = np.zeros((2, batch, m))
    out: _Coeffs = {}
    for node in reversed(graph.order[: plan.position[target] + 1]):
        if node not in lam:
            continue
        L = lam.pop(node)
        op = plan.op[node]
        if op == "input":
            out[node] = L
        elif op == "affine":
            # Broadcast matmul, not one flattened GEMM: numpy runs the small per-box products
            # itself, which is faster than multi-threaded BLAS on a busy machine.
            bias = bias + L @ plan.bias[node]
            for p, W in plan.edges[node]:
                _accumulate(lam, p, L @ W)
        else:
            z = plan.relu_input[node]
            new, bias = relu_back(L, bias, relax[z])
            _accumulate(lam, z, new)
    A_lo: _Coeffs = {}
    A_up: _Coeffs = {}
    for p in graph.inputs:
        C = out[p] if p in out else np.zeros((2, batch, m, graph.dim(p)))
        A_lo[p], A_up[p] = -C[0], C[1]
    return A_lo, -bias[0], A_up, bias[1]


def _concretize(
    centers: _Centers, A_lo: _Coeffs, b_lo: FloatArray, A_up: _Coeffs, b_up: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """Min of the lower and max of the upper linear bound over the input boxes, ``(batch, m)``."""
    lo, hi = b_lo.copy(), b_up.copy()
    for p, (c, r) in centers.items():
        lo += np.einsum("bmn,bn->bm", A_lo[p], c) - np.einsum("bmn,bn->bm", np.abs(A_lo[p]), r)
        hi += np.einsum("bmn,bn->bm", A_up[p], c) + np.einsum("bmn,bn->bm", np.abs(A_up[p]), r)
    return lo, hi


def _preactivations(
    plan: _Plan, centers: _Centers, batch: int
) -> tuple[dict[Node, tuple[FloatArray, FloatArray]], dict[Node, Relaxation]]:
    """CROWN bounds of every pre-activation node, in topological order, and their relaxations.

    Each bound is a full backward pass from the pre-activation node to the graph inputs,
    using the relaxations of every earlier ReLU. For the first layer of step 0 the pass
    meets only input nodes, so it is interval arithmetic, which is exact there.
    """
    pre: dict[Node, tuple[FloatArray, FloatArray]] = {}
    relax: dict[Node, Relaxation] = {}
    for node in plan.graph.relu_nodes:
        z = plan.relu_input[node]
        lo, hi = _concretize(centers, *_backward(plan, z, relax, batch))
        # Rounding can leave lo a hair above hi when the bound is (near) exact.
        lo, hi = np.minimum(lo, hi), np.maximum(lo, hi)
        pre[z] = (lo, hi)
        relax[z] = relu_relaxation(lo, hi)
    return pre, relax


def _relaxations_from(graph: HorizonGraph, preactivations: Any, batch: int) -> dict[Node, Relaxation]:
    """Relaxations from user-given pre-activation boxes (validated)."""
    if not isinstance(preactivations, Mapping):
        raise TypeError(f"`preactivations` must be a mapping from node to Box; got {type(preactivations).__name__}.")
    relax: dict[Node, Relaxation] = {}
    for node in graph.relu_nodes:
        z = graph.relu_input(node)
        if z not in preactivations:
            raise ValidationError(f"`preactivations` has no box for pre-activation node {z!r}; expected one per ReLU.")
        box = preactivations[z]
        if not isinstance(box, Box) or box.dim != graph.dim(z):
            raise ShapeError(f"`preactivations[{z!r}]` must be a Box of dimension {graph.dim(z)}; got {box!r}.")
        if box.is_batch and box.batch_size != batch:
            raise ShapeError(
                f"`preactivations[{z!r}]` has batch size {box.batch_size}; expected {batch} like the input boxes."
            )
        lo = np.broadcast_to(np.atleast_2d(box.lower), (batch, box.dim))
        hi = np.broadcast_to(np.atleast_2d(box.upper), (batch, box.dim))
        relax[z] = relu_relaxation(lo, hi)
    return relax


def _unbatch(a: FloatArray, single: bool) -> FloatArray:
    return readonly(np.ascontiguousarray(a[0] if single else a))


# ---------------------------------------------------------------------- public
def graph_crown_preactivations(graph: HorizonGraph, input_boxes: Mapping[Node, Box]) -> dict[Node, Box]:
    """CROWN bounds of every pre-activation node of the horizon graph.

    Parameters
    ----------
    graph : HorizonGraph
    input_boxes : mapping of Node to Box
        A box for every input node, e.g. ``graph.input_boxes(x0, controls)``. Boxes may be
        single ``(dim,)`` or batched ``(batch, dim)`` with one shared batch size.

    Returns
    -------
    dict of Node to Box
        Keyed by the pre-activation (affine) node ``("z", i, l)`` that feeds the ReLU
        ``("a", i, l)``, in topological order: every value that node can take lies in the
        box. These are the big-M constants of the MILP encoding.

    Notes
    -----
    Each bound comes from a backward CROWN pass from the node to the graph inputs, through
    every earlier step (not only to the start of its own step), with the relaxations of all
    earlier ReLUs; the lower slopes are the adaptive choice of
    :func:`~milpreach.bounds.crown.relu_relaxation`. No bound is intersected with any
    other method's bound.
    """
    centers, batch, single = _prepare(graph, input_boxes)
    pre, _ = _preactivations(_Plan.of(graph), centers, batch)
    return _boxes_of(pre, single)


def graph_crown(
    graph: HorizonGraph,
    input_boxes: Mapping[Node, Box],
    target: Node,
    preactivations: Mapping[Node, Box] | None = None,
) -> GraphBounds:
    r"""CROWN linear bounds of one graph node in the graph inputs.

    Back-substitution in reverse topological order: an affine node ``v`` passes
    :math:`\Lambda_p \mathrel{+}= \Lambda_v W_{p \to v}` to each predecessor and adds
    :math:`\Lambda_v b_v` to the bias; a ReLU node replaces ``relu`` by its CROWN upper or
    lower line, chosen per entry by the sign of the coefficient, separately for the upper
    and the lower bound (exactly as :func:`~milpreach.bounds.crown.crown`).

    Parameters
    ----------
    graph : HorizonGraph
    input_boxes : mapping of Node to Box
        A box for every input node (``graph.input_boxes(...)``); single or batched.
    target : Node
        Any node of the graph, e.g. ``graph.state(k)``.
    preactivations : mapping of Node to Box, optional
        Bounds of every pre-activation node ``("z", i, l)`` defining the relaxations (e.g.
        tightened by LP). Default: :func:`graph_crown_preactivations`. Soundness needs
        boxes that really contain the pre-activations over ``input_boxes``.

    Returns
    -------
    GraphBounds
        Coefficients per input node, shape ``(m, dim)`` (``(batch, m, dim)`` batched), and
        biases ``(m,)`` / ``(batch, m)``, with ``m = graph.dim(target)``.

    References
    ----------
    Zhang et al., "Efficient Neural Network Robustness Certification with General
    Activation Functions", NeurIPS 2018; Xu et al., "Automatic Perturbation Analysis for
    Scalable Certified Robustness and Beyond" (auto_LiRPA: CROWN on general graphs), 2020.
    """
    centers, batch, single = _prepare(graph, input_boxes)
    if target not in graph.graph:
        raise ValidationError(f"`target` {target!r} is not a node of the graph (horizon {graph.horizon}).")
    plan = _Plan.of(graph)
    if preactivations is None:
        _, relax = _preactivations(plan, centers, batch)
    else:
        relax = _relaxations_from(graph, preactivations, batch)
    A_lo, b_lo, A_up, b_up = _backward(plan, target, relax, batch)
    return GraphBounds(
        {p: _unbatch(A, single) for p, A in A_lo.items()},
        _unbatch(b_lo, single),
        {p: _unbatch(A, single) for p, A in A_up.items()},
        _unbatch(b_up, single),
    )


#: Values of ``reach_unrolled(mode=...)``.
UNROLLED_MODES = ("guarded", "oneshot")

#: The step-wise methods whose relaxations the guarded mode also tries, in order.
GUARD_METHODS = ("recursion", "per-step")

# Relative margin below which two candidate bounds count as equal (rounding noise), so that
# the guarded mode reports only real improvements.
_NOISE = 1e-12


_STEPWISE = {"per-step": _reach_per_step, "recursion": _reach_recursion}


def _stepwise_relaxations(
    dyn: NNDM, x0: Box, controls: list[Box], method: str, batch: int
) -> tuple[dict[Node, tuple[FloatArray, FloatArray]], dict[Node, Relaxation]]:
    """Pre-activation bounds and relaxations a step-wise reach method uses, keyed by graph node.

    ``recursion`` and ``per-step`` both bound step ``j``'s network by CROWN over
    ``R_j x U_j``; they differ in the boxes ``R_j``.
    """
    res = _STEPWISE[method](dyn, x0, controls)
    pre: dict[Node, tuple[FloatArray, FloatArray]] = {}
    relax: dict[Node, Relaxation] = {}
    states = (x0, *res.boxes[:-1])
    for j, (R, U) in enumerate(zip(states, controls, strict=True)):
        dom = Box.product(R, U)
        lo = np.broadcast_to(np.atleast_2d(dom.lower), (batch, dom.dim))
        hi = np.broadcast_to(np.atleast_2d(dom.upper), (batch, dom.dim))
        layers, rel, _ = crown_preactivations(dyn.net, lo, hi, output=False)
        for layer, (bounds, r) in enumerate(zip(layers, rel, strict=True)):
            pre["z", j, layer] = bounds
            relax["z", j, layer] = r
    return pre, relax


def reach_unrolled(dyn: NNDM, x0: Box, controls: list[Box], *, mode: str = "guarded") -> ReachResult:
    r"""Reachable boxes by one-shot CROWN over the unrolled horizon graph.

    For each step ``k`` the state ``x_k`` is bounded by one backward CROWN pass through
    the whole graph of steps ``0..k-1`` (the skip connection ``x + dt f`` included), with
    every pre-activation bound itself from such a pass
    (:func:`graph_crown_preactivations`). Nothing is concretized at intermediate steps.

    Parameters
    ----------
    dyn : NNDM
    x0 : Box
        Initial state box, ``(n_x,)`` or a batch ``(batch, n_x)``.
    controls : list of Box
        The boxes that ``u_i + w_i`` range over, one per step; the graph's ``w_i`` inputs
        are fixed at 0 (their boxes are degenerate).
    mode : {"guarded", "oneshot"}
        ``"oneshot"``: the pure one-shot pass above. ``"guarded"`` (default): also run the
        same one-shot pass with the relaxations that the paper's recursion and the
        per-step method use (each step's network bounded by CROWN over ``R_j x U_j``,
        ``R_j`` that method's box), and keep, output row by output row (and box by box in
        a batch), the candidate whose linear bound concretizes tightest. See Notes.

    Returns
    -------
    ReachResult
        ``method="unrolled"``; ``bounds[k-1]`` bounds ``x_k`` in ``(x_0, u_0..u_{k-1})``
        over ``Box.product(x0, *controls[:k])`` (the zero-width ``w`` columns are dropped,
        which is exact because ``w_i = 0``); ``boxes[k-1]`` is its concretization.
        ``info`` holds:

        - ``"preactivations"``: the one-shot pre-activation boxes, keyed as in
          :func:`graph_crown_preactivations` (never intersected with anything);
        - ``"graph"``: the HorizonGraph;
        - ``"mode"``, and ``"intersected"`` (True in ``"guarded"`` mode: each box is the
          intersection of sound boxes);
        - guarded mode only: ``"oneshot_boxes"`` (the pure one-shot boxes);
          ``"recursion_preactivations"`` and ``"per-step_preactivations"`` (the other
          candidates' pre-activation boxes); ``"rows_from"``: per step, a dict from
          ``"recursion"`` / ``"per-step"`` to ``(lower, upper)``, how many rows that
          candidate supplied because it was tighter beyond a relative ``1e-12``.

    Notes
    -----
    With the *same* relaxations, back-substituting through the graph in one pass is never
    looser than the paper's recursion: the recursion splits the coefficient of every
    intermediate state into :math:`(\cdot)_+` and :math:`(\cdot)_-` and picks each ReLU's
    line per row of the one-step bound, the one-shot pass picks it by the sign of the
    combined coefficient; likewise the recursion over the per-step method's one-step
    bounds is never looser than per-step. The one-shot pass also has tighter
    pre-activation bounds, and it is expected to be never looser overall (Chen, Preciado,
    Fazlyab, "One-shot reachability analysis of neural network dynamical systems", ICRA
    2023). But CROWN is not monotone in its pre-activation bounds: a tighter interval
    :math:`[l, u]` can flip the adaptive lower slope (1 iff :math:`u > -l`) of an unstable
    neuron. On small random NNDMs the pure one-shot box sticks out of the recursion's at
    about 0.6% of the steps and out of the per-step box at about 0.3% (and the recursion
    out of the per-step box at about 0.3%). The guarded mode removes this: its extra
    candidates use exactly the relaxations of those two methods, so the result is never
    looser than the recursion, per-step, or the pure one-shot bound, and it is still a
    valid linear bound because every row is a sound bound on its own. Pre-activation
    bounds themselves are never intersected.
    """
    if mode not in UNROLLED_MODES:
        raise ValidationError(f"`mode` must be one of {list(UNROLLED_MODES)}; got {mode!r}.")
    N = len(controls)
    graph = build_graph(dyn, N)
    inputs = graph.input_boxes(x0, list(controls))
    centers, batch, single = _prepare(graph, inputs)
    plan = _Plan.of(graph)
    pre, relax = _preactivations(plan, centers, batch)
    guarded = mode == "guarded"
    others = {m: _stepwise_relaxations(dyn, x0, list(controls), m, batch) for m in GUARD_METHODS} if guarded else {}
    cols = [("x", 0)]
    boxes: list[Box] = []
    bounds: list[LinearBounds] = []
    oneshot_boxes: list[Box] = []
    rows_from: list[dict[str, tuple[int, int]]] = []
    for k in range(1, N + 1):
        cols.append(("u", k - 1))
        A_lo, b_lo, A_up, b_up = _backward(plan, graph.state(k), relax, batch)
        lo, hi = _concretize(centers, A_lo, b_lo, A_up, b_up)
        if guarded:
            oneshot_boxes.append(Box._trusted(_unbatch(lo, single), _unbatch(np.maximum(lo, hi), single)))
            taken: dict[str, tuple[int, int]] = {}
            for name, (_, other) in others.items():
                C_lo, Cb_lo, C_up, Cb_up = _backward(plan, graph.state(k), other, batch)
                c_lo, c_hi = _concretize(centers, C_lo, Cb_lo, C_up, Cb_up)
                # (batch, n_x): rows where this candidate is tighter beyond rounding noise
                take_lo = c_lo > lo + _NOISE * np.maximum(1.0, np.abs(lo))
                take_up = c_hi < hi - _NOISE * np.maximum(1.0, np.abs(hi))
                taken[name] = (int(take_lo.sum()), int(take_up.sum()))
                A_lo = {p: np.where(take_lo[:, :, None], C_lo[p], A_lo[p]) for p in cols}
                A_up = {p: np.where(take_up[:, :, None], C_up[p], A_up[p]) for p in cols}
                b_lo, b_up = np.where(take_lo, Cb_lo, b_lo), np.where(take_up, Cb_up, b_up)
                lo, hi = np.where(take_lo, c_lo, lo), np.where(take_up, c_hi, hi)
            rows_from.append(taken)
        lA = np.concatenate([A_lo[p] for p in cols], axis=2)
        uA = np.concatenate([A_up[p] for p in cols], axis=2)
        lb = LinearBounds(
            _unbatch(lA, single),
            _unbatch(b_lo, single),
            _unbatch(uA, single),
            _unbatch(b_up, single),
            Box.product(x0, *controls[:k]),
        )
        bounds.append(lb)
        boxes.append(lb.box())
    info: dict[str, Any] = {
        "preactivations": _boxes_of(pre, single),
        "graph": graph,
        "mode": mode,
        "intersected": guarded,
    }
    if guarded:
        info["oneshot_boxes"] = tuple(oneshot_boxes)
        for name, (other_pre, _) in others.items():
            info[f"{name}_preactivations"] = _boxes_of(other_pre, single)
        info["rows_from"] = tuple(rows_from)
    return ReachResult("unrolled", tuple(boxes), tuple(bounds), info=info)


def _boxes_of(pre: Mapping[Node, tuple[FloatArray, FloatArray]], single: bool) -> dict[Node, Box]:
    return {z: Box._trusted(_unbatch(lo, single), _unbatch(hi, single)) for z, (lo, hi) in pre.items()}
