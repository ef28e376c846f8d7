"""ONNX import: read a sequential Gemm / MatMul+Add / Relu graph as a list of layer operations.

:meth:`milpreach.ReLUNetwork.from_onnx` folds the operations into a network; ``onnx`` is
an optional dependency, imported here and only when a file is read.
"""

from __future__ import annotations

from os import PathLike
from pathlib import Path
from typing import Any

import numpy as np

from milpreach.core.errors import MissingDependencyError, ShapeError, UnsupportedLayerError, ValidationError
from milpreach.core.validation import FloatArray

__all__ = ["SUPPORTED_OPS", "load_onnx_ops"]

#: ONNX operators :func:`load_onnx_ops` understands.
SUPPORTED_OPS = ("Gemm", "MatMul", "Add", "Relu", "Flatten", "Identity", "Constant")

Op = tuple[str, FloatArray | None, FloatArray | None]


def _import_onnx() -> Any:
    try:
        import onnx
    except ImportError:
        raise MissingDependencyError(
            "reading ONNX files needs the optional `onnx` package: pip install milpreach[onnx]"
        ) from None
    return onnx


def load_onnx_ops(path: str | PathLike[str]) -> list[Op]:
    """Read an ONNX model as ``("linear", W, b)`` and ``("relu", None, None)`` operations, in order.

    The graph must be one chain from its single input to its single output: every node
    consumes the previous node's output plus constants (initializers or ``Constant``
    nodes). Recognised nodes:

    - ``Gemm`` with ``transA = 0``, any ``transB``, ``alpha`` and ``beta``:
      ``y = alpha * x B' + beta * C`` gives ``W = alpha * B'^T``, ``b = beta * C``;
    - ``MatMul`` with a constant matrix on the right (``x @ M``: ``W = M^T``), or on the
      left of a 1-D input (``M @ x``: ``W = M``);
    - ``Add`` of a constant (the bias; merged into the linear layer before it);
    - ``Relu``; ``Flatten`` (``axis = 1``) and ``Identity``, which change nothing.

    Parameters
    ----------
    path : str or path-like
        The ``.onnx`` file.

    Returns
    -------
    list of (str, ndarray or None, ndarray or None)
        ``W`` of shape ``(n_out, n_in)`` and ``b`` of shape ``(n_out,)``, float64.

    Raises
    ------
    MissingDependencyError
        When ``onnx`` is not installed.
    UnsupportedLayerError
        For any other operator, or a graph that is not a sequential chain, naming the
        node's index, name and operator.
    """
    onnx = _import_onnx()
    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(f"`path` {str(p)!r} does not exist.")
    try:
        model = onnx.load(str(p))
    except Exception as exc:  # protobuf raises its own DecodeError; any failure means "not ONNX"
        raise ValidationError(f"`path` {str(p)!r} is not a readable ONNX model: {exc}") from None
    return _GraphReader(onnx, model.graph).ops()


class _GraphReader:
    """Walks one ONNX graph, keeping the current tensor of the chain and its width."""

    def __init__(self, onnx: Any, graph: Any) -> None:
        self.onnx = onnx
        self.graph = graph
        self.constants: dict[str, np.ndarray] = {
            init.name: np.asarray(onnx.numpy_helper.to_array(init)) for init in graph.initializer
        }
        inputs = [i for i in graph.input if i.name not in self.constants]
        if len(inputs) != 1:
            names = ", ".join(repr(i.name) for i in inputs)
            raise UnsupportedLayerError(
                f"the ONNX graph has {len(inputs)} non-constant inputs ({names}); from_onnx needs exactly one."
            )
        if len(graph.output) != 1:
            raise UnsupportedLayerError(f"the ONNX graph has {len(graph.output)} outputs; from_onnx needs exactly one.")
        self.current: str = inputs[0].name
        dims = self._static_dims(inputs[0])
        self.rank: int | None = None if dims is None else len(dims)
        self.width: int | None = None
        if dims is not None and len(dims) in (1, 2) and dims[-1] is not None:
            self.width = dims[-1]
        # a Flatten(axis=1) of a (batch, d1, d2, ...) input has width d1 * d2 * ...
        self.flat_width: int | None = None
        if dims is not None and len(dims) >= 2 and all(d is not None for d in dims[1:]):
            self.flat_width = int(np.prod([d for d in dims[1:] if d is not None]))
        self.result: list[Op] = []
        self.ends_linear = False  # whether the current tensor is the output of result[-1] (a linear op)

    @staticmethod
    def _static_dims(value_info: Any) -> list[int | None] | None:
        tensor = value_info.type.tensor_type
        if not tensor.HasField("shape"):
            return None
        return [d.dim_value if d.HasField("dim_value") and d.dim_value > 0 else None for d in tensor.shape.dim]

    # ------------------------------------------------------------------ helpers
    @staticmethod
    def _label(index: int, node: Any) -> str:
        name = repr(node.name) if node.name else "unnamed"
        return f"ONNX node {index} ({name}, {node.op_type})"

    def _attrs(self, node: Any) -> dict[str, Any]:
        return {a.name: self.onnx.helper.get_attribute_value(a) for a in node.attribute}

    def _constant_value(self, index: int, node: Any) -> np.ndarray:
        attrs = self._attrs(node)
        if "value" in attrs:
            return np.asarray(self.onnx.numpy_helper.to_array(attrs["value"]))
        for key in ("value_float", "value_floats", "value_int", "value_ints"):
            if key in attrs:
                return np.asarray(attrs[key], dtype=np.float64)
        raise UnsupportedLayerError(
            f"{self._label(index, node)}: only numeric tensor constants are supported; got attributes {sorted(attrs)}."
        )

    def _split(self, index: int, node: Any) -> tuple[list[str], dict[int, np.ndarray]]:
        """The node's chain inputs (must be the current tensor) and its constant inputs by position."""
        chain, consts = [], {}
        for pos, name in enumerate(node.input):
            if name == "":  # an omitted optional input
                continue
            if name in self.constants:
                consts[pos] = np.asarray(self.constants[name], dtype=np.float64)
            elif name == self.current:
                chain.append(name)
            else:
                raise UnsupportedLayerError(
                    f"{self._label(index, node)} consumes {name!r}, which is neither the output of the previous "
                    "node nor a constant; from_onnx reads sequential chains only."
                )
        if len(chain) != 1:
            raise UnsupportedLayerError(
                f"{self._label(index, node)} must consume the previous node's output exactly once; "
                f"it does {len(chain)} times."
            )
        return chain, consts

    def _advance(self, node: Any) -> None:
        if len(node.output) != 1:
            raise UnsupportedLayerError(f"ONNX node {node.name!r} ({node.op_type}) has {len(node.output)} outputs.")
        self.current = node.output[0]

    def _linear(self, index: int, node: Any, W: np.ndarray, b: np.ndarray) -> None:
        if self.width is not None and W.shape[1] != self.width:
            raise ShapeError(
                f"{self._label(index, node)} takes {W.shape[1]} inputs but follows a tensor of width {self.width}."
            )
        self.result.append(("linear", np.ascontiguousarray(W, dtype=np.float64), np.asarray(b, dtype=np.float64)))
        self.width = int(W.shape[0])
        self.ends_linear = True

    def _bias(self, index: int, node: Any, C: np.ndarray, out: int, what: str) -> np.ndarray:
        squeezed = C.reshape(-1) if C.ndim <= 1 or all(d == 1 for d in C.shape[:-1]) else None
        if squeezed is None or squeezed.shape[0] not in (1, out):
            raise UnsupportedLayerError(
                f"{self._label(index, node)}: the {what} has shape {C.shape}; expected (), (1,), ({out},) "
                f"or (1, {out}) to broadcast over the batch."
            )
        return np.broadcast_to(squeezed, (out,)).astype(np.float64)

    # ------------------------------------------------------------------ operators
    def _gemm(self, index: int, node: Any) -> None:
        attrs = self._attrs(node)
        if int(attrs.get("transA", 0)) != 0:
            raise UnsupportedLayerError(
                f"{self._label(index, node)} has transA=1; from_onnx supports Gemm with transA=0 only."
            )
        _, consts = self._split(index, node)
        if node.input[0] != self.current or 1 not in consts:
            raise UnsupportedLayerError(
                f"{self._label(index, node)}: Gemm's first input must be the previous output and its second "
                "a constant weight matrix."
            )
        B = consts[1]
        if B.ndim != 2:
            raise ShapeError(f"{self._label(index, node)}: the weight has shape {B.shape}; expected a matrix.")
        alpha = float(attrs.get("alpha", 1.0))
        beta = float(attrs.get("beta", 1.0))
        # y = alpha * x @ op(B) + beta * C; as a layer on feature vectors W = alpha * op(B)^T
        W = alpha * (B if int(attrs.get("transB", 0)) else B.T)
        b = beta * self._bias(index, node, consts[2], W.shape[0], "bias C") if 2 in consts else np.zeros(W.shape[0])
        self._linear(index, node, W, b)
        self.rank = 2  # Gemm's output is always a matrix

    def _matmul(self, index: int, node: Any) -> None:
        _, consts = self._split(index, node)
        if len(consts) != 1:
            raise UnsupportedLayerError(f"{self._label(index, node)}: MatMul needs one constant matrix operand.")
        ((pos, M),) = consts.items()
        if M.ndim != 2:
            raise ShapeError(f"{self._label(index, node)}: the weight has shape {M.shape}; expected a matrix.")
        if self.rank is not None and self.rank > 2:
            raise UnsupportedLayerError(
                f"{self._label(index, node)}: MatMul of a rank-{self.rank} tensor acts on its last axis only, "
                "which is not a linear layer of the features; Flatten the input first."
            )
        if pos == 1:  # x @ M
            self._linear(index, node, M.T, np.zeros(M.shape[1]))
        elif self.rank == 1:  # M @ x with x a single feature vector
            self._linear(index, node, M, np.zeros(M.shape[0]))
        else:
            raise UnsupportedLayerError(
                f"{self._label(index, node)}: a constant on the left of MatMul (M @ x) is a linear layer only "
                "for a 1-D input; this input is batched or of unknown rank."
            )

    def _add(self, index: int, node: Any) -> None:
        _, consts = self._split(index, node)
        if len(consts) != 1:
            raise UnsupportedLayerError(f"{self._label(index, node)}: Add needs one constant operand (the bias).")
        (C,) = consts.values()
        if self.ends_linear:
            kind, W, b = self.result[-1]
            assert W is not None and b is not None
            self.result[-1] = (kind, W, b + self._bias(index, node, C, W.shape[0], "bias"))
            return
        if self.width is None:
            raise UnsupportedLayerError(
                f"{self._label(index, node)}: a bias Add that does not follow a Gemm or MatMul needs the "
                "input width, which the graph does not declare."
            )
        self._linear(index, node, np.eye(self.width), self._bias(index, node, C, self.width, "bias"))

    def ops(self) -> list[Op]:
        """Translate every node, in graph order."""
        for index, node in enumerate(self.graph.node):
            op = node.op_type
            if node.domain not in ("", "ai.onnx") or op not in SUPPORTED_OPS:
                domain = f" in domain {node.domain!r}" if node.domain not in ("", "ai.onnx") else ""
                raise UnsupportedLayerError(
                    f"{self._label(index, node)}{domain} is not supported; from_onnx accepts "
                    f"{', '.join(SUPPORTED_OPS)}."
                )
            if op == "Constant":
                self.constants[node.output[0]] = self._constant_value(index, node)
                continue
            if op == "Identity" and node.input[0] in self.constants:
                self.constants[node.output[0]] = self.constants[node.input[0]]
                continue
            if op == "Gemm":
                self._gemm(index, node)
            elif op == "MatMul":
                self._matmul(index, node)
            elif op == "Add":
                self._add(index, node)
            else:
                self._split(index, node)
                if op == "Relu":
                    self.result.append(("relu", None, None))
                    self.ends_linear = False
                elif op == "Flatten":
                    axis = int(self._attrs(node).get("axis", 1))
                    if axis != 1:
                        raise UnsupportedLayerError(
                            f"{self._label(index, node)} has axis={axis}; from_onnx supports Flatten with axis=1."
                        )
                    if self.rank is not None and self.rank > 2:
                        self.width = self.flat_width
                    self.rank = 2
                # Identity: nothing to record
            self._advance(node)
        if self.graph.output[0].name != self.current:
            raise UnsupportedLayerError(
                f"the ONNX graph output {self.graph.output[0].name!r} is not the end of the node chain "
                f"(which ends at {self.current!r})."
            )
        return self.result
