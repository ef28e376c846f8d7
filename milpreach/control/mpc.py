"""Robust tracking MPC: the controller and the formulation registry.

``MPC(prob, formulation, solver)`` looks up one implementation per (formulation, solver)
pair; a new pair is one class decorated with :func:`register` in any module. Every
registered pair follows the step template of :mod:`milpreach.control.step`; the pairs
themselves live in :mod:`milpreach.control.ipopt.steps` and :mod:`milpreach.control.highs.steps`.
"""

from __future__ import annotations

import importlib
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
from numpy.typing import ArrayLike

from milpreach.control.problem import (
    RobustTracking,
)
from milpreach.control.results import StepResult
from milpreach.core.errors import ValidationError
from milpreach.core.sets import Box
from milpreach.core.validation import FloatArray

__all__ = [
    "FORMULATIONS",
    "MPC",
    "StepContext",
    "StepSolver",
    "available_formulations",
    "fallback_controls",
    "register",
    "shift_controls",
]

# ====================================================================== registry
#: (formulation, solver) -> implementation class. Filled by :func:`register`.
FORMULATIONS: dict[tuple[str, str], type[StepSolver]] = {}

# Modules that register more pairs when imported; a missing one (not written yet, or an
# optional backend) is skipped, any other import error is raised.
_PLUGIN_MODULES = ("milpreach.control.ipopt.steps", "milpreach.control.highs.steps")
_loaded_plugins: set[str] = set()


def register(formulation: str, solver: str) -> Callable[[type[StepSolver]], type[StepSolver]]:
    """Class decorator: make ``cls`` the implementation of ``(formulation, solver)``.

    ``cls`` must subclass :class:`StepSolver`. Registering a taken pair is an error
    (re-registering the same class, as on a module reload, is allowed).
    """

    def deco(cls: type[StepSolver]) -> type[StepSolver]:
        if not (isinstance(cls, type) and issubclass(cls, StepSolver)):
            raise TypeError(f"@register({formulation!r}, {solver!r}) expects a StepSolver subclass; got {cls!r}.")
        key = (formulation, solver)
        old = FORMULATIONS.get(key)
        if old is not None and old.__qualname__ != cls.__qualname__:
            raise ValidationError(
                f"{key} is already registered to {old.__qualname__}; cannot register {cls.__qualname__}."
            )
        cls.formulation, cls.solver = formulation, solver
        FORMULATIONS[key] = cls
        return cls

    return deco


def _load_plugins() -> None:
    for name in _PLUGIN_MODULES:
        if name in _loaded_plugins:
            continue
        try:
            importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name != name:
                raise
        _loaded_plugins.add(name)


def available_formulations() -> list[tuple[str, str]]:
    """Every registered ``(formulation, solver)`` pair, sorted."""
    _load_plugins()
    return sorted(FORMULATIONS)


# ====================================================================== step interface
@dataclass(frozen=True)
class StepContext:
    """What the controller remembers between steps, handed to every step solver.

    Attributes
    ----------
    k : int
        Number of steps solved since the last reset.
    previous : ndarray, shape ``(N, n_u)``, or None
        The previous step's nominal controls (None on the first step).
    guess : ndarray, shape ``(N, n_u)``, or None
        The warm start: ``previous`` shifted by one step (None on the first step or when
        warm starting is off).
    u_prev : ndarray, shape ``(n_u,)``
        The control applied at the previous step (zeros on the first step); the tube
        formulation linearizes at ``(x_k, u_prev)``.
    """

    k: int
    previous: FloatArray | None
    guess: FloatArray | None
    u_prev: FloatArray


def shift_controls(u_nominal: FloatArray) -> FloatArray:
    """``[û_1, ..., û_{N-1}, û_{N-1}]``: a nominal sequence moved on by one step, shape ``(N, n_u)``."""
    return np.concatenate([u_nominal[1:], u_nominal[-1:]], axis=0)


def fallback_controls(
    prob: RobustTracking, previous: FloatArray | None, box: Box | None = None
) -> tuple[str, FloatArray]:
    """The documented fallback sequence for a step without a usable solution.

    * ``"shifted"``: the previous step's nominal controls shifted by one step
      (:func:`shift_controls`), clipped to ``box``;
    * ``"zero"`` (first step, nothing to shift): the zero control clipped to ``box``.

    ``box`` defaults to ``U ⊖ W``, or ``U`` when ``U ⊖ W`` is empty, so ``u + w`` stays in
    ``U`` whenever that is possible at all.

    Returns
    -------
    name : str
    controls : ndarray, shape ``(N, n_u)``
    """
    if box is None:
        box = prob.tightened_controls() or prob.U
    if previous is not None:
        return "shifted", np.clip(shift_controls(previous), box.lower, box.upper)
    zero = np.zeros((prob.horizon, prob.control_dim))
    return "zero", np.clip(zero, box.lower, box.upper)


class StepSolver(ABC):
    """One (formulation, solver) implementation: solves the step problem at ``x_k``.

    Subclasses are built once per controller (``__init__(prob, **options)``; unknown
    options are errors) and called once per step. Register them with :func:`register`.
    """

    formulation: ClassVar[str] = ""
    solver: ClassVar[str] = ""

    def __init__(self, prob: RobustTracking, **options: Any) -> None:
        self.prob = prob

    @abstractmethod
    def solve(self, x: FloatArray, refs: FloatArray, context: StepContext) -> StepResult:
        """Solve at state ``x`` ``(n_x,)`` with references ``refs`` ``(N + 1, n_x)`` (both validated)."""

    def reset(self) -> None:  # noqa: B027 - a hook, most solvers keep no state
        """Forget any state kept between steps (solver multipliers, ...)."""


# ====================================================================== the controller
class MPC:
    r"""A receding-horizon robust tracking controller.

    Parameters
    ----------
    prob : RobustTracking
    formulation : str
        ``"reach"`` (the paper's Problem 3), ``"reach-linear"``, ``"naive"``, ``"tube"``
        (Problem 2), or ``"exact"``; see :func:`available_formulations` for the pairs.
    solver : str
        ``"ipopt"`` or ``"highs"``.
    **options
        Passed to the implementation; unknown options are errors. IPOPT formulations:
        see :class:`IpoptStep`.

    Notes
    -----
    The controller keeps the previous nominal controls (the warm start and the fallback)
    and the previous applied control (the tube linearization point); :meth:`reset`
    forgets them. ``solve`` never raises for an infeasible step: it returns a
    :class:`StepResult` with status ``INFEASIBLE`` or ``FALLBACK`` and the fallback
    (:func:`fallback_controls`) applied.
    """

    def __init__(self, prob: RobustTracking, formulation: str = "reach", solver: str = "ipopt", **options: Any) -> None:
        if not isinstance(prob, RobustTracking):
            raise TypeError(f"`prob` must be a RobustTracking; got {type(prob).__name__}.")
        key = (formulation, solver)
        if key not in FORMULATIONS:
            _load_plugins()
        if key not in FORMULATIONS:
            pairs = ", ".join(f"({f!r}, {s!r})" for f, s in sorted(FORMULATIONS))
            raise ValidationError(
                f"no implementation of formulation={formulation!r} with solver={solver!r}; "
                f"the allowed (formulation, solver) pairs are: {pairs}."
            )
        self._prob = prob
        self._impl = FORMULATIONS[key](prob, **options)
        self.reset()

    @property
    def prob(self) -> RobustTracking:
        """The problem being controlled."""
        return self._prob

    @property
    def formulation(self) -> str:
        """The formulation name."""
        return self._impl.formulation

    @property
    def solver(self) -> str:
        """The solver name."""
        return self._impl.solver

    @property
    def implementation(self) -> StepSolver:
        """The registered step solver doing the work."""
        return self._impl

    def __repr__(self) -> str:
        return f"MPC(formulation={self.formulation!r}, solver={self.solver!r}, prob={self._prob!r})"

    def reset(self) -> None:
        """Forget the warm start, the previous nominal controls and the previous applied control."""
        self._k = 0
        self._previous: FloatArray | None = None
        self._u_prev = np.zeros(self._prob.control_dim)
        self._impl.reset()

    def solve(self, x: ArrayLike, refs: ArrayLike) -> StepResult:
        """Solve one step and remember its solution for the next.

        Parameters
        ----------
        x : array_like, shape ``(n_x,)``
            The current state ``x_k``.
        refs : array_like, shape ``(N + 1, n_x)``
            The references ``r_k..r_{k+N}``.

        Returns
        -------
        StepResult
        """
        xv = self._prob.check_state(x)
        rv = self._prob.check_refs(refs)
        guess = None if self._previous is None else shift_controls(self._previous)
        ctx = StepContext(self._k, self._previous, guess, self._u_prev.copy())
        result = self._impl.solve(xv, rv, ctx)
        self._k += 1
        self._previous = np.array(result.u_nominal)
        self._u_prev = np.array(result.u)
        return result
