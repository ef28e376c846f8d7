"""Reference trajectories of the paper's tracking tasks (Section 5.1), as values.

A task maps ``(k, x_k, horizon)`` to the reference states ``r_k..r_{k+N}``; a
:class:`Planner` fixes the horizon, giving the ``(k, x_k) -> refs`` callable that
closed-loop simulation takes.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np
from numpy.typing import ArrayLike

from milpreach.core.errors import ValidationError
from milpreach.core.validation import FloatArray, as_vector, check_positive_float, check_positive_int, readonly

__all__ = [
    "DubinsPlanner",
    "PendulumReference",
    "Planner",
    "ReferenceTask",
    "UnicycleFigureEight",
    "UnicyclePlanner",
    "check_step_index",
]


def check_step_index(k: Any) -> int:
    """The time-step index ``k``: an integer >= 0 (bools refused)."""
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 0:
        raise ValidationError(f"`k` must be an integer >= 0 (the time-step index); got {k!r}.")
    return int(k)


@runtime_checkable
class ReferenceTask(Protocol):
    """What a tracking task provides: the references ``r_k..r_{k+N}`` seen from ``x_k``."""

    @property
    def state_dim(self) -> int:
        """``n_x`` of the system the references are for."""
        ...

    def refs(self, k: int, x: ArrayLike, horizon: int = 1) -> FloatArray:
        """Reference states, shape ``(horizon + 1, n_x)``; row ``i`` is ``r_{k+i}``."""
        ...


@dataclass(frozen=True)
class PendulumReference:
    r"""The pendulum lifted at a constant rate: :math:`\theta_r(t) = \omega_r t`, :math:`\dot\theta_r = \omega_r`.

    The paper writes :math:`\theta_r = 0.12\,t,\ \dot\theta_r = 0.12`. We read ``t`` as time in
    seconds, ``t = k\,dt``: it is the only reading in which the second formula is the time
    derivative of the first (with ``t = k`` the angle would grow at ``0.12 / dt = 1.2`` rad/s
    while the velocity reference says 0.12 rad/s), and it keeps the reference inside
    ``X = [-π, π] × [-10, 10]`` over the paper's 50 steps (``θ_r`` reaches 0.6 rad; with
    ``t = k`` it would reach 6 rad and leave ``X`` at step 27). The angle is not wrapped: it
    leaves ``[-π, π]`` after ``k > π / (ω_r dt) ≈ 262`` steps.

    Parameters
    ----------
    rate : float
        ``ω_r`` in rad/s (the paper: 0.12).
    dt : float
        Sampling time in s (the paper: 0.1).
    """

    rate: float = 0.12
    dt: float = 0.1

    def __post_init__(self) -> None:
        rate = float(self.rate)
        if not np.isfinite(rate):
            raise ValidationError(f"`rate` must be a finite number; got {self.rate!r}.")
        object.__setattr__(self, "rate", rate)
        object.__setattr__(self, "dt", check_positive_float("dt", self.dt))

    @property
    def state_dim(self) -> int:
        """``n_x = 2``: ``[θ, θ̇]``."""
        return 2

    def refs(self, k: int, x: ArrayLike, horizon: int = 1) -> FloatArray:
        """``r_{k+i} = [ω_r (k + i) dt, ω_r]`` for ``i = 0..horizon``.

        Parameters
        ----------
        k : int
            Current step index (>= 0).
        x : array_like, shape ``(2,)``
            Current state; checked, but the reference does not depend on it.
        horizon : int
            ``N >= 1``.

        Returns
        -------
        ndarray, shape ``(horizon + 1, 2)``
        """
        k = check_step_index(k)
        as_vector("x", x, self.state_dim)
        n = check_positive_int("horizon", horizon)
        t = (k + np.arange(n + 1)) * self.dt
        out = np.stack([self.rate * t, np.full(n + 1, self.rate)], axis=1)
        return readonly(out)


@dataclass(frozen=True, eq=False)
class DubinsPlanner:
    r"""The paper's DubinsCar planner: head for the target, at most ``max_step`` per step.

    From the position :math:`p = (p_x, p_y)` and the target :math:`p_r`, the planning state is

    .. math::

        \alpha_p = \operatorname{atan2}(p_{y}^r - p_y,\ p_{x}^r - p_x), \qquad
        p_p = p + \min(\delta, \lVert p_r - p \rVert_2)\,
              \frac{p_r - p}{\lVert p_r - p \rVert_2},

    with :math:`\delta` = ``max_step`` (0.08 in the paper, its "projection limit"). When
    :math:`p = p_r` the heading is the target's, :math:`\alpha_r` (0 in the paper, which is
    also what ``atan2(0, 0)`` gives).

    The paper writes :math:`\alpha_p = \arctan\big((p_y^r - p_y) / (p_x^r - p_x)\big)`.
    ``heading="atan2"`` (the default) reads it as the direction to the target; with
    ``heading="arctan"`` the formula is taken literally: :math:`\alpha_p \in (-\pi/2, \pi/2)`,
    so for a target behind (:math:`p_x^r < p_x`) the reference heading points away from
    it and the car reaches the planned point in reverse (:math:`v < 0` is allowed). The
    two agree whenever :math:`p_x^r > p_x`. With ``atan2`` a target behind the car asks
    for :math:`|\alpha| \to \pi`, the edge of ``X``, and the reference jumps by
    :math:`2\pi` where the direction crosses :math:`\pm\pi`; with ``arctan`` it
    jumps by :math:`\pi` where :math:`p_x^r - p_x` changes sign (overshoot past the
    target).

    A horizon of ``N`` steps repeats the planning from the previously planned point, so
    ``refs[i]`` is ``i`` steps of at most ``δ`` along the straight segment to the target:

    * ``refs[0] = [p_x, p_y, α_p]``: the current position with the planned heading. In
      Problem 1 the stage-``k`` term has ``x_k`` fixed, so this row only adds a constant
      to the cost; ``‖x_k - refs[0]‖`` is the heading misalignment.
    * ``refs[1]`` is the paper's planning state :math:`x_p^k` (the reference of ``x_{k+1}``
      in its one-step problem); ``refs[i]``, ``i >= 2``, plan on from ``refs[i - 1]`` and
      equal ``[p_r, α_r]`` once the target is reached.

    The planner ignores the car's heading ``α`` and the step index ``k``.

    Parameters
    ----------
    target : array_like, shape ``(2,)`` or ``(3,)``
        ``[p_x^r, p_y^r]`` or the target state ``[p_x^r, p_y^r, α_r]`` (``α_r`` defaults to 0).
    max_step : float
        ``δ > 0``, the largest planned displacement per step (m).
    heading : {"atan2", "arctan"}
        How :math:`\alpha_p` is read from the paper's formula (see above).
    """

    target: FloatArray
    max_step: float = 0.08
    heading: str = "atan2"

    def __init__(self, target: ArrayLike, max_step: float = 0.08, heading: str = "atan2") -> None:
        t = as_vector("target", target)
        if t.shape[0] == 2:
            t = np.array([t[0], t[1], 0.0])
        elif t.shape[0] != 3:
            raise ValidationError(f"`target` has length {t.shape[0]}; expected 2 ([px, py]) or 3 ([px, py, alpha]).")
        object.__setattr__(self, "target", readonly(t))
        object.__setattr__(self, "max_step", check_positive_float("max_step", max_step))
        if heading not in ("atan2", "arctan"):
            raise ValidationError(f"`heading` must be 'atan2' or 'arctan'; got {heading!r}.")
        object.__setattr__(self, "heading", heading)

    def __repr__(self) -> str:
        extra = "" if self.heading == "atan2" else f", heading={self.heading!r}"
        return f"DubinsPlanner(target={np.array2string(self.target, precision=4)}, max_step={self.max_step}{extra})"

    @property
    def state_dim(self) -> int:
        """``n_x = 3``: ``[p_x, p_y, α]``."""
        return 3

    def _plan_one(self, p: FloatArray) -> tuple[FloatArray, float]:
        """Next planned position and the heading towards the target from ``p``."""
        delta = self.target[:2] - p
        dist = float(np.hypot(delta[0], delta[1]))
        # Exactly on the target the direction is undefined; the target's own heading is
        # the natural reference there (and equals atan2(0, 0) = 0 for the paper's targets).
        if dist == 0.0:
            return p.copy(), float(self.target[2])
        if self.heading == "atan2":
            heading = float(np.arctan2(delta[1], delta[0]))
        elif delta[0] != 0.0:
            heading = float(np.arctan(delta[1] / delta[0]))
        else:  # straight up or down: the limit of arctan, ±π/2
            heading = float(np.copysign(np.pi / 2, delta[1]))
        if dist <= self.max_step:
            return self.target[:2].copy(), heading
        return p + (self.max_step / dist) * delta, heading

    def refs(self, k: int, x: ArrayLike, horizon: int = 1) -> FloatArray:
        """The planned references ``r_k..r_{k+N}`` seen from the car state ``x``.

        Parameters
        ----------
        k : int
            Current step index (>= 0); the planner does not depend on it.
        x : array_like, shape ``(3,)``
            Current state ``[p_x, p_y, α]``.
        horizon : int
            ``N >= 1``.

        Returns
        -------
        ndarray, shape ``(horizon + 1, 3)``
            See the class docstring for the meaning of each row.
        """
        check_step_index(k)
        state = as_vector("x", x, self.state_dim)
        n = check_positive_int("horizon", horizon)
        out = np.empty((n + 1, 3))
        p = state[:2].copy()
        for i in range(1, n + 1):
            p_next, heading = self._plan_one(p)
            out[i, :2] = p_next
            out[i, 2] = heading
            p = p_next
        out[0, :2] = state[:2]
        out[0, 2] = out[1, 2]
        return readonly(out)


@dataclass(frozen=True)
class UnicycleFigureEight:
    r"""The unicycle's tracking task: a figure-eight (lemniscate of Gerono) at constant period.

    With :math:`s = 2\pi t / T`, :math:`t = k\,dt`, amplitude :math:`A` and :math:`\Omega = 2\pi/T`,

    .. math::

        p_r = A \begin{bmatrix} -\tfrac12 \sin 2s \\ \sin s \end{bmatrix}, \qquad
        v_r = \lVert \dot p_r \rVert = A\Omega \sqrt{\cos^2 2s + \cos^2 s}, \qquad
        \theta_r = \operatorname{atan2}(\cos s,\ -\cos 2s),

    the position, the speed and the heading of the velocity :math:`\dot p_r`. The eight is
    upright (``p_x ∈ [-A/2, A/2]``, ``p_y ∈ [-A, A]``) because then the heading stays in
    :math:`[-3\pi/4, 3\pi/4]` for ever: :math:`|\theta_r| > 3\pi/4` would need
    :math:`|\cos s| < \cos 2s = 2\cos^2 s - 1`, impossible for :math:`|\cos s| \le 1`. A circle
    would not do: one lap turns the heading by :math:`2\pi`, the whole width of ``X``'s
    ``θ ∈ [-π, π]`` (angles are not wrapped in the NNDM), so it leaves ``X`` or jumps.
    The speed lies in :math:`[A\Omega\sqrt{7}/4,\ A\Omega\sqrt2]`; with the defaults
    (``A = 1.5`` m, ``T = 10`` s) that is 0.62 to 1.33 m/s, with turn rate at most
    2 rad/s and acceleration at most 0.8 m/s², all inside the unicycle's ``X`` and ``U``.

    Parameters
    ----------
    amplitude : float
        ``A > 0`` (m).
    period : float
        ``T > 0``, the time of one lap (s).
    dt : float
        Sampling time (s).
    """

    amplitude: float = 1.5
    period: float = 10.0
    dt: float = 0.1

    def __post_init__(self) -> None:
        for name in ("amplitude", "period", "dt"):
            object.__setattr__(self, name, check_positive_float(name, getattr(self, name)))

    @property
    def state_dim(self) -> int:
        """``n_x = 4``: ``[p_x, p_y, v, θ]``."""
        return 4

    def refs(self, k: int, x: ArrayLike, horizon: int = 1) -> FloatArray:
        """``r_{k+i}`` at ``t = (k + i) dt`` for ``i = 0..horizon`` (see the class docstring).

        Parameters
        ----------
        k : int
            Current step index (>= 0).
        x : array_like, shape ``(4,)``
            Current state; checked, but the reference does not depend on it.
        horizon : int
            ``N >= 1``.

        Returns
        -------
        ndarray, shape ``(horizon + 1, 4)``
            Rows ``[p_x, p_y, v, θ]``.
        """
        k = check_step_index(k)
        as_vector("x", x, self.state_dim)
        n = check_positive_int("horizon", horizon)
        omega = 2.0 * np.pi / self.period
        s = omega * (k + np.arange(n + 1)) * self.dt
        A = self.amplitude
        vx, vy = -np.cos(2.0 * s), np.cos(s)  # the velocity over A Ω
        # `0.0 - ...` gives +0.0 rather than -0.0 at s = 0, for tidy printed references.
        out = np.stack(
            [0.0 - 0.5 * A * np.sin(2.0 * s), A * np.sin(s), A * omega * np.hypot(vx, vy), np.arctan2(vy, vx)], axis=1
        )
        return readonly(out)


@dataclass(frozen=True, eq=False)
class UnicyclePlanner:
    r"""Point-to-point planner of the unicycle: :class:`DubinsPlanner`'s straight line, with speed.

    From the position :math:`p_0 = (p_x, p_y)` the planned positions step straight to the
    target :math:`p_r` by at most :math:`\delta` = ``max_step`` each,
    :math:`p_{i} = p_{i-1} + \min(\delta, \lVert p_r - p_{i-1} \rVert)\,(p_r - p_{i-1}) / \lVert p_r - p_{i-1} \rVert`,
    and row ``i >= 1`` is

    .. math::

        r_i = \big[p_i,\ \lVert p_i - p_{i-1} \rVert / dt,\
              \operatorname{atan2}(p_{r,y} - p_{i-1,y},\ p_{r,x} - p_{i-1,x})\big],

    the speed that covers the planned step in one sample (``δ / dt`` = 1 m/s by default)
    and the heading towards the target. Once the target is reached a row is the target
    state ``[p_r, v_r, θ_r]`` (``v_r = θ_r = 0`` by default). Row 0 is the current position
    with row 1's speed and heading (a constant in the cost, as for the car). The planner
    ignores ``v``, ``θ`` and ``k``. A target behind the car asks for ``|θ| → π``, the edge
    of ``X``, as :class:`DubinsPlanner` does.

    Parameters
    ----------
    target : array_like, shape ``(2,)`` or ``(4,)``
        ``[p_x^r, p_y^r]`` or the target state ``[p_x^r, p_y^r, v_r, θ_r]``.
    max_step : float
        ``δ > 0``, the largest planned displacement per step (m).
    dt : float
        Sampling time (s).
    """

    target: FloatArray
    max_step: float = 0.1
    dt: float = 0.1

    def __init__(self, target: ArrayLike, max_step: float = 0.1, dt: float = 0.1) -> None:
        t = as_vector("target", target)
        if t.shape[0] == 2:
            t = np.array([t[0], t[1], 0.0, 0.0])
        elif t.shape[0] != 4:
            raise ValidationError(f"`target` has length {t.shape[0]}; expected 2 ([px, py]) or 4 ([px, py, v, theta]).")
        object.__setattr__(self, "target", readonly(t))
        object.__setattr__(self, "max_step", check_positive_float("max_step", max_step))
        object.__setattr__(self, "dt", check_positive_float("dt", dt))

    def __repr__(self) -> str:
        return f"UnicyclePlanner(target={np.array2string(self.target, precision=4)}, max_step={self.max_step})"

    @property
    def state_dim(self) -> int:
        """``n_x = 4``: ``[p_x, p_y, v, θ]``."""
        return 4

    def refs(self, k: int, x: ArrayLike, horizon: int = 1) -> FloatArray:
        """The planned references ``r_k..r_{k+N}`` seen from the unicycle state ``x``.

        Parameters
        ----------
        k : int
            Current step index (>= 0); the planner does not depend on it.
        x : array_like, shape ``(4,)``
            Current state ``[p_x, p_y, v, θ]``.
        horizon : int
            ``N >= 1``.

        Returns
        -------
        ndarray, shape ``(horizon + 1, 4)``
            See the class docstring for the meaning of each row.
        """
        check_step_index(k)
        state = as_vector("x", x, self.state_dim)
        n = check_positive_int("horizon", horizon)
        out = np.empty((n + 1, 4))
        p = state[:2].copy()
        goal = self.target[:2]
        for i in range(1, n + 1):
            delta = goal - p
            dist = float(np.hypot(delta[0], delta[1]))
            # On the target the direction is undefined; the target state is the reference.
            if dist == 0.0:
                out[i] = self.target
                continue
            step = min(self.max_step, dist)
            p = goal.copy() if dist <= self.max_step else p + (step / dist) * delta
            out[i] = [p[0], p[1], step / self.dt, np.arctan2(delta[1], delta[0])]
        out[0, :2] = state[:2]
        out[0, 2:] = out[1, 2:]
        return readonly(out)


@dataclass(frozen=True)
class Planner:
    """A task with its horizon fixed: the ``(k, x_k) -> refs`` callable of closed-loop simulation.

    Parameters
    ----------
    task : ReferenceTask
        e.g. :class:`PendulumReference` or :class:`DubinsPlanner`.
    horizon : int
        ``N >= 1``; each call returns ``horizon + 1`` rows.

    Examples
    --------
    >>> plan = Planner(DubinsPlanner([0.5, 0.5]), horizon=2)
    >>> plan(0, [0.0, 0.0, 0.0]).shape
    (3, 3)
    """

    task: ReferenceTask
    horizon: int = 1

    def __post_init__(self) -> None:
        if not isinstance(self.task, ReferenceTask):
            raise TypeError(
                f"`task` must provide `state_dim` and `refs(k, x, horizon)`; got {type(self.task).__name__}."
            )
        object.__setattr__(self, "horizon", check_positive_int("horizon", self.horizon))

    @property
    def state_dim(self) -> int:
        """``n_x`` of the references."""
        return self.task.state_dim

    def __call__(self, k: int, x: ArrayLike) -> FloatArray:
        """References ``r_k..r_{k+N}`` for the state ``x`` at step ``k``, shape ``(N + 1, n_x)``."""
        return self.task.refs(k, x, self.horizon)
