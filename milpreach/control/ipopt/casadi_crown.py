"""The paper's reachable sets as CasADi expressions of the nominal controls.

CROWN, the one-step bound and the recursion of Theorem 1 + Corollary 1, built by the
formulas of ``bounds/`` (:mod:`milpreach.bounds.crown`, :mod:`milpreach.bounds.recursion`)
with the CasADi operations of :mod:`milpreach.control.ipopt.casadi_ops`, so IPOPT
differentiates the reachable sets ``R_i(x_k, û)`` (Problem 3). This module only adapts:
it makes the symbols, calls those formulas and arranges the results. Neuron stability is
an ``if_else``, so one expression graph serves every point. The builders (``*_sx``) take
``SX`` or ``MX`` expressions and return the same kind: ``SX`` is a graph of scalar
operations, ``MX`` one of matrix operations (far fewer nodes); :func:`reach_function`
builds ``MX`` by default.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np
from numpy.typing import ArrayLike

from milpreach.bounds.crown import affine_back, backward, concretize, relu_relaxation
from milpreach.bounds.recursion import skip_connection, substitute_steps
from milpreach.control.ipopt.casadi_ops import CASADI, dm
from milpreach.core.errors import ShapeError, ValidationError
from milpreach.core.network import ReLUNetwork
from milpreach.core.nndm import NNDM
from milpreach.core.validation import FloatArray, as_float_array, check_positive_int

__all__ = [
    "SXBounds",
    "crown_sx",
    "network_sx",
    "nominal_rollout_sx",
    "reach_function",
    "recursion_boxes_sx",
    "relu_relaxation_sx",
    "step_bounds_sx",
]

SX = ca.SX
_SYMBOLIC = ("MX", "SX")


def _kind(*exprs: Any) -> Any:
    """``ca.MX`` if any expression is MX, else ``ca.SX`` (the type new constants must take)."""
    return ca.MX if any(isinstance(e, ca.MX) for e in exprs) else SX


@dataclass(frozen=True)
class SXBounds:
    """Symbolic linear bounds ``A_lo z + b_lo <= g(z) <= A_up z + b_up`` (CasADi SX or MX).

    Attributes
    ----------
    lower_A, upper_A : casadi.SX or casadi.MX, shape ``(m, n)``
    lower_b, upper_b : casadi.SX or casadi.MX, shape ``(m, 1)``
    """

    lower_A: Any
    lower_b: Any
    upper_A: Any
    upper_b: Any


def network_sx(net: ReLUNetwork, z: Any) -> Any:
    """``net(z)`` as a CasADi expression (ReLU as ``fmax(., 0)``), ``z`` of shape ``(n_in, 1)``."""
    last = net.n_layers - 1
    for i, (W, b) in enumerate(zip(net.weights, net.biases, strict=True)):
        z = ca.mtimes(dm(W), z) + dm(b)
        if i < last:
            z = ca.fmax(z, 0.0)
    return z


def nominal_rollout_sx(dyn: NNDM, x: Any, us: list[Any]) -> list[Any]:
    r"""Nominal states :math:`\hat x_0 = x, \hat x_{i+1} = \hat x_i + dt\, f(\hat x_i, \hat u_i)`."""
    states = [x]
    for u in us:
        states.append(states[-1] + dyn.dt * network_sx(dyn.net, ca.vertcat(states[-1], u)))
    return states


def relu_relaxation_sx(lo: Any, hi: Any) -> tuple[Any, Any, Any]:
    r"""The CROWN relaxation of ``relu`` on ``[lo, hi]`` as SX or MX: ``(upper slope, upper intercept, lower slope)``.

    :func:`milpreach.bounds.crown.relu_relaxation` with the CasADi operations: each case
    is an ``if_else``, so one graph serves every stability pattern and its derivative is
    that of the relaxation actually in force.
    """
    return relu_relaxation(lo, hi, CASADI)


def _backward_to_first(net: ReLUNetwork, j: int, relax: list[tuple[Any, Any, Any]]) -> tuple[Any, Any]:
    """Rows ``[W_j; -W_j]`` (upper bounds of layer ``j``'s output and of its negation) pushed
    back through every hidden layer, stopping before the first affine layer.

    Returns ``(lam, bias)``: layer ``j``'s output is bounded by ``lam z_1 + bias``
    row-wise in the first layer's pre-activation ``z_1 = W_0 z + b_0``
    (:func:`milpreach.bounds.crown.backward` with ``keep_first``).
    """
    W, b = net.weights[j], net.biases[j]
    rows, bias = dm(np.concatenate([W, -W])), dm(np.concatenate([b, -b]))
    return backward(net.weights, net.biases, relax, rows, bias, j - 1, CASADI, keep_first=True)


def _backward(net: ReLUNetwork, j: int, relax: list[tuple[Any, Any, Any]], kind: Any) -> SXBounds:
    """Bounds of affine layer ``j``'s output in the network input (``crown._backward``).

    A lower bound is minus an upper bound of the negation: the rows ``[W; -W]`` run one
    upper pass, positive coefficients taking the upper line and negative ones the lower.
    """
    m = net.weights[j].shape[0]
    if j == 0:  # an affine network: its own linear bounds, exactly
        W, b = dm(net.weights[0]), dm(net.biases[0])
        return SXBounds(kind(W), kind(b), kind(W), kind(b))
    lam, bias = _backward_to_first(net, j, relax)
    lam, bias = affine_back(lam, bias, net.weights[0], net.biases[0], CASADI)
    return SXBounds(-lam[m:, :], -bias[m:], lam[:m, :], bias[:m])


def _preactivation_box(
    net: ReLUNetwork, j: int, relax: list[tuple[Any, Any, Any]], z1: Any, radius: Any
) -> tuple[Any, Any]:
    r"""CROWN bounds of hidden layer ``j``'s pre-activation over the input box.

    Equal to concretizing :func:`_backward` (:math:`A c \pm |A| r + b` with
    :math:`A = \Lambda W_0`, :math:`b = \beta + \Lambda b_0`), but arranged as
    :math:`\Lambda (W_0 c + b_0) + \beta \pm |\Lambda W_0| r` so the center term is a
    matrix-vector product and :math:`\Lambda W_0` is formed only for the input columns
    whose radius is not a structural zero (the state columns of the first step).
    """
    m = net.weights[j].shape[0]
    cols = [k for k in range(net.n_in) if not radius[k].is_zero()]
    lam, bias = _backward_to_first(net, j, relax)
    val = CASADI.rowdot(lam, z1) + bias
    if cols:
        A = CASADI.mul_const(lam, net.weights[0][:, cols])
        val = val + CASADI.rowdot(CASADI.abs(A), radius[cols])
    return -val[m:], val[:m]


def crown_sx(net: ReLUNetwork, center: Any, radius: Any) -> SXBounds:
    r"""CROWN bounds of ``net`` over the box ``center ± radius`` (SX or MX column vectors).

    Intermediate bounds of every hidden layer come from CROWN on the prefix network, the
    first layer from interval arithmetic (exact for an affine map), exactly as
    :func:`milpreach.bounds.crown.crown_preactivations`.
    """
    relax: list[tuple[Any, Any, Any]] = []
    W0, b0 = dm(net.weights[0]), dm(net.biases[0])
    z1 = ca.mtimes(W0, center) + b0
    for j in range(net.n_layers - 1):
        if j == 0:
            rad = ca.mtimes(ca.fabs(W0), radius)
            lo, hi = z1 - rad, z1 + rad
        else:
            lo, hi = _preactivation_box(net, j, relax, z1, radius)
        relax.append(relu_relaxation(lo, hi, CASADI))
    return _backward(net, net.n_layers - 1, relax, _kind(center, radius))


def step_bounds_sx(dyn: NNDM, center: Any, radius: Any) -> SXBounds:
    r"""Bounds of :math:`x^+ = x + dt\, f(x, u)` in :math:`(x, u)` over a box (``reach.step_bounds``).

    ``center``/``radius`` have ``n_x + n_u`` rows, state first. The skip connection is
    exact: :math:`A = [I\;0] + dt\,A_f`, :math:`b = dt\,b_f`.
    """
    f = crown_sx(dyn.net, center, radius)
    return SXBounds(*skip_connection(f.lower_A, f.lower_b, f.upper_A, f.upper_b, dyn.state_dim, dyn.dt, CASADI))


def recursion_boxes_sx(dyn: NNDM, x: Any, us: list[Any], eps: FloatArray) -> list[tuple[Any, Any]]:
    r"""The boxes ``R_1..R_N`` of the recursion (Theorem 1 + Corollary 1) as CasADi expressions.

    Parameters
    ----------
    dyn : NNDM
    x : casadi.SX or casadi.MX, shape ``(n_x, 1)``
        The initial state (a point: the box ``R_0 = {x}``).
    us : list of casadi.SX or casadi.MX, each ``(n_u, 1)``
        Nominal controls; step ``i`` takes any input in ``[û_i - eps, û_i + eps]``.
    eps : ndarray, shape ``(n_u,)``
        Perturbation radius per control.

    Returns
    -------
    list of (lower, upper)
        Column vectors ``(n_x, 1)`` of the inputs' kind: ``R_i = [lower_i, upper_i]`` for ``i = 1..N``.

    Notes
    -----
    Step ``j``'s one-step CROWN bound is taken over ``R_j × [û_j ± eps]`` (the box of the
    previous step), the linear bounds are substituted back to ``(x, û_0..û_j)`` without
    wrapping, then concretized over ``{x} × Π [û_i ± eps]``, as
    :func:`milpreach.bounds.reach.reach` with ``method="recursion"`` does.
    """
    nx = dyn.state_dim
    e = dm(eps)
    kind = _kind(x, *us)
    c_state, r_state = x, kind.zeros(nx, 1)
    centers: list[Any] = [x]
    radii: list[Any] = [kind.zeros(nx, 1)]
    stacked: list[Any] = []
    boxes: list[tuple[Any, Any]] = []
    for u in us:
        # numpy takes the center and radius of [u - eps, u + eps]; u and eps are the same
        # numbers up to rounding, and a constant radius keeps the graph small
        c_u, r_u = u, kind(e)
        S = step_bounds_sx(dyn, ca.vertcat(c_state, c_u), ca.vertcat(r_state, r_u))
        stacked.append(ca.vertcat(ca.horzcat(S.upper_A, S.upper_b), ca.horzcat(S.lower_A, S.lower_b)))
        centers.append(c_u)
        radii.append(r_u)
        M = substitute_steps(stacked, nx, CASADI)
        c, r = ca.vertcat(*centers), ca.vertcat(*radii)
        W_up, b_up = M[:nx, :-1], M[:nx, -1]
        W_lo, b_lo = -M[nx:, :-1], -M[nx:, -1]
        lo = concretize(W_lo, b_lo, c, r, False, CASADI)
        hi = concretize(W_up, b_up, c, r, True, CASADI)
        # As LinearBounds.box(): rounding can leave lo a hair above hi for exact bounds.
        lo, hi = ca.fmin(lo, hi), ca.fmax(lo, hi)
        boxes.append((lo, hi))
        c_state, r_state = (lo + hi) / 2.0, (hi - lo) / 2.0
    return boxes


def _eps_vector(dyn: NNDM, eps: ArrayLike) -> FloatArray:
    E = as_float_array("eps", eps)
    if not np.all(np.isfinite(E)) or np.any(E < 0):
        shown = E.item() if E.ndim == 0 else E.tolist()
        raise ValidationError(f"`eps` must be a finite number >= 0; got {shown}.")
    nu = dyn.control_dim
    if E.ndim == 0:
        E = np.full(nu, float(E))
    if E.shape != (nu,):
        raise ShapeError(f"`eps` has shape {E.shape}; expected a scalar or ({nu},), one radius per control.")
    return E


def reach_function(dyn: NNDM, horizon: int, eps: ArrayLike, symbolic: str = "MX") -> ca.Function:
    r"""One CasADi function ``reach(x, u) -> (lower, upper)`` for the recursion boxes.

    Parameters
    ----------
    dyn : NNDM
    horizon : int
        ``N``, the number of steps.
    eps : float or array_like, shape ``(n_u,)``
        Perturbation radius per control (baked into the function).
    symbolic : {"MX", "SX"}
        The expression graph: matrix operations (``"MX"``, default) or scalar ones
        (``"SX"``). Both give the same boxes (to rounding); MX evaluates and builds
        faster. An MX function called on SX symbols is inlined as SX.

    Returns
    -------
    casadi.Function
        Inputs ``x`` (``(n_x, 1)``) and ``u`` (``(N n_u, 1)``, step-major: ``û_0`` first);
        outputs ``lower`` and ``upper`` of shape ``(n_x, N)``, column ``i`` bounding
        ``x_{i+1}``. Call it on numbers, or on SX/MX symbols to embed it in an NLP.
    """
    if not isinstance(dyn, NNDM):
        raise TypeError(f"`dyn` must be an NNDM; got {type(dyn).__name__}.")
    N = check_positive_int("horizon", horizon)
    e = _eps_vector(dyn, eps)
    if symbolic not in _SYMBOLIC:
        raise ValidationError(f"`symbolic` must be one of {', '.join(map(repr, _SYMBOLIC))}; got {symbolic!r}.")
    kind = getattr(ca, symbolic)
    nx, nu = dyn.state_dim, dyn.control_dim
    x = kind.sym("x", nx)
    u = kind.sym("u", N * nu)
    boxes = recursion_boxes_sx(dyn, x, [u[i * nu : (i + 1) * nu] for i in range(N)], e)
    # dense outputs: callers read them as flat (n_x, N) arrays (a FunctionBuffer)
    lower = ca.densify(ca.horzcat(*[b[0] for b in boxes]))
    upper = ca.densify(ca.horzcat(*[b[1] for b in boxes]))
    return ca.Function("reach", [x, u], [lower, upper], ["x", "u"], ["lower", "upper"])
