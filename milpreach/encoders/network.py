r"""The exact encoding of a plain ReLU network ``y = f(x)`` over an input box, as a big-M MILP.

:func:`encode_network` reuses the NNDM compiler: the network is the one-step graph
``x_1 = 0 + f(u_0)`` (no skip term), so bounds, big-M rows and emitters are :func:`encode`'s.
"""

from __future__ import annotations

import weakref
from collections.abc import Mapping
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from milpreach.core.errors import ShapeError, ValidationError
from milpreach.core.network import ReLUNetwork
from milpreach.core.nndm import NNDM
from milpreach.core.sets import Box
from milpreach.core.validation import FloatArray, as_float_array
from milpreach.encoders.bigm import DEFAULT_BIG_M_LIMIT
from milpreach.encoders.encoding import BOUND_METHODS, Encoding, EncodingMap, EncodingStats, _check_box, encode
from milpreach.milp.model import MILPModel
from milpreach.solvers.highs import HighsSolver

__all__ = ["NetworkEncoding", "encode_network"]

#: The one-step NNDM of each network encoded so far (so its graph is built once).
_AS_NNDM: weakref.WeakKeyDictionary[ReLUNetwork, NNDM] = weakref.WeakKeyDictionary()


def _as_nndm(net: ReLUNetwork) -> NNDM:
    r"""``x_1 = x_0 + 1 \cdot g([x_0; u])`` with ``g`` ignoring ``x_0``: at ``x_0 = 0``, ``x_1 = f(u)``."""
    dyn = _AS_NNDM.get(net)
    if dyn is None:
        W0 = np.hstack([np.zeros((net.weights[0].shape[0], net.n_out)), net.weights[0]])
        padded = ReLUNetwork([W0, *net.weights[1:]], net.biases)
        dyn = _AS_NNDM[net] = NNDM(padded, state_dim=net.n_out, dt=1.0)
    return dyn


@dataclass(frozen=True, eq=False)
class NetworkEncoding:
    r"""A ReLU network over an input box as a big-M MILP; the interface of :class:`Encoding`.

    Variables: the inputs :math:`x \in X`, the pre-activations :math:`\hat z_l`, outputs
    :math:`z_l` and (for unstable neurons) binaries :math:`\delta_l` of every hidden layer,
    and the outputs :math:`y`:

    .. math::
        \hat z_0 = W_0 x + b_0, \quad \hat z_l = W_l z_{l-1} + b_l, \quad
        y = W_L z_{L-1} + b_L,

    with each ReLU in :func:`~milpreach.encoders.encode`'s big-M form. The model has no
    objective: add yours (e.g. :meth:`output_objective`) and constraints (rows on
    :meth:`output_columns`, or through :meth:`to_cvxpy`).

    Attributes
    ----------
    net : ReLUNetwork
    input_box : Box
    encoding : Encoding
        The underlying one-step NNDM encoding (``x_1 = 0 + f(u_0)``); in its
        :attr:`map` the inputs are role ``"u"`` at step 0, the outputs role ``"x"`` at
        step 1, hidden layer ``l`` has ``("pre" | "post" | "delta", 0, l)``, and ``n_out``
        columns ``("x", 0)`` are fixed at 0.
    """

    net: ReLUNetwork
    input_box: Box
    encoding: Encoding

    # ------------------------------------------------------------------ the shared interface
    @property
    def model(self) -> MILPModel:
        """The MILP (objective zero)."""
        return self.encoding.model

    @property
    def map(self) -> EncodingMap:
        """Columns back to ``(step, layer, neuron, role)`` (see the class attributes)."""
        return self.encoding.map

    @property
    def stats(self) -> EncodingStats:
        """Size and neuron stability counts."""
        return self.encoding.stats

    @property
    def n_binaries(self) -> int:
        """Number of binary columns (unstable neurons)."""
        return self.encoding.n_binaries

    def input_columns(self) -> NDArray[np.intp]:
        """Columns of the inputs, shape ``(n_in,)``."""
        return self.map.columns("u", 0)

    def output_columns(self) -> NDArray[np.intp]:
        """Columns of the outputs, shape ``(n_out,)``."""
        return self.map.columns("x", 1)

    def preactivation_bounds(self, layer: int) -> Box:
        """The bounds ``[l, u]`` (big-M constants) of hidden layer ``layer``."""
        Encoding._step(layer, self.net.n_layers - 2, "layer")
        return self.encoding.preactivation_bounds(0, layer)

    def output_bounds(self) -> Box:
        """The relaxed box of the outputs used as their column bounds."""
        return self.encoding.state_bounds(1)

    def output_objective(self, weights: int | ArrayLike) -> FloatArray:
        """The objective ``c`` with ``c' x = y[j]`` (an int ``j``) or ``weights' y`` (shape ``(n_out,)``)."""
        m = self.net.n_out
        if isinstance(weights, (int, np.integer)) and not isinstance(weights, bool):
            if not 0 <= weights < m:
                raise ValidationError(f"`weights` as an output index must be an integer in [0, {m}); got {weights}.")
            w = np.zeros(m)
            w[int(weights)] = 1.0
        else:
            w = as_float_array("weights", weights)
            if w.shape != (m,):
                raise ShapeError(f"`weights` has shape {w.shape}; expected ({m},) or an output index.")
        c = np.zeros(self.model.n_cols)
        c[self.output_columns()] = w
        return c

    def _point(self, x: ArrayLike) -> FloatArray:
        v = as_float_array("x", x)
        if v.shape != (self.net.n_in,):
            raise ShapeError(f"`x` has shape {v.shape}; expected ({self.net.n_in},).")
        return v

    def fix_inputs(self, x: ArrayLike) -> MILPModel:
        """The model with its inputs pinned to ``x`` (shape ``(n_in,)``)."""
        return self.encoding.fix_inputs(np.zeros(self.net.n_out), self._point(x)[None, :])

    def assignment(self, x: ArrayLike) -> FloatArray:
        """The full column vector of the forward pass at ``x`` (a feasible warm start)."""
        return self.encoding.assignment(np.zeros(self.net.n_out), self._point(x)[None, :])

    def inputs(self, solution: ArrayLike) -> FloatArray:
        """The inputs of a solution, shape ``(n_in,)``."""
        return self.map.value(solution, "u", 0)

    def outputs(self, solution: ArrayLike) -> FloatArray:
        """The encoded outputs of a solution, shape ``(n_out,)``."""
        return self.map.value(solution, "x", 1)

    def output_error(self, solution: ArrayLike) -> float:
        """Largest ``|encoded - net.forward(inputs)|`` of a solution (solver tolerances for an exact one)."""
        return float(np.abs(self.outputs(solution) - self.net.forward(self.inputs(solution))).max())

    def relaxed(self) -> NetworkEncoding:
        """The LP (triangle) relaxation: every binary in [0, 1]."""
        return replace(self, encoding=self.encoding.relaxed())

    def to_highs(self, options: Mapping[str, Any] | None = None) -> HighsSolver:
        """A :class:`~milpreach.solvers.highs.HighsSolver` built once from :attr:`model`."""
        return self.encoding.to_highs(options)

    def to_scipy(self) -> dict[str, Any]:
        """Keyword arguments for ``scipy.optimize.milp``."""
        return self.encoding.to_scipy()

    def to_cvxpy(self) -> tuple[dict[str, Any], list[Any]]:
        """The encoding as cvxpy objects to compose with your own problem.

        Returns
        -------
        variables : dict
            ``"columns"``: the expression of all columns; ``"input"``: ``(n_in,)``;
            ``"output"``: ``(n_out,)``.
        constraints : list of cvxpy.Constraint
        """
        xall, constraints = self.model.to_cvxpy()
        return {
            "columns": xall,
            "input": xall[self.input_columns()],
            "output": xall[self.output_columns()],
        }, constraints

    def __repr__(self) -> str:
        s = self.stats
        return (
            f"NetworkEncoding(widths={self.net.widths}, bounds={s.bounds!r}, cols={s.n_cols}, rows={s.n_rows}, "
            f"binaries={s.n_binaries}, stable={s.n_active + s.n_inactive}/{s.n_relu})"
        )


def encode_network(
    net: ReLUNetwork,
    input_box: Box | ArrayLike,
    bounds: str = "crown",
    *,
    big_m_limit: float = DEFAULT_BIG_M_LIMIT,
) -> NetworkEncoding:
    """Encode ``y = net(x)``, ``x`` in ``input_box``, as a big-M MILP.

    Parameters
    ----------
    net : ReLUNetwork
    input_box : Box or array_like, shape ``(n_in,)``
        The input set (a point is a degenerate box); must be finite.
    bounds : {"ibp", "crown", "unrolled", "obbt"}
        The pre-activation bounds (big-M constants), as in :func:`encode` (``"unrolled"``
        is ``"crown"`` for a single network).
    big_m_limit : float
        Largest allowed big-M constant (default 1e6).

    Returns
    -------
    NetworkEncoding

    Raises
    ------
    BigMError
        When a big-M constant is not finite or exceeds ``big_m_limit``.

    Examples
    --------
    >>> enc = encode_network(net, Box([-1, -1], [1, 1]))  # doctest: +SKIP
    >>> enc.to_highs().solve(enc.output_objective(0), sense="max").objective  # doctest: +SKIP
    """
    if not isinstance(net, ReLUNetwork):
        raise TypeError(f"`net` must be a ReLUNetwork; got {type(net).__name__}.")
    box = _check_box("input_box", input_box, net.n_in)
    if not isinstance(bounds, str) or bounds not in BOUND_METHODS:
        raise ValidationError(f"`bounds` must be one of {list(BOUND_METHODS)}; got {bounds!r}.")
    enc = encode(_as_nndm(net), 1, np.zeros(net.n_out), box, bounds=bounds, big_m_limit=big_m_limit)
    return NetworkEncoding(net, box, enc)
