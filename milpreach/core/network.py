"""ReLU networks: the frozen, validated float64 form every other module works on.

A :class:`ReLUNetwork` is ``L`` affine layers with a ReLU after every layer but the last,
imported from torch or ONNX or loaded from ``.npz``.
"""

from __future__ import annotations

from dataclasses import dataclass
from os import PathLike
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from milpreach.core.errors import ShapeError, UnsupportedLayerError, ValidationError
from milpreach.core.validation import FloatArray, as_float_array, check_finite, readonly

__all__ = ["ReLUNetwork"]


@dataclass(frozen=True, eq=False)
class ReLUNetwork:
    r"""A feed-forward ReLU network :math:`f(z) = W_L \sigma(\cdots \sigma(W_1 z + b_1)\cdots) + b_L`.

    Parameters
    ----------
    weights : sequence of array_like
        ``weights[i]`` has shape ``(n_{i+1}, n_i)``; ``n_0`` is the input size.
    biases : sequence of array_like
        ``biases[i]`` has shape ``(n_{i+1},)``.

    Notes
    -----
    The arrays are copied to float64 and made read-only; the network is immutable. A
    ReLU follows every layer except the last, which is affine.
    """

    weights: tuple[FloatArray, ...]
    biases: tuple[FloatArray, ...]

    def __init__(self, weights: Any, biases: Any) -> None:
        ws = list(weights)
        bs = list(biases)
        if len(ws) == 0:
            raise ValidationError("`weights` must hold at least one layer; got an empty sequence.")
        if len(ws) != len(bs):
            raise ShapeError(
                f"`weights` has {len(ws)} layer(s) but `biases` has {len(bs)}; expected one bias per weight matrix."
            )
        cw: list[FloatArray] = []
        cb: list[FloatArray] = []
        for i, (w, b) in enumerate(zip(ws, bs, strict=True)):
            W = as_float_array(f"W[{i}]", w)
            bias = as_float_array(f"b[{i}]", b)
            if W.ndim != 2:
                raise ShapeError(f"`W[{i}]` must be 2-D (n_out, n_in); got shape {W.shape}.")
            if i > 0 and W.shape[1] != cw[-1].shape[0]:
                prev = cw[-1].shape[0]
                raise ShapeError(
                    f"`W[{i}]` has shape {W.shape}; expected ({W.shape[0]}, {prev}) "
                    f"to match the {prev} outputs of layer {i - 1}."
                )
            if bias.shape != (W.shape[0],):
                raise ShapeError(f"`b[{i}]` has shape {bias.shape}; expected ({W.shape[0]},) to match `W[{i}]`.")
            if W.shape[0] == 0 or W.shape[1] == 0:
                raise ShapeError(f"`W[{i}]` has shape {W.shape}; every layer needs at least one input and output.")
            check_finite(f"W[{i}]", W)
            check_finite(f"b[{i}]", bias)
            cw.append(readonly(np.ascontiguousarray(W)))
            cb.append(readonly(np.ascontiguousarray(bias)))
        object.__setattr__(self, "weights", tuple(cw))
        object.__setattr__(self, "biases", tuple(cb))

    # ------------------------------------------------------------------ shape facts
    @property
    def n_in(self) -> int:
        """Number of inputs."""
        return int(self.weights[0].shape[1])

    @property
    def n_out(self) -> int:
        """Number of outputs."""
        return int(self.weights[-1].shape[0])

    @property
    def n_layers(self) -> int:
        """Number of affine layers (hidden layers + 1)."""
        return len(self.weights)

    @property
    def widths(self) -> tuple[int, ...]:
        """Layer sizes ``(n_in, n_1, ..., n_out)``."""
        return (self.n_in, *(int(w.shape[0]) for w in self.weights))

    @property
    def n_relu(self) -> int:
        """Number of ReLU neurons (all hidden layers)."""
        return int(sum(w.shape[0] for w in self.weights[:-1]))

    def __repr__(self) -> str:
        return f"ReLUNetwork(widths={self.widths})"

    # ------------------------------------------------------------------ evaluation
    def _inputs(self, X: ArrayLike) -> tuple[FloatArray, bool]:
        arr = as_float_array("X", X)
        if arr.ndim not in (1, 2) or arr.shape[-1] != self.n_in:
            raise ShapeError(f"`X` has shape {arr.shape}; expected ({self.n_in},) or (batch, {self.n_in}).")
        return (arr[None, :], True) if arr.ndim == 1 else (arr, False)

    def forward(self, X: ArrayLike) -> FloatArray:
        """Evaluate the network.

        Parameters
        ----------
        X : array_like, shape ``(batch, n_in)`` or ``(n_in,)``

        Returns
        -------
        ndarray, shape ``(batch, n_out)`` or ``(n_out,)``
        """
        Z, single = self._inputs(X)
        last = self.n_layers - 1
        for i, (W, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            Z = Z @ W.T + b
            if i < last:
                np.maximum(Z, 0.0, out=Z)
        return Z[0] if single else Z

    __call__ = forward

    def pre_activations(self, X: ArrayLike) -> list[FloatArray]:
        """Pre-activation values of every hidden layer, each of shape ``(batch, n_i)``."""
        Z, _ = self._inputs(X)
        out: list[FloatArray] = []
        for W, b in zip(self.weights[:-1], self.biases[:-1], strict=True):
            Z = Z @ W.T + b
            out.append(Z.copy())
            np.maximum(Z, 0.0, out=Z)
        return out

    def jacobian(self, x: ArrayLike) -> FloatArray:
        """Jacobian ``df/dz`` at a point, shape ``(n_out, n_in)``.

        At a kink (a pre-activation exactly 0) the ReLU derivative is taken as 0, the
        convention of torch and CasADi's ``fmax``.
        """
        z = np.asarray(self._inputs(x)[0][0])
        J = np.eye(self.n_in)
        last = self.n_layers - 1
        for i, (W, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            z = W @ z + b
            J = W @ J
            if i < last:
                active = z > 0
                z = np.where(active, z, 0.0)
                J = J * active[:, None]
        return J

    # ------------------------------------------------------------------ import / export
    @classmethod
    def from_torch(cls, module: Any) -> ReLUNetwork:
        """Build a network from a ``torch.nn.Sequential`` of ``Linear`` and ``ReLU``.

        Nested ``Sequential``, ``Identity`` and ``Flatten`` are accepted. The layers must
        alternate ``Linear`` (ReLU) ``Linear`` ...; consecutive ``Linear`` layers are
        merged, and the network must end on a ``Linear``.

        Raises
        ------
        UnsupportedLayerError
            For any other module, naming its index and type.
        """
        try:
            import torch
        except ImportError as exc:  # pragma: no cover - torch is a core dependency
            raise ImportError("ReLUNetwork.from_torch needs torch: pip install torch") from exc

        flat: list[tuple[str, Any]] = []

        def walk(mod: Any, prefix: str) -> None:
            if isinstance(mod, torch.nn.Sequential):
                for name, child in mod.named_children():
                    walk(child, f"{prefix}{name}" if not prefix else f"{prefix}.{name}")
            else:
                flat.append((prefix or "0", mod))

        if isinstance(module, torch.nn.Linear):
            walk(torch.nn.Sequential(module), "")
        elif isinstance(module, torch.nn.Sequential):
            walk(module, "")
        else:
            raise UnsupportedLayerError(
                f"from_torch expects a torch.nn.Sequential of Linear/ReLU; got {type(module).__name__}."
            )
        ops: list[tuple[str, FloatArray | None, FloatArray | None]] = []
        for name, mod in flat:
            if isinstance(mod, torch.nn.Linear):
                W = mod.weight.detach().to(torch.float64).cpu().numpy()
                b = mod.bias.detach().to(torch.float64).cpu().numpy() if mod.bias is not None else np.zeros(W.shape[0])
                ops.append(("linear", W, b))
            elif isinstance(mod, torch.nn.ReLU):
                ops.append(("relu", None, None))
            elif isinstance(mod, (torch.nn.Identity, torch.nn.Flatten)):
                continue
            else:
                raise UnsupportedLayerError(
                    f"layer {name} ({type(mod).__name__}) is not supported; "
                    "from_torch accepts Linear, ReLU, Identity, Flatten and nested Sequential."
                )
        return cls._from_ops(ops, source="torch module")

    @classmethod
    def _from_ops(cls, ops: list[tuple[str, FloatArray | None, FloatArray | None]], source: str) -> ReLUNetwork:
        """Fold a list of ('linear', W, b) / ('relu', None, None) into alternating layers."""
        weights: list[FloatArray] = []
        biases: list[FloatArray] = []
        pending: tuple[FloatArray, FloatArray] | None = None
        for position, (kind, W, b) in enumerate(ops):
            if kind == "linear":
                assert W is not None and b is not None
                if pending is None:
                    pending = (W, b)
                else:  # compose two affine maps: W (W0 z + b0) + b
                    W0, b0 = pending
                    if W.shape[1] != W0.shape[0]:
                        raise ShapeError(
                            f"{source}: a Linear layer takes {W.shape[1]} inputs "
                            f"but follows one with {W0.shape[0]} outputs."
                        )
                    pending = (W @ W0, W @ b0 + b)
            else:
                if pending is None:
                    where = "starts the network" if position == 0 else "follows another ReLU"
                    raise UnsupportedLayerError(
                        f"{source}: a ReLU must follow a Linear layer; the ReLU at position {position} "
                        f"(counting Linear and ReLU layers from 0) {where}."
                    )
                weights.append(pending[0])
                biases.append(pending[1])
                pending = None
        if pending is None:
            if not any(kind == "linear" for kind, _, _ in ops):
                raise UnsupportedLayerError(f"{source}: has no Linear layer; expected at least one.")
            raise UnsupportedLayerError(f"{source}: the network must end with a Linear layer (no output ReLU).")
        weights.append(pending[0])
        biases.append(pending[1])
        return cls(weights, biases)

    @classmethod
    def from_onnx(cls, path: str | PathLike[str]) -> ReLUNetwork:
        """Load a network from a dense ReLU ONNX graph (torch, tf2onnx, VNN-COMP exports).

        Every affine node between two ``Relu`` nodes (``Gemm``, ``MatMul``, constant
        ``Add``/``Sub``/``Mul``/``Div`` normalization, inference ``BatchNormalization``,
        reshapes, ``Dropout``, ``Identity``) is folded into the weights; the network is the
        function of one sample, its inputs and outputs the tensors' entries in C order
        (see :func:`~milpreach.core.onnx_reader.load_onnx_ops`). Needs the ``onnx`` extra.
        """
        from milpreach.core.onnx_reader import load_onnx_ops

        return cls._from_ops(load_onnx_ops(path), source=f"ONNX file {str(path)!r}")

    @classmethod
    def from_nnet(cls, path: str | PathLike[str]) -> ReLUNetwork:
        """Load a network from an NNet (``.nnet``) file, its normalization folded into the weights.

        The network takes raw inputs and gives raw outputs. It equals the NNet function
        exactly on the file's input box ``[mins, maxes]`` (NNet readers clip inputs to it;
        clipping is not affine and is not folded): read that box with
        ``milpreach.core.nnet.read_nnet(path).input_box``. See :mod:`milpreach.core.nnet`.
        """
        from milpreach.core.nnet import read_nnet

        return read_nnet(path).network

    def to_nnet(self, path: str | PathLike[str], input_box: Any = None) -> None:
        """Write the network as an NNet file (means 0, ranges 1, ``input_box`` as mins/maxes).

        :meth:`from_nnet` reads it back to the same weights; see
        :func:`milpreach.core.nnet.write_nnet`.
        """
        from milpreach.core.nnet import write_nnet

        write_nnet(self, path, input_box)

    def save(self, path: str | PathLike[str], **metadata: Any) -> None:
        """Write the network to ``.npz`` (``W0, b0, W1, b1, ...``), with optional metadata.

        Metadata values are stored as strings (JSON-serialize structured values first).
        """
        arrays: dict[str, Any] = {"n_layers": np.array(self.n_layers)}
        for i, (W, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            arrays[f"W{i}"] = W
            arrays[f"b{i}"] = b
        for key, value in metadata.items():
            arrays[f"meta_{key}"] = np.array(str(value))
        np.savez(Path(path), **arrays)

    @classmethod
    def load(cls, path: str | PathLike[str]) -> ReLUNetwork:
        """Read a network written by :meth:`save`."""
        p = Path(path)
        if not p.exists():
            raise FileNotFoundError(f"`path` {str(p)!r} does not exist.")
        with np.load(p, allow_pickle=False) as data:
            if "n_layers" not in data:
                raise ValidationError(f"{str(p)!r} is not a milpreach network file: it has no `n_layers` entry.")
            n = int(data["n_layers"])
            return cls([data[f"W{i}"] for i in range(n)], [data[f"b{i}"] for i in range(n)])

    @staticmethod
    def load_metadata(path: str | PathLike[str]) -> dict[str, str]:
        """The metadata strings stored beside the weights by :meth:`save`."""
        with np.load(Path(path), allow_pickle=False) as data:
            return {k[5:]: str(data[k]) for k in data.files if k.startswith("meta_")}

    def to_torch(self) -> Any:
        """The same network as a float64 ``torch.nn.Sequential``."""
        import torch

        layers: list[Any] = []
        for i, (W, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            lin = torch.nn.Linear(W.shape[1], W.shape[0], dtype=torch.float64)
            with torch.no_grad():
                lin.weight.copy_(torch.from_numpy(np.array(W)))
                lin.bias.copy_(torch.from_numpy(np.array(b)))
            layers.append(lin)
            if i < self.n_layers - 1:
                layers.append(torch.nn.ReLU())
        return torch.nn.Sequential(*layers)
