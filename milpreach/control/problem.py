"""The robust tracking problem (the paper's Problem 1) and the data every formulation shares.

:class:`RobustTracking` holds the NNDM, costs, constraint sets, perturbation bound and
horizon, validated once; :func:`reach_linear_constraints` gives the affine state
constraints of the ``reach-linear`` formulation used by both IPOPT and HiGHS.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from milpreach.bounds.reach import reach_boxes
from milpreach.core import tolerances as tol
from milpreach.core.errors import ShapeError, ValidationError
from milpreach.core.nndm import NNDM
from milpreach.core.sets import Box, HPolytope, pontryagin_difference
from milpreach.core.validation import FloatArray, as_float_array, as_vector, check_finite, check_positive_int, readonly

__all__ = [
    "ReachLinear",
    "RobustTracking",
    "as_hpolytope",
    "box_in_polytope_violation",
    "reach_linear_bounds",
    "reach_linear_constraints",
    "state_constraint_blocks",
]

StateSet = Box | HPolytope


def as_hpolytope(S: Box | HPolytope) -> HPolytope:
    """``S`` as ``{x : H x <= h}`` (a box becomes ``[I; -I] x <= [upper; -lower]``)."""
    if isinstance(S, HPolytope):
        return S
    if isinstance(S, Box):
        return HPolytope.from_box(S)
    raise TypeError(f"expected a Box or an HPolytope; got {type(S).__name__}.")


def box_in_polytope_violation(P: HPolytope, lower: FloatArray, upper: FloatArray) -> FloatArray:
    r"""How far boxes ``[lower, upper]`` stick out of ``P = {x : H x <= h}``, per row of ``H``.

    The box lies in ``P`` iff :math:`H_+ u + H_- l \le h` (the support function of the
    box in each row); returns :math:`H_+ u + H_- l - h`, shape ``(..., k)``: ``<= 0``
    means inside.
    """
    Hp, Hn = np.maximum(P.H, 0.0), np.minimum(P.H, 0.0)
    return np.asarray(upper @ Hp.T + lower @ Hn.T - P.h, dtype=np.float64)


def _sym_psd(name: str, value: ArrayLike, n: int, what: str, scalar_ok: bool) -> FloatArray:
    M = as_float_array(name, value)
    if M.ndim == 0:
        if not scalar_ok:
            raise ShapeError(
                f"`{name}` is a scalar; expected a ({n}, {n}) matrix for the {n} {what} "
                "(a scalar is accepted only when there is one control)."
            )
        M = M.reshape(1, 1)
    if M.shape != (n, n):
        raise ShapeError(f"`{name}` has shape {M.shape}; expected ({n}, {n}) to match the NNDM's {n} {what}.")
    check_finite(name, M)
    scale = max(1.0, float(np.abs(M).max()))
    asym = np.abs(M - M.T)
    if asym.max() > tol.SYMMETRY * scale:
        i, j = (int(k) for k in np.unravel_index(np.argmax(asym), asym.shape))
        raise ValidationError(
            f"`{name}` must be symmetric; {name}[{i}, {j}] = {float(M[i, j])!r} "
            f"but {name}[{j}, {i}] = {float(M[j, i])!r}."
        )
    M = (M + M.T) / 2.0
    low = float(np.linalg.eigvalsh(M).min())
    if low < -tol.SYMMETRY * scale:
        raise ValidationError(f"`{name}` must be positive semidefinite; its smallest eigenvalue is {low:.6g}.")
    return readonly(np.ascontiguousarray(M))


def _state_set(name: str, S: Any, n: int, interior: bool) -> StateSet:
    if not isinstance(S, (Box, HPolytope)):
        raise TypeError(f"`{name}` must be a Box or an HPolytope; got {type(S).__name__}.")
    if isinstance(S, Box) and S.is_batch:
        raise ShapeError(f"`{name}` must be a single Box; got a batch of {S.batch_size} boxes.")
    if S.dim != n:
        raise ShapeError(f"`{name}` has dimension {S.dim}; expected {n} to match the NNDM's {n} states.")
    if interior:
        _check_origin_interior(name, S)
    return S


def _check_origin_interior(name: str, S: StateSet) -> None:
    """The paper's standing assumption: the constraint sets hold the origin in their interior."""
    if isinstance(S, Box):
        bad = np.flatnonzero((S.lower >= 0.0) | (S.upper <= 0.0))
        if bad.size:
            i = int(bad[0])
            raise ValidationError(
                f"`{name}` must contain the origin in its interior; coordinate {i} spans "
                f"[{float(S.lower[i])!r}, {float(S.upper[i])!r}]."
            )
    else:
        bad = np.flatnonzero(S.h <= 0.0)
        if bad.size:
            i = int(bad[0])
            raise ValidationError(
                f"`{name}` must contain the origin in its interior; row {i} of `H x <= h` "
                f"has h[{i}] = {float(S.h[i])!r} <= 0."
            )


def _eps(value: Any, nu: int) -> FloatArray:
    E = as_float_array("eps", value)
    if not np.all(np.isfinite(E)) or np.any(E < 0):
        shown = E.item() if E.ndim == 0 else E.tolist()
        raise ValidationError(f"`eps` must be a finite number >= 0; got {shown}.")
    if E.ndim == 0:
        E = np.full(nu, float(E))
    if E.shape != (nu,):
        raise ShapeError(f"`eps` has shape {E.shape}; expected a scalar or ({nu},), one radius per control.")
    return readonly(np.ascontiguousarray(E))


@dataclass(frozen=True, eq=False)
class RobustTracking:
    r"""The robust tracking problem of Cheng, Hu and Liu (Problem 1), over horizon ``N``.

    .. math::
        \min \sum_{i=0}^{N-1} (x_i - r_i)^\top Q (x_i - r_i) + u_i^\top R u_i
             + (x_N - r_N)^\top Q_f (x_N - r_N)
        \quad\text{s.t.}\quad x_{i+1} = x_i + dt\, f(x_i, u_i + w_i),\;
        x_i \in X,\; x_N \in X_f,\; u_i + w_i \in U,\; w_i \in W

    with :math:`W = \{w : |w_j| \le \varepsilon_j\}`. Formulations of it are chosen with
    :class:`milpreach.control.mpc.MPC`.

    Parameters
    ----------
    dyn : NNDM
        The model, ``n_x`` states and ``n_u`` controls.
    Q : array_like, shape ``(n_x, n_x)``
        Stage state cost, symmetric positive semidefinite.
    R : float or array_like, shape ``(n_u, n_u)``
        Control cost, symmetric positive semidefinite (a scalar when ``n_u = 1``).
    Qf : array_like, shape ``(n_x, n_x)``, optional
        Terminal cost; defaults to ``Q``.
    X : Box or HPolytope
        State constraint set (``n_x``-dimensional), holding the origin in its interior.
    U : Box
        Control constraint box (``n_u``-dimensional), holding the origin in its interior.
    eps : float or array_like, shape ``(n_u,)``
        Perturbation bound: ``|w_j| <= eps_j``; finite, >= 0.
    horizon : int
        ``N >= 1`` (the paper uses 1).
    Xf : Box or HPolytope, optional
        Terminal set for ``x_N``, imposed in addition to ``X``; None imposes ``X`` only.

    Notes
    -----
    All arrays are stored as read-only float64; ``eps`` as a ``(n_u,)`` vector.
    """

    dyn: NNDM
    Q: FloatArray
    R: FloatArray
    Qf: FloatArray
    X: StateSet
    U: Box
    eps: FloatArray
    horizon: int
    Xf: StateSet | None

    def __init__(
        self,
        dyn: NNDM,
        Q: ArrayLike,
        R: ArrayLike,
        Qf: ArrayLike | None = None,
        X: StateSet | None = None,
        U: Box | None = None,
        eps: ArrayLike = 0.1,
        horizon: int = 1,
        Xf: StateSet | None = None,
    ) -> None:
        if not isinstance(dyn, NNDM):
            raise TypeError(f"`dyn` must be an NNDM; got {type(dyn).__name__}.")
        nx, nu = dyn.state_dim, dyn.control_dim
        if X is None:
            raise ValidationError("`X` is required: pass the state constraint set as a Box or an HPolytope.")
        if U is None:
            raise ValidationError("`U` is required: pass the control constraint set as a Box.")
        if not isinstance(U, Box):
            raise TypeError(f"`U` must be a Box; got {type(U).__name__}.")
        if U.is_batch:
            raise ShapeError(f"`U` must be a single Box; got a batch of {U.batch_size} boxes.")
        if U.dim != nu:
            raise ShapeError(f"`U` has dimension {U.dim}; expected {nu} to match the NNDM's {nu} controls.")
        _check_origin_interior("U", U)
        q = _sym_psd("Q", Q, nx, "states", scalar_ok=False)
        object.__setattr__(self, "dyn", dyn)
        object.__setattr__(self, "Q", q)
        object.__setattr__(self, "R", _sym_psd("R", R, nu, "controls", scalar_ok=nu == 1))
        object.__setattr__(self, "Qf", q if Qf is None else _sym_psd("Qf", Qf, nx, "states", scalar_ok=False))
        object.__setattr__(self, "X", _state_set("X", X, nx, interior=True))
        object.__setattr__(self, "U", U)
        object.__setattr__(self, "eps", _eps(eps, nu))
        object.__setattr__(self, "horizon", check_positive_int("horizon", horizon))
        object.__setattr__(self, "Xf", None if Xf is None else _state_set("Xf", Xf, nx, interior=False))

    def __repr__(self) -> str:
        return (
            f"RobustTracking(n_x={self.state_dim}, n_u={self.control_dim}, horizon={self.horizon}, "
            f"eps={self.eps.tolist()}, X={type(self.X).__name__}, Xf={type(self.Xf).__name__ if self.Xf else None})"
        )

    # ------------------------------------------------------------------ facts
    @property
    def state_dim(self) -> int:
        """``n_x``."""
        return self.dyn.state_dim

    @property
    def control_dim(self) -> int:
        """``n_u``."""
        return self.dyn.control_dim

    @property
    def W(self) -> Box:
        """The perturbation set ``{w : |w| <= eps}`` (a Box)."""
        return Box._trusted(-self.eps, self.eps.copy())

    def tightened_controls(self) -> Box | None:
        """``U ⊖ W`` (the box ``[U.lower + eps, U.upper - eps]``), or None when it is empty."""
        result = pontryagin_difference(self.U, self.W)
        assert result is None or isinstance(result, Box)
        return result

    def state_polytope(self) -> HPolytope:
        """``X`` as ``{x : H x <= h}``."""
        return as_hpolytope(self.X)

    def terminal_polytope(self) -> HPolytope | None:
        """``Xf`` as ``{x : H x <= h}``, or None when no terminal set was given."""
        return None if self.Xf is None else as_hpolytope(self.Xf)

    # ------------------------------------------------------------------ costs
    def stage_cost(self, x: ArrayLike, u: ArrayLike, r: ArrayLike) -> Any:
        r"""``(x - r)' Q (x - r) + u' R u``; float for one point, ``(k,)`` for ``(k, n)`` rows."""
        X = np.asarray(x, dtype=np.float64)
        U = np.asarray(u, dtype=np.float64)
        e = X - np.asarray(r, dtype=np.float64)
        c = np.einsum("...i,ij,...j->...", e, self.Q, e) + np.einsum("...i,ij,...j->...", U, self.R, U)
        return float(c) if np.ndim(c) == 0 else c

    def terminal_cost(self, x: ArrayLike, r: ArrayLike) -> float:
        """``(x - r)' Qf (x - r)``."""
        e = np.asarray(x, dtype=np.float64) - np.asarray(r, dtype=np.float64)
        return float(e @ self.Qf @ e)

    def objective(self, x_nominal: ArrayLike, u_nominal: ArrayLike, refs: ArrayLike) -> float:
        r"""The step objective of Problems 2 and 3 on a nominal trajectory.

        Parameters
        ----------
        x_nominal : array_like, shape ``(N + 1, n_x)``
            ``x̂_0 = x_k, ..., x̂_N``.
        u_nominal : array_like, shape ``(N, n_u)``
        refs : array_like, shape ``(N + 1, n_x)``
            ``r_k..r_{k+N}``.

        Returns
        -------
        float
            :math:`\sum_{i<N} (\hat x_i - r_i)^\top Q (\hat x_i - r_i) + \hat u_i^\top R \hat u_i
            + (\hat x_N - r_N)^\top Q_f (\hat x_N - r_N)`. The ``i = 0`` state term is a
            constant (``x̂_0 = x_k``) kept so the value is the formula's.
        """
        Xn = np.asarray(x_nominal, dtype=np.float64)
        Un = np.asarray(u_nominal, dtype=np.float64)
        Rf = np.asarray(refs, dtype=np.float64)
        N = self.horizon
        stages = self.stage_cost(Xn[:N], Un, Rf[:N])
        return float(np.sum(stages) + self.terminal_cost(Xn[N], Rf[N]))

    # ------------------------------------------------------------------ step inputs
    def check_state(self, x: ArrayLike, name: str = "x") -> FloatArray:
        """A finite ``(n_x,)`` state, validated."""
        return as_vector(name, x, self.state_dim)

    def check_refs(self, refs: ArrayLike, name: str = "refs") -> FloatArray:
        """Finite references ``r_k..r_{k+N}`` of shape ``(N + 1, n_x)``, validated."""
        arr = as_float_array(name, refs)
        want = (self.horizon + 1, self.state_dim)
        if arr.shape != want:
            raise ShapeError(
                f"`{name}` has shape {arr.shape}; expected {want}: the reference states r_k..r_(k+N) "
                f"for horizon N = {self.horizon}."
            )
        check_finite(name, arr)
        return np.ascontiguousarray(arr)


def state_constraint_blocks(prob: RobustTracking) -> list[tuple[HPolytope, int]]:
    """The state constraints of a step problem as ``(polytope, i)`` blocks: ``x_i ∈ polytope``.

    ``X`` for every predicted state ``i = 1..N``, then ``X_f`` for ``i = N`` when a terminal
    set is given (``x_0 = x_k`` is given, not constrained). Every formulation imposes its
    own version of these blocks: on ``x̂_i`` (naive), on ``R_i`` (reach), on ``x̂_i ⊕ Z``
    (tube).
    """
    blocks = [(prob.state_polytope(), i) for i in range(1, prob.horizon + 1)]
    terminal = prob.terminal_polytope()
    if terminal is not None:
        blocks.append((terminal, prob.horizon))
    return blocks


# ====================================================================== reach-linear
@dataclass(frozen=True, eq=False)
class ReachLinear:
    r"""Reachable boxes affine in the nominal controls: the ``reach-linear`` formulation.

    ``R_i(û) = [L_i û + l_i, U_i û + u_i]`` for ``i = 1..N`` and every ``û`` with
    ``û_j ∈ U ⊖ W``, where ``û`` stacks ``û_0..û_{N-1}`` (length ``N n_u``).

    Attributes
    ----------
    lower_A, upper_A : ndarray, shape ``(N, n_x, N n_u)``
    lower_b, upper_b : ndarray, shape ``(N, n_x)``
    x : ndarray, shape ``(n_x,)``
        The state the bounds were built at.
    """

    lower_A: FloatArray
    lower_b: FloatArray
    upper_A: FloatArray
    upper_b: FloatArray
    x: FloatArray

    def boxes(self, us: ArrayLike) -> tuple[FloatArray, FloatArray]:
        """Lower and upper bounds of ``R_1..R_N`` at controls ``us`` ``(N, n_u)``; each ``(N, n_x)``."""
        u = np.asarray(us, dtype=np.float64).reshape(-1)
        return self.lower_A @ u + self.lower_b, self.upper_A @ u + self.upper_b


def reach_linear_bounds(prob: RobustTracking, x: ArrayLike) -> ReachLinear:
    r"""The recursion with every relaxation fixed over the whole control range.

    The one-step CROWN bounds are taken over ``{x} × U`` (and the boxes of the states
    reachable from ``x`` under any control in ``U``), so the relaxation slopes do not
    depend on ``û``. Theorem 1 then bounds :math:`x_i` by linear functions of
    :math:`(x, u_0..u_{i-1})` with constant coefficients, and Corollary 1 over
    :math:`\{x\} \times \prod_j [\hat u_j \pm \varepsilon]` gives

    .. math:: \underline R_i = \underline W_x x + \underline W_u \hat u
                 - |\underline W_u| \varepsilon + \underline b, \qquad
              \overline R_i = \overline W_x x + \overline W_u \hat u
                 + |\overline W_u| \varepsilon + \overline b,

    affine in ``û``. Sound for every ``û`` with ``û_j ± eps ⊆ U`` (that is ``û_j ∈ U ⊖ W``).

    Parameters
    ----------
    prob : RobustTracking
    x : array_like, shape ``(n_x,)``

    Returns
    -------
    ReachLinear
    """
    if not isinstance(prob, RobustTracking):
        raise TypeError(f"`prob` must be a RobustTracking; got {type(prob).__name__}.")
    xv = prob.check_state(x)
    N, nx, nu = prob.horizon, prob.state_dim, prob.control_dim
    res = reach_boxes(prob.dyn, Box.point(xv), [prob.U] * N, method="recursion")
    assert res.bounds is not None
    eps = np.tile(prob.eps, N)
    shape_A = (N, nx, N * nu)
    lower_A, upper_A = np.zeros(shape_A), np.zeros(shape_A)
    lower_b, upper_b = np.zeros((N, nx)), np.zeros((N, nx))
    for i, lb in enumerate(res.bounds):
        m = (i + 1) * nu
        Lx, Lu = lb.lower_A[:, :nx], lb.lower_A[:, nx:]
        Ux, Uu = lb.upper_A[:, :nx], lb.upper_A[:, nx:]
        lower_A[i, :, :m], upper_A[i, :, :m] = Lu, Uu
        lower_b[i] = Lx @ xv - np.abs(Lu) @ eps[:m] + lb.lower_b
        upper_b[i] = Ux @ xv + np.abs(Uu) @ eps[:m] + lb.upper_b
    return ReachLinear(*(readonly(a) for a in (lower_A, lower_b, upper_A, upper_b, xv)))


def reach_linear_constraints(prob: RobustTracking, x: ArrayLike) -> tuple[FloatArray, FloatArray]:
    r"""The ``reach-linear`` state constraints as ``G û <= g``.

    ``R_i(û) ⊆ X`` for ``i = 1..N`` (and ``R_N ⊆ X_f`` when a terminal set is given) holds
    iff ``G û <= g``, with ``û`` the stacked controls ``(N n_u,)`` and, for each
    :math:`\{x : Hx \le h\}` and step ``i`` (:func:`reach_linear_bounds`),

    .. math:: (H_+ \overline W_{u,i} + H_- \underline W_{u,i})\, \hat u
              \le h - H_+ \overline c_i - H_- \underline c_i .

    Parameters
    ----------
    prob : RobustTracking
    x : array_like, shape ``(n_x,)``

    Returns
    -------
    G : ndarray, shape ``(m, N n_u)``
    g : ndarray, shape ``(m,)``
        Rows ordered step by step: the rows of ``X`` for ``R_1``, ..., ``R_N``, then the
        rows of ``X_f`` for ``R_N``.
    """
    lin = reach_linear_bounds(prob, x)
    G_rows, g_rows = [], []
    for P, i in state_constraint_blocks(prob):
        Hp, Hn = np.maximum(P.H, 0.0), np.minimum(P.H, 0.0)
        G_rows.append(Hp @ lin.upper_A[i - 1] + Hn @ lin.lower_A[i - 1])
        g_rows.append(P.h - Hp @ lin.upper_b[i - 1] - Hn @ lin.lower_b[i - 1])
    return readonly(np.concatenate(G_rows)), readonly(np.concatenate(g_rows))
