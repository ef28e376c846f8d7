"""Results of the robust tracking controllers: one MPC step and one closed-loop run.

Frozen values over read-only arrays; :class:`StepStatus` says what a step's answer rests on.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass, field
from enum import Enum
from typing import Any

import numpy as np

from milpreach.core.sets import Box, Zonotope
from milpreach.core.validation import FloatArray, readonly

if sys.version_info >= (3, 11):
    from enum import StrEnum
else:  # pragma: no cover - Python 3.10

    class StrEnum(str, Enum):
        """``enum.StrEnum`` of Python 3.11: members are strings and print as their value."""

        def __str__(self) -> str:
            return str(self.value)


__all__ = ["StepResult", "StepStatus", "Trajectory", "set_area"]


class StepStatus(StrEnum):
    """What the control applied at one MPC step rests on.

    ``OPTIMAL``, ``LOCAL`` and ``FEASIBLE`` apply the solver's solution (re-checked against
    the formulation's constraints); ``INFEASIBLE`` and ``FALLBACK`` apply the documented
    fallback control (:func:`milpreach.control.mpc.fallback_controls`) and name it in
    :attr:`StepResult.fallback`.
    """

    #: A global optimum, certified by an exact solver (HiGHS) within its gap.
    OPTIMAL = "optimal"
    #: A local optimum (IPOPT converged, or its point was polished to a stationary point of
    #: the ReLU piece it lies on), its constraints re-checked.
    LOCAL = "local"
    #: A re-checked feasible point without an optimality claim (the solver hit a limit).
    FEASIBLE = "feasible"
    #: The step problem has no feasible point (an empty tightened set, or the solver
    #: proved it); the fallback control was applied.
    INFEASIBLE = "infeasible"
    #: The solver returned no re-checked solution for another reason (iteration or time
    #: limit, numerical failure, a failed re-check); the fallback control was applied.
    FALLBACK = "fallback"

    @property
    def solved(self) -> bool:
        """True when the applied control is the solver's (re-checked) solution."""
        return self in (StepStatus.OPTIMAL, StepStatus.LOCAL, StepStatus.FEASIBLE)


def set_area(S: Box | Zonotope, dims: tuple[int, int] = (0, 1)) -> float:
    """Area of the projection of a box or zonotope onto coordinates ``dims`` (length in 1-D).

    The paper compares reachable boxes with tube sets by this area (its Figs. 3-4 show
    the first two state coordinates).
    """
    if isinstance(S, Box):
        if S.dim == 1:
            return float(S.upper[0] - S.lower[0])
        w = S.upper - S.lower
        return float(w[dims[0]] * w[dims[1]])
    if isinstance(S, Zonotope):
        if S.dim == 1:
            return S.volume()
        return Zonotope._trusted(S.center[list(dims)], S.generators[list(dims)]).volume()
    raise TypeError(f"`S` must be a Box or a Zonotope; got {type(S).__name__}.")


@dataclass(frozen=True, eq=False)
class StepResult:
    r"""One solved (or fallen-back) MPC step.

    Attributes
    ----------
    u : ndarray, shape ``(n_u,)``
        The control applied at this step (the plant adds the perturbation ``w``).
    u_nominal : ndarray, shape ``(N, n_u)``
        Nominal controls ``û_0..û_{N-1}`` (the solution, or the fallback sequence).
    x_nominal : ndarray, shape ``(N + 1, n_x)``
        Nominal states ``x̂_0 = x_k, ..., x̂_N`` under ``u_nominal`` (no perturbation).
    cost : float
        The step objective (Problems 2/3) at ``(x_nominal, u_nominal)``, re-evaluated in numpy.
    status : StepStatus
    sets : tuple
        ``reach``: the recursion boxes ``R_1..R_N`` (Box) at ``u_nominal``; ``reach-linear``:
        the affine boxes ``R_i(û)``; ``exact``: the recursion boxes at the solution tightened
        by the adversary's bounds (sound outer boxes of the perturbed states); ``tube``:
        ``(Z_k,)``, the tube cross-section (Zonotope); ``naive``: empty.
    set_time : float
        Seconds spent on the sets (``reach``: one evaluation of ``R_1..R_N`` at the
        solution; ``tube``: linearization, LQR gain and mRPI set).
    solve_time : float
        Seconds in the solver (for ``reach``, every iteration evaluates the sets too).
    formulation, solver : str
        The pair that produced the step.
    fallback : str or None
        The fallback rule applied (``"shifted"``, ``"zero"``), None when the solver's
        solution was applied.
    lower_bound, upper_bound : float or None
        Exact solvers: the certified bounds on the step optimum; None for IPOPT. A HiGHS step
        proven infeasible has ``lower_bound = inf``; a HiGHS step that fell back keeps the
        search's lower bound (or None) and has ``upper_bound = None``.
    info : dict
        Solver and check details (``return_status``, ``iterations``, ``verified``,
        ``violation``, ``casadi_numpy_gap``, ...).
    """

    u: FloatArray
    u_nominal: FloatArray
    x_nominal: FloatArray
    cost: float
    status: StepStatus
    sets: tuple[Any, ...]
    set_time: float
    solve_time: float
    formulation: str
    solver: str
    fallback: str | None = None
    lower_bound: float | None = None
    upper_bound: float | None = None
    info: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for name in ("u", "u_nominal", "x_nominal"):
            object.__setattr__(self, name, readonly(np.asarray(getattr(self, name), dtype=np.float64)))

    @property
    def ok(self) -> bool:
        """True when the solver's solution was applied (no fallback)."""
        return self.fallback is None

    @property
    def set_area(self) -> float:
        """Area of the first set (``R_1`` or ``Z_k``) on the first two state coordinates; nan when there is none."""
        return set_area(self.sets[0]) if self.sets else float("nan")

    def __repr__(self) -> str:
        fb = f", fallback={self.fallback!r}" if self.fallback else ""
        return (
            f"StepResult({self.formulation}/{self.solver}, status={self.status.value}, "
            f"u={np.array2string(self.u, precision=4)}, cost={self.cost:.6g}{fb})"
        )


@dataclass(frozen=True, eq=False)
class Trajectory:
    r"""One closed-loop run (:func:`milpreach.control.simulate.simulate`).

    Step ``k`` (``k = 0..T-1``) applies ``controls[k]`` plus ``perturbations[k]`` at
    ``states[k]`` and reaches ``states[k + 1]``; it is scored against
    ``references[k, 1]``, the reference the controller was given for ``x_{k+1}``.

    Attributes
    ----------
    states : ndarray, shape ``(T + 1, n_x)``
    controls : ndarray, shape ``(T, n_u)``
        Applied controls (before the perturbation).
    nominal_controls : ndarray, shape ``(T, N, n_u)``
    perturbations : ndarray, shape ``(T, n_u)``
        The sampled ``w_k`` (uniform on ``W``).
    references : ndarray, shape ``(T, N + 1, n_x)``
        The references handed to the controller at each step.
    stage_costs : ndarray, shape ``(T,)``
        :math:`(x_{k+1} - r_{k+1})^\top Q (x_{k+1} - r_{k+1}) + u_k^\top R u_k`.
    errors : ndarray, shape ``(T,)``
        :math:`\lVert x_{k+1} - r_{k+1} \rVert_2`.
    violation_flags : ndarray of bool, shape ``(T,)``
        True where ``x_{k+1}`` lies outside ``X`` (beyond ``1e-9 × (1 + scale of X)``).
    steps : tuple of StepResult
    set_areas, set_times, solve_times : ndarray, shape ``(T,)``
    """

    states: FloatArray
    controls: FloatArray
    nominal_controls: FloatArray
    perturbations: FloatArray
    references: FloatArray
    stage_costs: FloatArray
    errors: FloatArray
    violation_flags: Any
    steps: tuple[StepResult, ...]
    set_areas: FloatArray
    set_times: FloatArray
    solve_times: FloatArray

    def __post_init__(self) -> None:
        for name in (
            "states",
            "controls",
            "nominal_controls",
            "perturbations",
            "references",
            "stage_costs",
            "errors",
            "set_areas",
            "set_times",
            "solve_times",
        ):
            object.__setattr__(self, name, readonly(np.asarray(getattr(self, name), dtype=np.float64)))
        flags = np.asarray(self.violation_flags, dtype=bool)
        flags.flags.writeable = False
        object.__setattr__(self, "violation_flags", flags)

    @property
    def n_steps(self) -> int:
        """Number of closed-loop steps ``T``."""
        return int(self.controls.shape[0])

    @property
    def cost(self) -> float:
        """Average per-step cost (the paper's Tables 1 and 3)."""
        return float(self.stage_costs.mean())

    @property
    def error(self) -> float:
        """Average per-step tracking error ``||x - r||_2``."""
        return float(self.errors.mean())

    @property
    def violations(self) -> int:
        """Number of states ``x_1..x_T`` outside ``X``."""
        return int(self.violation_flags.sum())

    @property
    def infeasible_steps(self) -> int:
        """Steps whose problem was infeasible (status INFEASIBLE)."""
        return sum(1 for s in self.steps if s.status is StepStatus.INFEASIBLE)

    @property
    def fallback_steps(self) -> int:
        """Steps that applied a fallback control (INFEASIBLE or FALLBACK)."""
        return sum(1 for s in self.steps if s.fallback is not None)

    @property
    def statuses(self) -> tuple[StepStatus, ...]:
        """The status of every step."""
        return tuple(s.status for s in self.steps)

    def summary(self) -> dict[str, Any]:
        """Scalar metrics as plain Python values (for tables and JSON)."""
        return {
            "steps": self.n_steps,
            "cost": self.cost,
            "error": self.error,
            "violations": self.violations,
            "infeasible_steps": self.infeasible_steps,
            "fallback_steps": self.fallback_steps,
            "set_area_mean": float(np.nanmean(self.set_areas)) if np.isfinite(self.set_areas).any() else None,
            "set_time_mean": float(self.set_times.mean()),
            "solve_time_mean": float(self.solve_times.mean()),
        }

    def __repr__(self) -> str:
        return (
            f"Trajectory(steps={self.n_steps}, cost={self.cost:.4g}, error={self.error:.4g}, "
            f"violations={self.violations}, fallback_steps={self.fallback_steps})"
        )
