"""Ground-truth continuous-time dynamics of the benchmark systems, and their RK4 step.

The pendulum and the car are the RobotZoo.jl models the paper's NNDMs were fitted to, the
unicycle extends the car with speed as a state; the NNDMs in :mod:`milpreach.systems` are
trained on :func:`rk4_step` increments of these right-hand sides.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from milpreach.core.validation import FloatArray

__all__ = [
    "ODE",
    "PENDULUM_PARAMS",
    "dubins_ode",
    "pendulum_ode",
    "rk4_step",
    "unicycle_ode",
]

#: A batched right-hand side ``f(x, u)``: ``(batch, n_x), (batch, n_u) -> (batch, n_x)``.
ODE = Callable[[FloatArray, FloatArray], FloatArray]

#: RobotZoo.jl ``Pendulum()`` defaults: mass (kg), length and distance to the centre of
#: mass ``lc`` (m), friction ``b``, gravity ``g`` (m/s²).
PENDULUM_PARAMS: dict[str, float] = {"mass": 1.0, "len": 0.5, "b": 0.1, "lc": 0.5, "g": 9.81}


def pendulum_ode(x: FloatArray, u: FloatArray) -> FloatArray:
    r"""RobotZoo.jl pendulum, :math:`\dot\theta = \omega`, :math:`\dot\omega = 4\tau - 19.62\sin\theta - 0.4\,\omega`.

    With the defaults of :data:`PENDULUM_PARAMS`, ``m lc² = 0.25``, so the torque gain is
    ``1 / (m lc²) = 4``, gravity ``g / lc = 19.62`` and friction ``b / (m lc²) = 0.4``.
    ``θ = 0`` is hanging down.

    Parameters
    ----------
    x : ndarray, shape ``(batch, 2)``
        ``[θ (rad), θ̇ (rad/s)]``.
    u : ndarray, shape ``(batch, 1)``
        Torque ``τ`` (N·m).

    Returns
    -------
    ndarray, shape ``(batch, 2)``
        ``[θ̇, θ̈]``.
    """
    p = PENDULUM_PARAMS
    inertia = p["mass"] * p["lc"] ** 2
    theta, omega = x[:, 0], x[:, 1]
    omega_dot = u[:, 0] / inertia - p["g"] * np.sin(theta) / p["lc"] - p["b"] * omega / inertia
    return np.stack([omega, omega_dot], axis=1)


def dubins_ode(x: FloatArray, u: FloatArray) -> FloatArray:
    r"""RobotZoo.jl Dubins car: :math:`\dot p_x = v\cos\alpha,\ \dot p_y = v\sin\alpha,\ \dot\alpha = \phi`.

    Parameters
    ----------
    x : ndarray, shape ``(batch, 3)``
        ``[p_x, p_y, α]`` (position in m, heading in rad).
    u : ndarray, shape ``(batch, 2)``
        ``[v (m/s), φ (rad/s)]``.

    Returns
    -------
    ndarray, shape ``(batch, 3)``
    """
    v, phi = u[:, 0], u[:, 1]
    alpha = x[:, 2]
    return np.stack([v * np.cos(alpha), v * np.sin(alpha), phi], axis=1)


def unicycle_ode(x: FloatArray, u: FloatArray) -> FloatArray:
    r"""Unicycle with speed: :math:`\dot p_x = v\cos\theta,\ \dot p_y = v\sin\theta,\ \dot v = a,\ \dot\theta = \omega`.

    Parameters
    ----------
    x : ndarray, shape ``(batch, 4)``
        ``[p_x, p_y, v, θ]`` (position in m, forward speed in m/s, heading in rad).
    u : ndarray, shape ``(batch, 2)``
        ``[a (m/s²), ω (rad/s)]``.

    Returns
    -------
    ndarray, shape ``(batch, 4)``
    """
    v, theta = x[:, 2], x[:, 3]
    return np.stack([v * np.cos(theta), v * np.sin(theta), u[:, 0], u[:, 1]], axis=1)


def rk4_step(ode: ODE, x: FloatArray, u: FloatArray, dt: float) -> FloatArray:
    """One classical Runge-Kutta step of length ``dt`` with ``u`` held constant (zero-order hold).

    Parameters
    ----------
    ode : callable
        Batched right-hand side, see :data:`ODE`.
    x : ndarray, shape ``(batch, n_x)``
    u : ndarray, shape ``(batch, n_u)``
    dt : float
        Step length (s).

    Returns
    -------
    ndarray, shape ``(batch, n_x)``
        The state after ``dt``; the local error is ``O(dt⁵)``.
    """
    k1 = ode(x, u)
    k2 = ode(x + 0.5 * dt * k1, u)
    k3 = ode(x + 0.5 * dt * k2, u)
    k4 = ode(x + dt * k3, u)
    return x + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
