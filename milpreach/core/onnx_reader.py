"""ONNX import: read a dense ReLU graph, as torch, tf2onnx and VNN-COMP export it, as layer operations.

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

#: ONNX operators :func:`load_onnx_ops` understands (``Shape``, ``Gather``, ``Concat`` and
#: ``Cast`` only on constants and shapes, as exporters emit them around ``Reshape``).
SUPPORTED_OPS = (
    "Gemm",
    "MatMul",
    "Add",
    "Sub",
    "Mul",
    "Div",
    "Relu",
    "BatchNormalization",
    "Flatten",
    "Reshape",
    "Squeeze",
    "Unsqueeze",
    "Dropout",
    "Identity",
    "Constant",
    "Shape",
    "Gather",
    "Concat",
    "Cast",
)

Op = tuple[str, FloatArray | None, FloatArray | None]

_ARITH = {"Add": np.add, "Sub": np.subtract, "Mul": np.multiply, "Div": np.divide}


def _import_onnx() -> Any:
    try:
        import onnx
    except ImportError:
        raise MissingDependencyError(
            "reading ONNX files needs the optional `onnx` package: pip install milpreach[onnx]"
        ) from None
    return onnx


def load_onnx_ops(path: str | PathLike[str]) -> list[Op]:
    r"""Read an ONNX model as ``("linear", W, b)`` and ``("relu", None, None)`` operations, in order.

    The graph must be one chain from its single input to its single output: every node
    consumes the previous node's output plus constants (initializers, ``Constant`` nodes,
    or values computed from them). Between two ``Relu`` nodes every operation is affine,
    and the reader composes them into one ``("linear", W, b)``:

    - ``Gemm`` with any ``alpha``, ``beta``, ``transA``, ``transB``:
      :math:`y = \alpha\, op(x)\, op(B) + \beta C`;
    - ``MatMul`` with a constant on either side (``x @ M`` or ``M @ x``), ``Add``,
      ``Sub``, ``Mul``, ``Div`` with a constant operand (bias, normalization; ``c - x``
      too, but a division *by* the input is not affine);
    - ``BatchNormalization`` in inference mode (channel axis 1):
      :math:`y = s (x - \mu) / \sqrt{\sigma^2 + \epsilon} + \beta`;
    - ``Flatten``, ``Reshape``, ``Squeeze``, ``Unsqueeze``, ``Dropout`` (inference) and
      ``Identity``, which move no value.

    The network is the function of **one sample**: symbolic dimensions of the graph input
    (the batch) are taken as 1, the network's inputs are the entries of the input tensor
    in C order (an input of shape ``(1, 1, 1, 5)`` gives 5 inputs), and its outputs the
    entries of the output tensor in C order. Forward passes then equal onnxruntime's on
    ``x.reshape(input_shape)``.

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
        node's index, name and operator and listing :data:`SUPPORTED_OPS`.
    ShapeError
        When the shapes of a node's operands do not fit, naming the node.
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
    """Walks one ONNX graph keeping the chain's tensor as an affine map of the segment input.

    The current tensor ``T`` (shape ``self.shape``) is ``A @ z + c`` with ``z`` the input of
    the current affine segment (the graph input, or the output of the last ``Relu``):
    ``self.A`` has shape ``(*shape, n_z)`` and ``self.c`` shape ``shape``.
    """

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
        self.shape = self._input_shape(inputs[0])
        self._start_segment()
        self.result: list[Op] = []

    @staticmethod
    def _input_shape(value_info: Any) -> tuple[int, ...]:
        tensor = value_info.type.tensor_type
        if not tensor.HasField("shape") or len(tensor.shape.dim) == 0:
            raise UnsupportedLayerError(
                f"the ONNX graph input {value_info.name!r} declares no shape; from_onnx needs its rank and "
                "sizes (symbolic batch dimensions are fine)."
            )
        # symbolic dimensions are the batch: one sample
        return tuple(int(d.dim_value) if d.HasField("dim_value") and d.dim_value > 0 else 1 for d in tensor.shape.dim)

    def _start_segment(self) -> None:
        n = int(np.prod(self.shape))
        self.A: np.ndarray = np.eye(n).reshape(*self.shape, n)
        self.c: np.ndarray = np.zeros(self.shape)
        self.dirty = False  # whether a value-changing op was applied since the segment started

    def _set(self, A: np.ndarray, c: np.ndarray) -> None:
        self.A, self.c, self.shape, self.dirty = A, c, tuple(c.shape), True

    def _reshape(self, shape: tuple[int, ...]) -> None:
        n_z = self.A.shape[-1]
        self.A = self.A.reshape(*shape, n_z)
        self.c = self.c.reshape(shape)
        self.shape = tuple(shape)

    def _commit(self) -> None:
        """Append the segment so far as one linear operation (nothing when it moved no value)."""
        if not self.dirty:
            return
        n_z = self.A.shape[-1]
        W = np.ascontiguousarray(self.A.reshape(-1, n_z), dtype=np.float64)
        self.result.append(("linear", W, np.ascontiguousarray(self.c.reshape(-1), dtype=np.float64)))
        self._start_segment()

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
        for key in ("value_float", "value_floats"):
            if key in attrs:
                return np.asarray(attrs[key], dtype=np.float64)
        for key in ("value_int", "value_ints"):
            if key in attrs:
                return np.asarray(attrs[key], dtype=np.int64)
        raise UnsupportedLayerError(
            f"{self._label(index, node)}: only numeric tensor constants are supported; got attributes {sorted(attrs)}."
        )

    def _split(self, index: int, node: Any) -> dict[int, np.ndarray]:
        """The node's constant inputs by position; the others must be the current tensor, once."""
        chain, consts = 0, {}
        for pos, name in enumerate(node.input):
            if name == "":  # an omitted optional input
                continue
            if name in self.constants:
                consts[pos] = self.constants[name]
            elif name == self.current:
                chain += 1
            else:
                raise UnsupportedLayerError(
                    f"{self._label(index, node)} consumes {name!r}, which is neither the output of the previous "
                    "node nor a constant; from_onnx reads sequential chains only."
                )
        if chain != 1:
            raise UnsupportedLayerError(
                f"{self._label(index, node)} must consume the previous node's output exactly once; "
                f"it does {chain} times."
            )
        return consts

    def _advance(self, index: int, node: Any) -> None:
        extra = [o for o in node.output[1:] if o]
        if extra and node.op_type != "Dropout":  # Dropout's optional mask is never read
            raise UnsupportedLayerError(f"{self._label(index, node)} has {len(node.output)} outputs; expected one.")
        self.current = node.output[0]

    def _axes(self, index: int, node: Any, consts: dict[int, np.ndarray]) -> list[int] | None:
        attrs = self._attrs(node)
        if 1 in consts:
            return [int(a) for a in np.asarray(consts[1]).reshape(-1)]
        if "axes" in attrs:
            return [int(a) for a in attrs["axes"]]
        return None

    # ------------------------------------------------------------------ affine operators on the chain
    def _gemm(self, index: int, node: Any, consts: dict[int, np.ndarray]) -> None:
        attrs = self._attrs(node)
        label = self._label(index, node)
        if node.input[0] != self.current or 1 not in consts:
            raise UnsupportedLayerError(
                f"{label}: Gemm's first input must be the previous output and its second a constant weight matrix."
            )
        B = np.asarray(consts[1], dtype=np.float64)
        if B.ndim != 2:
            raise ShapeError(f"{label}: the weight has shape {B.shape}; expected a matrix.")
        if len(self.shape) != 2:
            raise ShapeError(f"{label}: Gemm needs a 2-D input; the previous tensor has shape {self.shape}.")
        alpha = float(attrs.get("alpha", 1.0))
        beta = float(attrs.get("beta", 1.0))
        A, c = self.A, self.c
        if int(attrs.get("transA", 0)):
            A, c = A.transpose(1, 0, 2), c.T
        opB = alpha * (B.T if int(attrs.get("transB", 0)) else B)
        if opB.shape[0] != c.shape[1]:
            raise ShapeError(f"{label} takes {opB.shape[0]} inputs but follows a tensor of width {c.shape[1]}.")
        A = np.einsum("mkz,kn->mnz", A, opB)
        c = c @ opB
        if 2 in consts:
            C = np.asarray(consts[2], dtype=np.float64)
            if not _broadcasts_to(C.shape, c.shape):
                raise ShapeError(
                    f"{label}: the bias C has shape {C.shape}; expected a shape that broadcasts to the output "
                    f"shape {c.shape}."
                )
            c = c + beta * C
        self._set(A, c)

    def _matmul(self, index: int, node: Any, consts: dict[int, np.ndarray]) -> None:
        label = self._label(index, node)
        if len(consts) != 1:
            raise UnsupportedLayerError(f"{label}: MatMul needs one constant operand.")
        ((pos, M),) = consts.items()
        M = np.asarray(M, dtype=np.float64)
        if M.ndim != 2:
            raise ShapeError(f"{label}: the weight has shape {M.shape}; expected a matrix.")
        width = self.shape[-1] if pos == 1 else self.shape[0] if len(self.shape) == 1 else self.shape[-2]
        k = M.shape[0] if pos == 1 else M.shape[1]
        if k != width:
            raise ShapeError(f"{label} takes {k} inputs but follows a tensor of shape {self.shape}.")
        if pos == 1:  # x @ M on the last axis
            self._set(np.einsum("...kz,kn->...nz", self.A, M), self.c @ M)
        elif len(self.shape) == 1:  # M @ x with x a vector
            self._set(np.einsum("mk,kz->mz", M, self.A), M @ self.c)
        else:  # M @ x on the second-last axis
            self._set(np.einsum("mk,...knz->...mnz", M, self.A), M @ self.c)

    def _arith(self, index: int, node: Any, consts: dict[int, np.ndarray]) -> None:
        label, op = self._label(index, node), node.op_type
        if len(consts) != 1:
            raise UnsupportedLayerError(f"{label}: {op} needs one constant operand.")
        ((pos, C),) = consts.items()
        C = np.asarray(C, dtype=np.float64)
        try:
            shape = np.broadcast_shapes(self.shape, C.shape)
        except ValueError:
            raise ShapeError(
                f"{label}: the constant of shape {C.shape} does not broadcast with the tensor of shape {self.shape}."
            ) from None
        A = np.broadcast_to(self.A, (*shape, self.A.shape[-1]))
        c = np.broadcast_to(self.c, shape)
        Cb = np.broadcast_to(C, shape)
        if op == "Add":
            self._set(A.copy(), c + Cb)
        elif op == "Sub":
            self._set(A.copy(), c - Cb) if pos == 1 else self._set(-A, Cb - c)
        elif op == "Mul":
            self._set(A * Cb[..., None], c * Cb)
        elif pos == 1:  # Div by a constant
            self._set(A / Cb[..., None], c / Cb)
        else:
            raise UnsupportedLayerError(f"{label}: a division by the network's tensor is not affine.")

    def _batchnorm(self, index: int, node: Any, consts: dict[int, np.ndarray]) -> None:
        label = self._label(index, node)
        attrs = self._attrs(node)
        if int(attrs.get("training_mode", 0)):
            raise UnsupportedLayerError(f"{label} has training_mode=1; from_onnx reads inference graphs only.")
        if node.input[0] != self.current or sorted(consts) != [1, 2, 3, 4]:
            raise UnsupportedLayerError(
                f"{label}: BatchNormalization needs the previous output and constant scale, bias, mean and variance."
            )
        if len(self.shape) < 2:
            raise ShapeError(f"{label}: BatchNormalization needs an input of rank >= 2; got shape {self.shape}.")
        n_ch = self.shape[1]
        params = [np.asarray(consts[i], dtype=np.float64).reshape(-1) for i in (1, 2, 3, 4)]
        if any(p.shape != (n_ch,) for p in params):
            shapes = [p.shape for p in params]
            raise ShapeError(f"{label}: the parameters have shapes {shapes}; expected ({n_ch},) each (axis 1).")
        scale, bias, mean, var = params
        eps = float(attrs.get("epsilon", 1e-5))
        expand = (n_ch,) + (1,) * (len(self.shape) - 2)
        s = (scale / np.sqrt(var + eps)).reshape(expand)
        self._set(self.A * s[..., None], (self.c - mean.reshape(expand)) * s + bias.reshape(expand))

    def _shape_op(self, index: int, node: Any, consts: dict[int, np.ndarray]) -> None:
        """Flatten, Reshape, Squeeze, Unsqueeze: move no value, change the shape."""
        op, label, attrs = node.op_type, self._label(index, node), self._attrs(node)
        shape = self.shape
        try:
            if op == "Flatten":
                axis = int(attrs.get("axis", 1)) % (len(shape) + 1) if shape else 0
                new = (int(np.prod(shape[:axis])), int(np.prod(shape[axis:])))
            elif op == "Reshape":
                if 1 not in consts:
                    raise UnsupportedLayerError(f"{label}: the target shape must be a constant.")
                target = [int(v) for v in np.asarray(consts[1]).reshape(-1)]
                if not int(attrs.get("allowzero", 0)):
                    target = [shape[i] if v == 0 else v for i, v in enumerate(target)]
                new = tuple(np.empty(shape, dtype=np.int8).reshape(target).shape)
            elif op == "Squeeze":
                axes = self._axes(index, node, consts)
                new = tuple(
                    np.squeeze(np.empty(shape, dtype=np.int8), axis=None if axes is None else tuple(axes)).shape
                )
            else:  # Unsqueeze
                axes = self._axes(index, node, consts)
                if axes is None:
                    raise UnsupportedLayerError(f"{label}: Unsqueeze needs its axes.")
                new = tuple(np.expand_dims(np.empty(shape, dtype=np.int8), tuple(axes)).shape)
        except (ValueError, IndexError) as exc:  # numpy's reshape and axis errors
            raise ShapeError(f"{label} cannot reshape a tensor of shape {shape}: {exc}.") from None
        self._reshape(new)

    # ------------------------------------------------------------------ constant folding
    def _fold(self, index: int, node: Any) -> np.ndarray:
        """The value of a node whose inputs are all constants (or ``Shape`` of the chain)."""
        op, attrs = node.op_type, self._attrs(node)
        if op == "Shape":
            start, end = attrs.get("start", 0), attrs.get("end", None)
            return np.asarray(self.shape[start:end], dtype=np.int64)
        ins = [self.constants[n] if n else None for n in node.input]
        x = ins[0]
        assert x is not None
        if op in ("Identity", "Dropout"):
            return x
        if op == "Cast":
            return x
        if op in _ARITH:
            return np.asarray(_ARITH[op](x, ins[1]))
        if op == "Gather":
            return np.take(x, np.asarray(ins[1]).astype(np.int64), axis=int(attrs.get("axis", 0)))
        if op == "Concat":
            return np.concatenate([np.atleast_1d(v) for v in ins if v is not None], axis=int(attrs.get("axis", 0)))
        if op == "Unsqueeze":
            axes = self._axes(index, node, {1: ins[1]} if len(ins) > 1 and ins[1] is not None else {})
            return np.expand_dims(x, tuple(axes or ()))
        if op == "Squeeze":
            axes = self._axes(index, node, {1: ins[1]} if len(ins) > 1 and ins[1] is not None else {})
            return np.squeeze(x, axis=None if axes is None else tuple(axes))
        if op == "Reshape":
            return np.reshape(x, [int(v) for v in np.asarray(ins[1]).reshape(-1)])
        if op == "Flatten":
            axis = int(attrs.get("axis", 1))
            return x.reshape(int(np.prod(x.shape[:axis])), -1)
        raise UnsupportedLayerError(f"{self._label(index, node)}: from_onnx cannot fold {op} of constants.")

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
            on_chain = any(name == self.current for name in node.input)
            if not on_chain and all(name == "" or name in self.constants for name in node.input):
                self.constants[node.output[0]] = self._fold(index, node)
                continue
            if op == "Shape":
                self._split(index, node)
                self.constants[node.output[0]] = self._fold(index, node)
                continue  # the chain goes on from the tensor Shape read
            consts = self._split(index, node)
            if op == "Gemm":
                self._gemm(index, node, consts)
            elif op == "MatMul":
                self._matmul(index, node, consts)
            elif op in _ARITH:
                self._arith(index, node, consts)
            elif op == "BatchNormalization":
                self._batchnorm(index, node, consts)
            elif op in ("Flatten", "Reshape", "Squeeze", "Unsqueeze"):
                self._shape_op(index, node, consts)
            elif op == "Relu":
                self._commit()
                self.result.append(("relu", None, None))
            elif op == "Dropout":
                training = consts.get(2)
                if training is not None and bool(np.asarray(training).reshape(-1)[0]):
                    raise UnsupportedLayerError(
                        f"{self._label(index, node)} has training_mode=True; from_onnx reads inference graphs only."
                    )
            elif op not in ("Identity",):  # Shape/Gather/Concat/Cast of the network's values
                raise UnsupportedLayerError(
                    f"{self._label(index, node)}: {op} is supported on constants and shapes only, not on the "
                    "network's values."
                )
            self._advance(index, node)
        if self.graph.output[0].name != self.current:
            raise UnsupportedLayerError(
                f"the ONNX graph output {self.graph.output[0].name!r} is not the end of the node chain "
                f"(which ends at {self.current!r})."
            )
        self._commit()
        return self.result


def _broadcasts_to(src: tuple[int, ...], dst: tuple[int, ...]) -> bool:
    try:
        return tuple(np.broadcast_shapes(src, dst)) == tuple(dst)
    except ValueError:
        return False
