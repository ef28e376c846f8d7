"""The compiler IR: an NNDM unrolled over a horizon as a DAG of affine and ReLU nodes.

Bound methods and encoders walk one :class:`HorizonGraph` in topological order, so the
same lowering serves IBP, unrolled CROWN and the big-M MILP.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from typing import Any

import networkx as nx
import numpy as np

from milpreach.core.errors import ShapeError
from milpreach.core.nndm import NNDM
from milpreach.core.sets import Box
from milpreach.core.validation import FloatArray, check_positive_int, readonly

__all__ = ["HorizonGraph", "Node", "build_graph"]

#: Node keys:
#:   ("x", 0)          input: the initial state, dim n_x
#:   ("u", i)          input: nominal control of step i, dim n_u
#:   ("w", i)          input: perturbation of step i, dim n_u
#:   ("z", i, l)       affine: pre-activation of hidden layer l of step i's network
#:   ("a", i, l)       relu:   relu(("z", i, l))
#:   ("x", i + 1)      affine: x_{i+1} = x_i + dt (W_L a_{i,L-1} + b_L)  (the skip connection)
Node = tuple[Any, ...]


@dataclass(frozen=True, eq=False)
class HorizonGraph:
    r"""An NNDM unrolled over ``horizon`` steps.

    Every non-input node is either ``affine``,
    :math:`v = b + \sum_{p \in \text{pred}(v)} W_{p \to v}\, p`, with the matrix on the
    edge (attribute ``"W"``) and the bias on the node (attribute ``"b"``), or ``relu`` of
    its single predecessor. Node attribute ``"op"`` is ``"input"``, ``"affine"`` or
    ``"relu"``; ``"dim"`` is the node's size.

    Attributes
    ----------
    dyn : NNDM
    horizon : int
    graph : networkx.DiGraph
    order : tuple of Node
        A topological order (inputs first, then step by step, layer by layer).
    """

    dyn: NNDM
    horizon: int
    graph: nx.DiGraph
    order: tuple[Node, ...]

    # -------------------------------------------------------------- navigation
    def op(self, node: Node) -> str:
        """``"input"``, ``"affine"`` or ``"relu"``."""
        return str(self.graph.nodes[node]["op"])

    def dim(self, node: Node) -> int:
        """Size of the vector at ``node``."""
        return int(self.graph.nodes[node]["dim"])

    def bias(self, node: Node) -> FloatArray:
        """Bias of an affine node."""
        return self.graph.nodes[node]["b"]  # type: ignore[no-any-return]

    def in_edges(self, node: Node) -> Iterator[tuple[Node, FloatArray]]:
        """``(predecessor, W)`` for each incoming edge of an affine node, in a fixed order."""
        for p in self.graph.nodes[node]["preds"]:
            yield p, self.graph.edges[p, node]["W"]

    def relu_input(self, node: Node) -> Node:
        """The pre-activation node of a relu node."""
        return self.graph.nodes[node]["preds"][0]  # type: ignore[no-any-return]

    @property
    def inputs(self) -> tuple[Node, ...]:
        """Input nodes: ``("x", 0)``, then ``("u", i)``, ``("w", i)`` for each step."""
        return tuple(n for n in self.order if self.op(n) == "input")

    @property
    def relu_nodes(self) -> tuple[Node, ...]:
        """Every relu node, in topological order."""
        return tuple(n for n in self.order if self.op(n) == "relu")

    def state(self, i: int) -> Node:
        """The node of ``x_i`` (``0 <= i <= horizon``)."""
        return ("x", i)

    def input_boxes(self, x0: Box, controls: list[Box] | None = None, eps: Any = None) -> dict[Node, Box]:
        """Boxes for the input nodes.

        Either ``controls`` (the boxes that ``u_i + w_i`` ranges over: ``u_i`` takes the
        box and ``w_i`` is fixed at 0), or nominal boxes in ``controls`` together with a
        perturbation radius ``eps`` for ``w_i``.
        """
        nu = self.dyn.control_dim
        out: dict[Node, Box] = {("x", 0): x0}
        ctrl = controls or []
        if len(ctrl) != self.horizon:
            raise ShapeError(f"`controls` has {len(ctrl)} boxes; expected {self.horizon} (one per step).")
        w = np.zeros(nu) if eps is None else np.broadcast_to(np.asarray(eps, dtype=np.float64), (nu,))
        for i in range(self.horizon):
            out[("u", i)] = ctrl[i]
            out[("w", i)] = Box._trusted(-w, w)
        return out

    # -------------------------------------------------------------- evaluation
    def evaluate(self, values: Mapping[Node, FloatArray]) -> dict[Node, FloatArray]:
        """Forward pass: ``values`` gives every input (arrays ``(dim,)`` or ``(batch, dim)``)."""
        out: dict[Node, FloatArray] = {}
        for n in self.order:
            op = self.op(n)
            if op == "input":
                out[n] = np.asarray(values[n], dtype=np.float64)
            elif op == "relu":
                out[n] = np.maximum(out[self.relu_input(n)], 0.0)
            else:
                acc = self.bias(n)
                for p, W in self.in_edges(n):
                    acc = acc + out[p] @ W.T
                out[n] = acc
        return out

    def interval_bounds(self, boxes: Mapping[Node, Box]) -> dict[Node, Box]:
        """Interval arithmetic (IBP) over the whole graph, for boxes of every input."""
        out: dict[Node, Box] = {}
        for n in self.order:
            op = self.op(n)
            if op == "input":
                out[n] = boxes[n]
            elif op == "relu":
                src = out[self.relu_input(n)]
                out[n] = Box._trusted(np.maximum(src.lower, 0.0), np.maximum(src.upper, 0.0))
            else:
                mid = self.bias(n).copy()
                rad = np.zeros_like(mid)
                for p, W in self.in_edges(n):
                    mid = mid + W @ out[p].center
                    rad = rad + np.abs(W) @ out[p].radius
                out[n] = Box._trusted(mid - rad, mid + rad)
        return out


def build_graph(dyn: NNDM, horizon: int) -> HorizonGraph:
    """Lower ``dyn`` unrolled over ``horizon`` steps into a :class:`HorizonGraph`."""
    if not isinstance(dyn, NNDM):
        raise TypeError(f"`dyn` must be an NNDM; got {type(dyn).__name__}.")
    N = check_positive_int("horizon", horizon)
    net, nx_, nu, dt = dyn.net, dyn.state_dim, dyn.control_dim, dyn.dt
    g = nx.DiGraph()
    order: list[Node] = []

    def add(node: Node, op: str, dim: int, preds: list[tuple[Node, FloatArray]] = (), b: Any = None) -> None:  # type: ignore[assignment]
        g.add_node(node, op=op, dim=dim, preds=[p for p, _ in preds], b=None if b is None else readonly(np.asarray(b)))
        for p, W in preds:
            g.add_edge(p, node, W=readonly(np.asarray(W, dtype=np.float64)))
        order.append(node)

    add(("x", 0), "input", nx_)
    for i in range(N):
        add(("u", i), "input", nu)
        add(("w", i), "input", nu)
    W0 = net.weights[0]
    Wx, Wu = W0[:, :nx_], W0[:, nx_:]
    L = net.n_layers
    for i in range(N):
        prev: Node | None = None
        for layer in range(L - 1):
            z = ("z", i, layer)
            if layer == 0:
                preds = [(("x", i), Wx), (("u", i), Wu), (("w", i), Wu)]
            else:
                assert prev is not None
                preds = [(prev, net.weights[layer])]
            add(z, "affine", net.weights[layer].shape[0], preds, net.biases[layer])
            a = ("a", i, layer)
            add(a, "relu", net.weights[layer].shape[0], [(z, np.eye(net.weights[layer].shape[0]))])
            prev = a
        if prev is None:  # a network with no hidden layer: x+ = x + dt (W [x; u + w] + b)
            preds = [(("x", i), np.eye(nx_) + dt * Wx), (("u", i), dt * Wu), (("w", i), dt * Wu)]
        else:
            preds = [(("x", i), np.eye(nx_)), (prev, dt * net.weights[-1])]
        add(("x", i + 1), "affine", nx_, preds, dt * net.biases[-1])
    return HorizonGraph(dyn, N, g, tuple(order))
