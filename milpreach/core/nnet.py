r"""The NNet format (ACAS Xu, Reluplex/Marabou): read and write ReLU networks as ``.nnet`` text.

The file's input and output normalization is folded into the weights, so the network
works on raw inputs and gives raw outputs; the input box ``[mins, maxes]`` is kept beside it.

The format: ``//`` header lines, then comma-separated lines ``numLayers, inputSize,
outputSize, maxLayerSize``; the ``numLayers + 1`` layer sizes; an unused flag; the input
minimums; maximums; means and ranges (``inputSize + 1`` values each, the last for the
outputs); then, per layer, one line per weight row and one line per bias. The readers of
the format compute

.. math::
    \hat x = \frac{\mathrm{clip}(x, \text{min}, \text{max}) - \mu_{in}}{r_{in}}, \qquad
    y = r_{out}\, f(\hat x) + \mu_{out}.

Clipping is not affine: :func:`read_nnet` folds the affine part only,
:math:`W_1' = W_1 \operatorname{diag}(1/r_{in})`, :math:`b_1' = b_1 - W_1 (\mu_{in}/r_{in})`,
:math:`W_L' = r_{out} W_L`, :math:`b_L' = r_{out} b_L + \mu_{out}`, so the network equals the
NNet function exactly on the input box ``[mins, maxes]`` (and extends it affinely outside).
"""

from __future__ import annotations

from dataclasses import dataclass
from os import PathLike
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike

from milpreach.core.errors import ShapeError, ValidationError
from milpreach.core.network import ReLUNetwork
from milpreach.core.sets import Box
from milpreach.core.validation import FloatArray, readonly

__all__ = ["NNetFile", "read_nnet", "write_nnet"]


@dataclass(frozen=True, eq=False)
class NNetFile:
    """A network read from a ``.nnet`` file, its normalization folded in.

    Attributes
    ----------
    network : ReLUNetwork
        On raw inputs, giving raw outputs (the normalization folded into the weights).
    input_box : Box
        ``[mins, maxes]`` of the file: the network equals the NNet function (which clips
        its inputs to this box) exactly on it.
    means, ranges : ndarray, shape ``(n_in + 1,)``
        The file's normalization rows (the last entry is the outputs').
    """

    network: ReLUNetwork
    input_box: Box
    means: FloatArray
    ranges: FloatArray


class _Lines:
    """The data lines of a file, as numbers, with their line numbers for error messages."""

    def __init__(self, path: Path) -> None:
        self.path = path
        text = path.read_text()
        raw = text.splitlines()
        self.items: list[tuple[int, str]] = []
        header = True
        for number, line in enumerate(raw, start=1):
            stripped = line.strip()
            if header and stripped.startswith("//"):
                continue
            header = False
            if stripped:
                self.items.append((number, stripped))
        self.pos = 0
        self.last_line = len(raw)

    def where(self, number: int) -> str:
        return f"NNet file {str(self.path)!r}, line {number}"

    def next(self, what: str, count: int | None = None) -> tuple[int, list[float]]:
        """The next line as ``count`` numbers (any count when None)."""
        if self.pos >= len(self.items):
            raise ValidationError(
                f"NNet file {str(self.path)!r} ends at line {self.last_line}; expected {what} next (truncated file?)."
            )
        number, line = self.items[self.pos]
        self.pos += 1
        tokens = [t.strip() for t in line.split(",")]
        tokens = [t for t in tokens if t]
        try:
            values = [float(t) for t in tokens]
        except ValueError:
            raise ValidationError(
                f"{self.where(number)}: {what} must be comma-separated numbers; got {line!r}."
            ) from None
        if count is not None and len(values) != count:
            raise ShapeError(f"{self.where(number)}: {what} has {len(values)} values; expected {count}.")
        if not all(np.isfinite(values)) and not what.startswith(("the input minimums", "the input maximums")):
            raise ValidationError(f"{self.where(number)}: {what} must be finite; got {line!r}.")
        return number, values


def _integers(lines: _Lines, number: int, values: list[float], what: str) -> list[int]:
    if not all(v.is_integer() and v >= 1 for v in values):
        raise ValidationError(f"{lines.where(number)}: {what} must be positive integers; got {values}.")
    return [int(v) for v in values]


def read_nnet(path: str | PathLike[str]) -> NNetFile:
    """Read a ``.nnet`` file; see the module notes for the format and the folding.

    Parameters
    ----------
    path : str or path-like

    Returns
    -------
    NNetFile
        The network (normalization folded in), its exact input box and the raw
        normalization rows.

    Raises
    ------
    FileNotFoundError
        When ``path`` does not exist.
    ValidationError, ShapeError
        For a malformed or truncated file, naming the file and the line; nothing is
        returned half-read.
    """
    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(f"`path` {str(p)!r} does not exist.")
    lines = _Lines(p)
    number, head = lines.next("the line `numLayers, inputSize, outputSize, maxLayerSize`")
    if len(head) < 3:
        raise ShapeError(
            f"{lines.where(number)}: the line `numLayers, inputSize, outputSize, maxLayerSize` has {len(head)} "
            "values; expected 4."
        )
    n_layers, n_in, n_out = _integers(lines, number, head[:3], "numLayers, inputSize and outputSize")
    number, sizes_f = lines.next("the layer sizes", n_layers + 1)
    sizes = _integers(lines, number, sizes_f, "the layer sizes")
    if sizes[0] != n_in or sizes[-1] != n_out:
        raise ShapeError(
            f"{lines.where(number)}: the layer sizes start at {sizes[0]} and end at {sizes[-1]}; expected "
            f"inputSize {n_in} and outputSize {n_out}."
        )
    lines.next("the (unused) flag line")
    _, mins = lines.next("the input minimums", n_in)
    _, maxes = lines.next("the input maximums", n_in)
    _, means = lines.next("the means", n_in + 1)
    number, ranges = lines.next("the ranges", n_in + 1)
    if any(r == 0 for r in ranges):
        raise ValidationError(f"{lines.where(number)}: the ranges must be nonzero (they divide); got {ranges}.")
    lo, hi = np.array(mins), np.array(maxes)
    if np.isnan(lo).any() or np.isnan(hi).any() or np.any(lo > hi):
        raise ValidationError(f"NNet file {str(p)!r}: the input minimums {mins} must not exceed the maximums {maxes}.")
    weights: list[FloatArray] = []
    biases: list[FloatArray] = []
    for layer in range(n_layers):
        rows = [
            lines.next(f"row {j} of the weights of layer {layer}", sizes[layer])[1] for j in range(sizes[layer + 1])
        ]
        bias = [lines.next(f"bias {j} of layer {layer}", 1)[1][0] for j in range(sizes[layer + 1])]
        weights.append(np.array(rows))
        biases.append(np.array(bias))
    if lines.pos < len(lines.items):
        number, line = lines.items[lines.pos]
        raise ValidationError(f"{lines.where(number)}: unexpected content after the last layer: {line!r}.")
    mu, r = np.array(means), np.array(ranges)
    weights[0], biases[0] = weights[0] / r[:n_in], biases[0] - weights[0] @ (mu[:n_in] / r[:n_in])
    weights[-1], biases[-1] = r[n_in] * weights[-1], r[n_in] * biases[-1] + mu[n_in]
    net = ReLUNetwork(weights, biases)
    return NNetFile(net, Box(lo, hi), readonly(mu), readonly(r))


def _row(values: ArrayLike) -> str:
    return ",".join(repr(float(v)) for v in np.asarray(values, dtype=np.float64).reshape(-1)) + ","


def write_nnet(net: ReLUNetwork, path: str | PathLike[str], input_box: Box | None = None) -> None:
    """Write ``net`` as a ``.nnet`` file that :func:`read_nnet` reads back to the same function.

    The normalization rows are written as means 0 and ranges 1 (the weights are the
    network's own, at full ``repr`` precision), so every NNet reader computes ``net``
    exactly inside ``input_box``, written as the minimums and maximums.

    Parameters
    ----------
    net : ReLUNetwork
    path : str or path-like
    input_box : Box, optional
        The input domain (shape ``(n_in,)``); default: no clipping (the largest finite
        floats).
    """
    if not isinstance(net, ReLUNetwork):
        raise TypeError(f"`net` must be a ReLUNetwork; got {type(net).__name__}.")
    big = float(np.finfo(np.float64).max)
    if input_box is None:
        lo, hi = np.full(net.n_in, -big), np.full(net.n_in, big)
    else:
        if not isinstance(input_box, Box) or input_box.is_batch or input_box.dim != net.n_in:
            raise ShapeError(f"`input_box` must be a single Box of dimension {net.n_in}; got {input_box!r}.")
        lo, hi = np.maximum(input_box.lower, -big), np.minimum(input_box.upper, big)
    widths = net.widths
    out = [
        "// Neural network written by milpreach (normalization: means 0, ranges 1)",
        f"{net.n_layers},{net.n_in},{net.n_out},{max(widths)},",
        ",".join(str(w) for w in widths) + ",",
        "0,",
        _row(lo),
        _row(hi),
        _row(np.zeros(net.n_in + 1)),
        _row(np.ones(net.n_in + 1)),
    ]
    for W, b in zip(net.weights, net.biases, strict=True):
        out.extend(_row(row) for row in W)
        out.extend(_row([v]) for v in b)
    Path(path).write_text("\n".join(out) + "\n")
