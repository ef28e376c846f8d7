r"""Reachable sets of an NNDM in closed loop with a feedback gain (the paper's Remark in Section 3).

The perturbed system under :math:`u_k = \hat u_k + G_k (x_k - \hat x_k) + w_k` is again an
NNDM in ``(x, w)``: :func:`closed_loop_step` folds ``G_k`` into the first layer, so the
paper's recursion (Theorem 1, Corollary 1) bounds it with the existing bounds API.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from milpreach.bounds.linear import LinearBounds
from milpreach.bounds.reach import recursion_bounds, step_bounds
from milpreach.control.tube.mrpi import dlqr, spectral_radius
from milpreach.core.errors import ShapeError, ValidationError
from milpreach.core.network import ReLUNetwork
from milpreach.core.nndm import NNDM
from milpreach.core.sets import Box
from milpreach.core.validation import FloatArray, as_float_array, as_matrix, as_vector, check_nonneg_float, readonly

__all__ = [
    "FeedbackReach",
    "closed_loop_reach",
    "closed_loop_step",
    "common_lyapunov_gain",
    "feedback_experiment",
    "lqr_gain",
    "sample_closed_loop",
]


@dataclass(frozen=True, eq=False)
class FeedbackReach:
    r"""Reachable boxes of the closed loop :math:`x_{k+1} = x_k + dt f(x_k, \hat u_k + G_k(x_k - \hat x_k) + w_k)`.

    Attributes
    ----------
    nominal_states : ndarray, shape ``(k + 1, n_x)``
        :math:`\hat x_0..\hat x_k`, the unperturbed trajectory (``x_0 = \hat x_0``).
    nominal_controls : ndarray, shape ``(k, n_u)``
    gains : ndarray, shape ``(k, n_u, n_x)``
        :math:`G_0..G_{k-1}` (zeros without feedback).
    lower, upper : ndarray, shape ``(k, n_x)``
        The reachable boxes :math:`R_1..R_k` from the recursion.
    spectral_radius_upper, spectral_radius_lower : ndarray, shape ``(k,)``
        :math:`\rho(\overline W_x + \overline W_u G_k)` and :math:`\rho(\underline W_x + \underline W_u G_k)`
        of the open-loop one-step bounds the gain was designed on (NaN without feedback).
    eps : float
    """

    nominal_states: FloatArray
    nominal_controls: FloatArray
    gains: FloatArray
    lower: FloatArray
    upper: FloatArray
    spectral_radius_upper: FloatArray
    spectral_radius_lower: FloatArray
    eps: float

    @property
    def steps(self) -> int:
        """Horizon ``k``."""
        return int(self.lower.shape[0])

    @property
    def boxes(self) -> tuple[Box, ...]:
        """``R_1..R_k`` as boxes."""
        return tuple(Box._trusted(lo, hi) for lo, hi in zip(self.lower, self.upper, strict=True))

    def areas(self, dims: tuple[int, int] = (0, 1)) -> FloatArray:
        """Area of each box projected on the coordinates ``dims``, shape ``(k,)``."""
        w = self.upper - self.lower
        return readonly(w[:, dims[0]] * w[:, dims[1]])

    @property
    def feedback(self) -> bool:
        """Whether any gain is nonzero."""
        return bool(np.any(self.gains != 0.0))


def closed_loop_step(dyn: NNDM, x_hat: ArrayLike, u_hat: ArrayLike, gain: ArrayLike) -> NNDM:
    r"""The one-step closed loop as an NNDM whose "control" is the perturbation ``w``.

    With :math:`f(x, u) = W_L\sigma(\cdots\sigma(W_{1x} x + W_{1u} u + b_1))+ b_L` and
    :math:`u = \hat u + G(x - \hat x) + w`, the first layer becomes

    .. math::
        W_{1x} + W_{1u} G \ \text{on}\ x, \qquad W_{1u}\ \text{on}\ w, \qquad
        b_1 + W_{1u}(\hat u - G \hat x),

    so :math:`x^+ = x + dt\, f_G(x, w)` exactly, and every bound method applies to it.

    Parameters
    ----------
    dyn : NNDM
    x_hat : array_like, shape ``(n_x,)``
        Nominal state :math:`\hat x_k`.
    u_hat : array_like, shape ``(n_u,)``
        Nominal control :math:`\hat u_k`.
    gain : array_like, shape ``(n_u, n_x)``
        :math:`G_k`.

    Returns
    -------
    NNDM
        Input ``[x; w]``, same ``state_dim`` and ``dt``.
    """
    if not isinstance(dyn, NNDM):
        raise TypeError(f"`dyn` must be an NNDM; got {type(dyn).__name__}.")
    nx, nu = dyn.state_dim, dyn.control_dim
    xh = as_vector("x_hat", x_hat, nx)
    uh = as_vector("u_hat", u_hat, nu)
    G = as_matrix("gain", gain, (nu, nx))
    W1, b1 = dyn.net.weights[0], dyn.net.biases[0]
    W1x, W1u = W1[:, :nx], W1[:, nx:]
    first = np.concatenate([W1x + W1u @ G, W1u], axis=1)
    bias = b1 + W1u @ (uh - G @ xh)
    net = ReLUNetwork((first, *dyn.net.weights[1:]), (bias, *dyn.net.biases[1:]))
    return NNDM(net, state_dim=nx, dt=dyn.dt)


def lqr_gain(A: ArrayLike, B: ArrayLike, q: float = 1.0, r: float = 1.0) -> FloatArray:
    r"""Discrete LQR gain ``G`` (``u = G x``) for :math:`x^+ = A x + B u`, weights ``q I``, ``r I``.

    Parameters
    ----------
    A : array_like, shape ``(n_x, n_x)``
    B : array_like, shape ``(n_x, n_u)``
    q, r : float
        State and control weights (> 0).

    Returns
    -------
    ndarray, shape ``(n_u, n_x)``
        :math:`G = -(B^\top P B + R)^{-1} B^\top P A` with ``P`` the solution of the DARE.
    """
    Am = as_matrix("A", A)
    n = Am.shape[0]
    if Am.shape != (n, n):
        raise ShapeError(f"`A` has shape {Am.shape}; expected a square matrix.")
    Bm = as_matrix("B", B, (n, None))
    return dlqr(Am, Bm, q * np.eye(n), r * np.eye(Bm.shape[1]))[0]


#: Contraction rates tried, fastest first, by :func:`common_lyapunov_gain`.
_LMI_RATES = (0.9, 0.95, 0.98, 0.99, 0.995, 0.999)


def common_lyapunov_gain(systems: list[tuple[FloatArray, FloatArray]]) -> FloatArray | None:
    r"""A gain ``G`` that makes every :math:`A_i + B_i G` Schur stable with one Lyapunov function.

        Solves the LMI (with :math:`P = S^{-1}`, :math:`Y = G S`)

        .. math::
            egin{bmatrix} \lambda^2 S & (A_i S + B_i Y)^	op \ A_i S + B_i Y & S \end{bmatrix} \succeq 0,
            \qquad S \succeq I,

        for the fastest rate :math:`\lambda` in ``_LMI_RATES`` that is feasible (CLARABEL via
        cvxpy); then :math:`
    ho(A_i + B_i G) \le \lambda < 1` for every ``i``.

        Parameters
        ----------
        systems : list of (A, B)
            Shapes ``(n_x, n_x)`` and ``(n_x, n_u)``.

        Returns
        -------
        ndarray of shape ``(n_u, n_x)``, or None when no rate is feasible.
    """
    import cvxpy as cp

    nx, nu = systems[0][1].shape
    for rate in _LMI_RATES:
        S = cp.Variable((nx, nx), symmetric=True)
        Y = cp.Variable((nu, nx))
        cons = [S >> np.eye(nx)]
        for A, B in systems:
            M = A @ S + B @ Y
            block = cp.bmat([[rate**2 * S, M.T], [M, S]])
            cons.append((block + block.T) / 2 >> 0)
        prob = cp.Problem(cp.Minimize(cp.trace(S)), cons)
        try:
            with warnings.catch_warnings():
                # "inaccurate" answers are re-checked below by their spectral radius.
                warnings.simplefilter("ignore", UserWarning)
                prob.solve(solver=cp.CLARABEL)
        except cp.error.SolverError:
            continue
        if prob.status in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE) and S.value is not None:
            G = np.asarray(Y.value @ np.linalg.inv(S.value))
            if max(spectral_radius(A + B @ G) for A, B in systems) < 1.0:
                return G
    return None


def _interval_affine(M: FloatArray, c: FloatArray, box: Box) -> Box:
    """The box of ``M x + c`` over ``box`` (interval arithmetic)."""
    mid = M @ box.center + c
    rad = np.abs(M) @ box.radius
    return Box._trusted(mid - rad, mid + rad)


def closed_loop_reach(
    dyn: NNDM,
    x0: ArrayLike,
    nominal_controls: ArrayLike,
    eps: float,
    *,
    feedback: bool,
    lqr_q: float = 1.0,
    lqr_r: float = 1.0,
) -> FeedbackReach:
    r"""Reachable boxes of the perturbed closed loop along a nominal trajectory, by the recursion.

    Without feedback, ``G_k = 0`` and the result equals ``reach(dyn, x0, us, eps, "recursion")``.
    With feedback, ``G_k`` is designed at every step from the open-loop one-step CROWN bounds

    .. math::
        \underline W_x x + \underline W_u u + \underline b \le x^+
        \le \overline W_x x + \overline W_u u + \overline b

    over the current box :math:`R_k` and the control interval of the previous gain:
    :func:`lqr_gain` on the mean
    :math:`(\tfrac12(\overline W_x + \underline W_x), \tfrac12(\overline W_u + \underline W_u))`;
    when that leaves one of the two bound systems unstable, :func:`common_lyapunov_gain`
    (an LMI) replaces it. The spectral radii of both :math:`\overline W_x + \overline W_u G_k` and
    :math:`\underline W_x + \underline W_u G_k` are recorded (the Remark asks both to be < 1).

    Parameters
    ----------
    dyn : NNDM
    x0 : array_like, shape ``(n_x,)``
        The initial state (known exactly).
    nominal_controls : array_like, shape ``(k, n_u)``
        :math:`\hat u_0..\hat u_{k-1}`.
    eps : float
        Perturbation radius, :math:`\|w_k\|_\infty \le \varepsilon`.
    feedback : bool
        Design and apply ``G_k`` (True) or not.
    lqr_q, lqr_r : float
        Weights of the gain design.

    Returns
    -------
    FeedbackReach
    """
    if not isinstance(dyn, NNDM):
        raise TypeError(f"`dyn` must be an NNDM; got {type(dyn).__name__}.")
    nx, nu = dyn.state_dim, dyn.control_dim
    x = as_vector("x0", x0, nx)
    raw = as_float_array("nominal_controls", nominal_controls)
    us = as_matrix("nominal_controls", raw[:, None] if raw.ndim == 1 and nu == 1 else raw, (None, nu))
    if us.shape[0] == 0:
        raise ValidationError("`nominal_controls` is empty; expected at least one step.")
    e = check_nonneg_float("eps", eps)
    nominal = dyn.rollout(x, us)
    W = Box._trusted(np.full(nu, -e), np.full(nu, e))
    R = Box.point(x)
    G_prev = np.zeros((nu, nx))
    steps: list[LinearBounds] = []
    gains, lows, highs, rho_up, rho_lo = [], [], [], [], []
    for k in range(us.shape[0]):
        xh, uh = nominal[k], us[k]
        G = np.zeros((nu, nx))
        ru = rl = np.nan
        if feedback:
            # The control interval the previous gain would produce over R_k: the domain on
            # which the open-loop one-step bounds (and so W_x, W_u) are taken.
            U = _interval_affine(G_prev, uh - G_prev @ xh, R)
            U = Box._trusted(U.lower - e, U.upper + e)
            open_loop = step_bounds(dyn, R, U)
            Ax_up, Au_up = open_loop.upper_A[:, :nx], open_loop.upper_A[:, nx:]
            Ax_lo, Au_lo = open_loop.lower_A[:, :nx], open_loop.lower_A[:, nx:]
            G = lqr_gain((Ax_up + Ax_lo) / 2, (Au_up + Au_lo) / 2, lqr_q, lqr_r)
            ru, rl = spectral_radius(Ax_up + Au_up @ G), spectral_radius(Ax_lo + Au_lo @ G)
            if max(ru, rl) >= 1.0:
                # LQR on the mean need not stabilise both bound systems; the Remark asks for
                # both, which a common quadratic Lyapunov function certifies.
                common = common_lyapunov_gain([(Ax_up, Au_up), (Ax_lo, Au_lo)])
                if common is not None:
                    G = common
                    ru, rl = spectral_radius(Ax_up + Au_up @ G), spectral_radius(Ax_lo + Au_lo @ G)
            G_prev = G
        step = closed_loop_step(dyn, xh, uh, G)
        steps.append(step_bounds(step, R, W))
        W_lo, b_lo, W_up, b_up = recursion_bounds(steps, nx)
        domain = Box.product(Box.point(x), *([W] * (k + 1)))
        R = LinearBounds(W_lo[0], b_lo[0], W_up[0], b_up[0], domain).box()
        gains.append(G)
        lows.append(R.lower)
        highs.append(R.upper)
        rho_up.append(ru)
        rho_lo.append(rl)
    return FeedbackReach(
        nominal_states=readonly(nominal),
        nominal_controls=readonly(us),
        gains=readonly(np.array(gains)),
        lower=readonly(np.array(lows)),
        upper=readonly(np.array(highs)),
        spectral_radius_upper=readonly(np.array(rho_up)),
        spectral_radius_lower=readonly(np.array(rho_lo)),
        eps=e,
    )


def sample_closed_loop(reach: FeedbackReach, dyn: NNDM, samples: int, seed: int = 0) -> FloatArray:
    """Perturbed closed-loop trajectories ``x_1..x_k`` under the gains of ``reach``.

    Returns
    -------
    ndarray, shape ``(samples, k, n_x)``
    """
    rng = np.random.default_rng(seed)
    nx = dyn.state_dim
    X = np.broadcast_to(reach.nominal_states[0], (samples, nx)).copy()
    out = np.empty((samples, reach.steps, nx))
    for k in range(reach.steps):
        w = rng.uniform(-reach.eps, reach.eps, (samples, dyn.control_dim))
        u = reach.nominal_controls[k] + (X - reach.nominal_states[k]) @ reach.gains[k].T + w
        X = dyn.step(X, u)
        out[:, k] = X
    return out


def feedback_experiment(
    dyn: NNDM,
    x0: ArrayLike,
    nominal_control: ArrayLike,
    steps: int,
    eps: float,
    lqr_q: float = 1.0,
    lqr_r: float = 1.0,
) -> tuple[FeedbackReach, FeedbackReach]:
    """The paper's Fig. 6: reachable sets over ``steps`` with and without feedback.

    Returns
    -------
    (with_feedback, without_feedback) : tuple of FeedbackReach
    """
    u = as_vector("nominal_control", nominal_control, dyn.control_dim)
    us = np.tile(u, (steps, 1))
    with_fb = closed_loop_reach(dyn, x0, us, eps, feedback=True, lqr_q=lqr_q, lqr_r=lqr_r)
    without = closed_loop_reach(dyn, x0, us, eps, feedback=False)
    return with_fb, without
