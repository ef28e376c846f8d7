"""Step-wise reachability of an NNDM: IBP, per-step CROWN and the paper's Theorem 1 recursion.

The shared result type :class:`ReachResult` and the input checks of every reach method live
here too; :mod:`milpreach.bounds.reach` registers the methods by name.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from milpreach.bounds.crown import crown_preactivations
from milpreach.bounds.ibp import ibp_preactivations
from milpreach.bounds.linear import LinearBounds, concretize
from milpreach.bounds.ops import NUMPY, ArrayOps
from milpreach.core.errors import ShapeError, ValidationError
from milpreach.core.nndm import NNDM
from milpreach.core.sets import Box
from milpreach.core.validation import FloatArray, as_float_array, check_finite, readonly

__all__ = [
    "ReachResult",
    "control_boxes",
    "recursion_bounds",
    "skip_connection",
    "stack_boxes",
    "step_bounds",
    "substitute",
    "substitute_steps",
]


@dataclass(frozen=True, eq=False)
class ReachResult:
    """Bounds on the states ``x_1..x_k`` of a perturbed NNDM trajectory.

    Attributes
    ----------
    method : str
        The reach method that produced the result.
    boxes : tuple of Box
        ``R_1..R_k``: every reachable ``x_i`` lies in ``boxes[i - 1]``.
    bounds : tuple of LinearBounds or None
        Relaxed methods: linear bounds of ``x_i`` in ``(x_0, u_0, ..., u_{i-1})`` over the
        domain ``x0 × U_0 × ... × U_{i-1}`` (for ``ibp`` and ``per-step`` these are the
        constant bounds of the box); None for ``exact``.
    sound : bool
        True when every box is a proven outer bound. Relaxed methods always are; ``exact``
        is sound when every MILP closed or its dual bound was used.
    step_bounds : tuple of LinearBounds or None
        One-step bounds of ``x_{i+1}`` in ``(x_i, u_i)`` (``per-step``, ``recursion``).
    info : dict
        Method-specific facts (MILP statuses, gaps, node counts, ...).
    """

    method: str
    boxes: tuple[Box, ...]
    bounds: tuple[LinearBounds, ...] | None
    sound: bool = True
    step_bounds: tuple[LinearBounds, ...] | None = None
    info: dict[str, Any] = field(default_factory=dict)

    @property
    def horizon(self) -> int:
        """Number of steps ``k``."""
        return len(self.boxes)

    def volumes(self) -> FloatArray:
        """Volume (area in 2-D) of each box, shape ``(k,)`` (``(k, batch)`` for a batch)."""
        return np.array([b.volume() for b in self.boxes])


# ---------------------------------------------------------------------- validation
def _check_dyn(dyn: Any) -> None:
    if not isinstance(dyn, NNDM):
        raise TypeError(f"`dyn` must be an NNDM; got {type(dyn).__name__}.")


def _x0_box(dyn: NNDM, x0: Any) -> Box:
    _check_dyn(dyn)
    box = x0 if isinstance(x0, Box) else Box.point(as_float_array("x0", x0))
    if box.dim != dyn.state_dim:
        raise ShapeError(f"`x0` has dimension {box.dim}; expected {dyn.state_dim} (the NNDM's state_dim).")
    return box


def control_boxes(dyn: NNDM, us: ArrayLike, eps: ArrayLike) -> list[Box]:
    """The boxes ``[u_i - eps_i, u_i + eps_i]`` for nominal controls ``us``, validated.

    Parameters
    ----------
    us : array_like, shape ``(k, n_u)`` (``(k,)`` when ``n_u == 1``)
    eps : float or array_like, shape ``(n_u,)`` or ``(k, n_u)``; every entry finite and >= 0.
    """
    _check_dyn(dyn)
    U = as_float_array("us", us)
    nu = dyn.control_dim
    if U.ndim == 1 and nu == 1:
        U = U[:, None]
    if U.ndim != 2 or U.shape[1] != nu:
        raise ShapeError(f"`us` has shape {U.shape}; expected (k, {nu}), one row of {nu} controls per step.")
    if U.shape[0] == 0:
        raise ValidationError("`us` is empty; expected at least one step of controls.")
    check_finite("us", U)
    E = as_float_array("eps", eps)
    if not np.all(np.isfinite(E)) or np.any(E < 0):
        shown = E.item() if E.ndim == 0 else E.tolist()
        raise ValidationError(f"`eps` must be a finite number >= 0; got {shown}.")
    try:
        E = np.broadcast_to(E, U.shape)
    except ValueError:
        raise ShapeError(f"`eps` has shape {E.shape}; expected a scalar, ({nu},) or {U.shape}.") from None
    return [Box._trusted(U[i] - E[i], U[i] + E[i]) for i in range(U.shape[0])]


def _check_controls(dyn: NNDM, controls: Sequence[Box]) -> list[Box]:
    boxes = list(controls)
    if not boxes:
        raise ValidationError("`controls` is empty; expected at least one control box.")
    for i, b in enumerate(boxes):
        if not isinstance(b, Box) or b.dim != dyn.control_dim:
            raise ShapeError(f"`controls[{i}]` must be a Box of dimension {dyn.control_dim}; got {b!r}.")
    return boxes


# ---------------------------------------------------------------------- one step
def _batched(box: Box) -> tuple[FloatArray, FloatArray]:
    return np.atleast_2d(box.lower), np.atleast_2d(box.upper)


def step_bounds(dyn: NNDM, state: Box, control: Box) -> LinearBounds:
    r"""CROWN bounds of :math:`x^+ = x + dt\, f(x, u)` in :math:`(x, u)` over ``state × control``.

    The skip connection enters exactly: :math:`A = [I\;0] + dt\,A_f`, :math:`b = dt\,b_f`
    (the paper's eq. 5, the symbolic linear bound of one step). Batched boxes give
    batched bounds.
    """
    dom = Box.product(state, control)
    lo, hi = _batched(dom)
    _, _, (A_lo, b_lo, A_up, b_up) = crown_preactivations(dyn.net, lo, hi)
    A_lo, b_lo, A_up, b_up = skip_connection(A_lo, b_lo, A_up, b_up, dyn.state_dim, dyn.dt)
    if not dom.is_batch:
        A_lo, b_lo, A_up, b_up = A_lo[0], b_lo[0], A_up[0], b_up[0]
    return LinearBounds._trusted(A_lo, b_lo, A_up, b_up, dom)


def skip_connection(
    A_lo: Any, b_lo: Any, A_up: Any, b_up: Any, nx: int, dt: float, ops: ArrayOps = NUMPY
) -> tuple[Any, Any, Any, Any]:
    r"""Bounds of :math:`x^+ = x + dt\, f(x, u)` from bounds ``A z + b`` of :math:`f` in :math:`z = (x, u)`.

    :math:`A^+ = [I\;0] + dt\, A`, :math:`b^+ = dt\, b`: the state enters exactly.
    """
    eye = np.zeros((nx, A_lo.shape[-1]))
    eye[:, :nx] = np.eye(nx)
    E = ops.asarray(eye)
    return E + dt * A_lo, dt * b_lo, E + dt * A_up, dt * b_up


def _constant_bounds(box: Box, domain: Box) -> LinearBounds:
    """The bounds ``lower <= g <= upper`` with zero slopes, over ``domain``."""
    shape = (*box.lower.shape, domain.dim)
    zero = np.zeros(shape)
    return LinearBounds(zero, box.lower, zero, box.upper, domain)


# ---------------------------------------------------------------------- methods
def _reach_ibp(dyn: NNDM, x0: Box, controls: list[Box]) -> ReachResult:
    boxes: list[Box] = []
    R = x0
    for U in controls:
        lo, hi = _batched(Box.product(R, U))
        _, (f_lo, f_hi) = ibp_preactivations(dyn.net, lo, hi)
        rl, rh = _batched(R)
        nxt_lo, nxt_hi = rl + dyn.dt * f_lo, rh + dyn.dt * f_hi
        if not R.is_batch:
            nxt_lo, nxt_hi = nxt_lo[0], nxt_hi[0]
        R = Box._trusted(nxt_lo, nxt_hi)
        boxes.append(R)
    doms = _domains(x0, controls)
    return ReachResult("ibp", tuple(boxes), tuple(_constant_bounds(b, d) for b, d in zip(boxes, doms, strict=True)))


def _domains(x0: Box, controls: list[Box]) -> list[Box]:
    return [Box.product(x0, *controls[: i + 1]) for i in range(len(controls))]


def _reach_per_step(dyn: NNDM, x0: Box, controls: list[Box]) -> ReachResult:
    boxes: list[Box] = []
    steps: list[LinearBounds] = []
    R = x0
    for U in controls:
        S = step_bounds(dyn, R, U)
        R = S.box()
        steps.append(S)
        boxes.append(R)
    doms = _domains(x0, controls)
    bounds = tuple(_constant_bounds(b, d) for b, d in zip(boxes, doms, strict=True))
    return ReachResult("per-step", tuple(boxes), bounds, step_bounds=tuple(steps))


def _stacked(step: LinearBounds) -> FloatArray:
    """``[[A_up, b_up], [A_lo, b_lo]]`` of a one-step bound, shape ``(batch, 2 n_x, n_x + n_u + 1)``."""
    up = np.concatenate([step.upper_A, step.upper_b[..., None]], axis=-1)
    lo = np.concatenate([step.lower_A, step.lower_b[..., None]], axis=-1)
    S = np.concatenate([up, lo], axis=-2)
    return S if S.ndim == 3 else S[None]


def substitute(M: Any, S: Any, nx: int, ops: ArrayOps = NUMPY) -> Any:
    r"""One substitution of Theorem 1: rows bounding from above, in ``y``, rewritten through ``y``'s bounds.

    ``M`` holds upper-bound rows whose first ``nx`` columns are the coefficients on ``y``
    (lower bounds travel as upper bounds of their negation); ``S`` stacks
    ``[[C_up, c_up], [C_lo, c_lo]]``, the linear bounds of ``y`` with the bias as the last
    column. A positive coefficient takes ``y``'s upper bound, a negative one its lower:

    .. math:: [M_y^+\;\; M_y^-] \begin{bmatrix} [C_{up}\; c_{up}] \\ [C_{lo}\; c_{lo}] \end{bmatrix},

    the rows' new coefficients on ``S``'s variables and, last column, the bias they pick up.
    """
    My = ops.cols(M, 0, nx)
    return ops.matmul(ops.hcat([ops.pos(My), ops.neg(My)]), S)


def substitute_steps(stacked: Sequence[Any], nx: int, ops: ArrayOps = NUMPY) -> Any:
    """Theorem 1 on stacked one-step bounds; returns ``[[W_up, b_up], [-W_lo, -b_lo]]``.

    ``stacked[j]`` is ``[[A_up, b_up], [A_lo, b_lo]]`` of ``x_{j+1}`` in ``(x_j, u_j)``.
    The one-step bounds are substituted backwards (:func:`substitute`); the running
    matrix has columns ``[x_j | u_j .. u_{k-1} | 1]``.
    """
    last = stacked[-1]
    M = ops.vcat([ops.rows(last, 0, nx), -ops.rows(last, nx)])
    for S in reversed(stacked[:-1]):
        new = substitute(M, S, nx, ops)
        ncol = M.shape[-1]
        M = ops.hcat([ops.cols(new, 0, -1), ops.cols(M, nx, ncol - 1), ops.cols(M, ncol - 1) + ops.cols(new, -1)])
    return M


def recursion_bounds(steps: Sequence[LinearBounds], nx: int) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    r"""Theorem 1: substitute one-step bounds backwards into linear bounds of ``x_k``.

    ``steps[j]`` bounds ``x_{j+1}`` in ``(x_j, u_j)``. Returns ``(W_lo, b_lo, W_up, b_up)``
    bounding ``x_k`` (``k = len(steps)``) in ``(x_0, u_0, ..., u_{k-1})``, with a leading
    batch axis:

    .. math::
        \underline W_{i+1} = (\underline W_i)_+ \underline S + (\underline W_i)_- \overline S,
        \quad
        \overline W_{i+1} = (\overline W_i)_+ \overline S + (\overline W_i)_- \underline S,

    where :math:`S` is the one-step bound of the state being eliminated (the identity on
    the control columns), and likewise for the biases.
    """
    return _split(substitute_steps([_stacked(s) for s in steps], nx), nx)


def _split(M: FloatArray, nx: int) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    return -M[:, nx:, :-1], -M[:, nx:, -1], M[:, :nx, :-1], M[:, :nx, -1]


def _reach_recursion(dyn: NNDM, x0: Box, controls: list[Box]) -> ReachResult:
    if not x0.is_batch and not any(U.is_batch for U in controls):
        return _reach_recursion_single(dyn, x0, controls)
    boxes: list[Box] = []
    steps: list[LinearBounds] = []
    stacked: list[FloatArray] = []
    bounds: list[LinearBounds] = []
    R = x0
    nx = dyn.state_dim
    dom = x0
    for U in controls:
        S = step_bounds(dyn, R, U)
        steps.append(S)
        stacked.append(_stacked(S))
        W_lo, b_lo, W_up, b_up = _split(substitute_steps(stacked, nx), nx)
        dom = Box.product(dom, U)  # (x_0, u_0, .., u_k)
        lb = LinearBounds._trusted(W_lo, b_lo, W_up, b_up, dom)
        R = lb.box()
        bounds.append(lb)
        boxes.append(R)
    return ReachResult("recursion", tuple(boxes), tuple(bounds), step_bounds=tuple(steps))


def _recursion_chain(
    dyn: NNDM, x_lo: FloatArray, x_hi: FloatArray, u_lo: FloatArray, u_hi: FloatArray
) -> list[tuple[FloatArray, ...]]:
    r"""Theorem 1 + Corollary 1 on one (unbatched) box, trusted, on bare arrays.

    The arithmetic of :func:`step_bounds`, :func:`substitute_steps` and
    :meth:`LinearBounds.box` in the same order on the same operands (so the same floats),
    without the objects: ``x_lo, x_hi`` ``(n_x,)``, ``u_lo, u_hi`` ``(N, n_u)``. The bounds
    of ``x_k`` need every one-step bound before it substituted backwards, and the signs
    split at every substitution, so each ``k`` redoes its chain: reusing ``x_{k-1}``'s
    coefficients (substituting forwards) gives other, looser bounds.

    Returns
    -------
    list of tuple
        Per step ``k = 1..N``: ``(S_lo, s_lo, S_up, s_up, W_lo, b_lo, W_up, b_up, lo, hi)``,
        the one-step bounds of ``x_k`` in ``(x_{k-1}, u_{k-1})``, the bounds of ``x_k`` in
        ``(x_0, u_0, .., u_{k-1})`` and its box.
    """
    net, nx, dt = dyn.net, dyn.state_dim, dyn.dt
    nu = u_lo.shape[1]
    n_in = nx + nu
    split = np.empty((2 * nx, 2 * nx))
    eye = np.zeros((nx, n_in))
    eye[:, :nx] = np.eye(nx)
    out: list[tuple[FloatArray, ...]] = []
    stacked: list[FloatArray] = []
    r_lo, r_hi = x_lo, x_hi
    d_lo, d_hi = x_lo, x_hi
    for k in range(u_lo.shape[0]):
        lo1 = np.concatenate([r_lo, u_lo[k]])
        hi1 = np.concatenate([r_hi, u_hi[k]])
        _, _, (A_lo, b_lo, A_up, b_up) = crown_preactivations(net, lo1[None], hi1[None])
        S_lo, s_lo, S_up, s_up = eye + dt * A_lo[0], dt * b_lo[0], eye + dt * A_up[0], dt * b_up[0]
        S = np.concatenate(
            [np.concatenate([S_up, s_up[:, None]], axis=1), np.concatenate([S_lo, s_lo[:, None]], axis=1)]
        )
        stacked.append(S)
        # substitute_steps' running matrix [x_j | u_j .. u_k | 1], kept in place: each
        # substitution (the same product of the same operands as substitute()) writes
        # u_{j-1}'s block and carries x_{j-1}'s block and the bias on
        M = np.empty((2 * nx, nx + (k + 1) * nu + 1))
        last = np.concatenate([S[:nx], -S[nx:]])
        M[:, nx + k * nu : -1] = last[:, nx:-1]
        coef, bias = last[:, :nx], last[:, -1]
        for j in range(k, 0, -1):
            np.maximum(coef, 0.0, out=split[:, :nx])
            np.minimum(coef, 0.0, out=split[:, nx:])
            new = split @ stacked[j - 1]
            M[:, nx + (j - 1) * nu : nx + j * nu] = new[:, nx:-1]
            coef, bias = new[:, :nx], bias + new[:, -1]
        M[:, :nx], M[:, -1] = coef, bias
        W_lo, c_lo, W_up, c_up = -M[nx:, :-1], -M[nx:, -1], M[:nx, :-1], M[:nx, -1]
        d_lo, d_hi = np.concatenate([d_lo, u_lo[k]]), np.concatenate([d_hi, u_hi[k]])
        c, r = (d_lo + d_hi) / 2.0, (d_hi - d_lo) / 2.0
        lo = concretize(W_lo, c_lo, c, r, upper=False)
        hi = concretize(W_up, c_up, c, r, upper=True)
        r_lo, r_hi = np.minimum(lo, hi), np.maximum(lo, hi)
        out.append((S_lo, s_lo, S_up, s_up, W_lo, c_lo, W_up, c_up, r_lo, r_hi))
    return out


def _reach_recursion_single(dyn: NNDM, x0: Box, controls: list[Box]) -> ReachResult:
    """:func:`_reach_recursion` on one box: :func:`_recursion_chain`, wrapped."""
    u_lo = np.stack([U.lower for U in controls])
    u_hi = np.stack([U.upper for U in controls])
    chain = _recursion_chain(dyn, x0.lower, x0.upper, u_lo, u_hi)
    boxes: list[Box] = []
    steps: list[LinearBounds] = []
    bounds: list[LinearBounds] = []
    R = x0
    dom = x0
    for U, (S_lo, s_lo, S_up, s_up, W_lo, b_lo, W_up, b_up, lo, hi) in zip(controls, chain, strict=True):
        steps.append(LinearBounds._trusted(S_lo, s_lo, S_up, s_up, Box.product(R, U)))
        dom = Box.product(dom, U)
        bounds.append(LinearBounds._trusted(W_lo, b_lo, W_up, b_up, dom))
        R = Box._trusted(lo, hi)
        boxes.append(R)
    return ReachResult("recursion", tuple(boxes), tuple(bounds), step_bounds=tuple(steps))


def stack_boxes(boxes: Sequence[Box]) -> tuple[FloatArray, FloatArray]:
    """Lower and upper arrays of a list of boxes, shape ``(k, n)`` each."""
    return readonly(np.stack([b.lower for b in boxes])), readonly(np.stack([b.upper for b in boxes]))
