"""The template of every MPC step: prepare, solve, check, fall back.

Each (formulation, solver) pair fills in three hooks: ``_prepare`` (the per-step sets and
data), ``_search`` (the solver's candidate controls) and ``_check`` (a numpy re-check of a
candidate against the formulation). :class:`TemplateStep` runs them in one order for every
pair, verifies the candidate, and applies :func:`~milpreach.control.mpc.fallback_controls`
whenever there is no verified candidate, with the reason in ``info``.
"""

from __future__ import annotations

import math
from abc import abstractmethod
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

from milpreach.control.mpc import StepContext, StepSolver, fallback_controls
from milpreach.control.problem import RobustTracking
from milpreach.control.results import StepResult, StepStatus
from milpreach.core.blas import blas_single_threaded
from milpreach.core.errors import SolverError, ValidationError
from milpreach.core.nndm import NNDM
from milpreach.core.sets import Box
from milpreach.core.validation import FloatArray, check_no_kwargs

__all__ = ["Candidate", "Check", "PreparedStep", "TemplateStep", "nominal_rollout"]


def nominal_rollout(dyn: NNDM, x: FloatArray, u: FloatArray) -> FloatArray:
    """``dyn.rollout(x, u)`` for trusted ``x`` ``(n_x,)`` and ``u`` ``(N, n_u)``, shape ``(N + 1, n_x)``.

    :meth:`NNDM._rollout` without the input validation: the steps call it on numbers they
    validated or made themselves.
    """
    return np.asarray(dyn._rollout(x[None], u[None])[0])


@dataclass(kw_only=True)
class PreparedStep:
    """What one step needs beyond ``x`` and ``refs``, built by a formulation's ``_prepare``.

    Attributes
    ----------
    controls : Box or None
        Bounds on every nominal control ``û_i``; None when the set is empty (status
        INFEASIBLE, fallback applied).
    set_time : float
        Seconds spent computing sets for this step.
    infeasible : str or None
        Why the step is infeasible before solving (status INFEASIBLE, fallback applied).
    failed : str or None
        Why the step problem could not be formed (status FALLBACK, fallback applied),
        e.g. no stabilizing tube gain.
    data : dict
        Formulation-specific values (the tube's K and Z_k, ...).

    Solver families extend it with what their solver is handed (the IPOPT steps'
    constraint bounds, the global search's state rows).
    """

    controls: Box | None
    set_time: float = 0.0
    infeasible: str | None = None
    failed: str | None = None
    data: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class Check:
    """A numpy re-check of candidate controls: worst violation (``<= tol`` passes), sets, details."""

    violation: float
    sets: tuple[Any, ...]
    info: dict[str, Any]
    set_time: float = 0.0


@dataclass
class Candidate:
    """What a solver's ``_search`` found.

    Attributes
    ----------
    u : ndarray, shape ``(N, n_u)``, or None
        The candidate nominal controls; None when the solver has none (fallback applied
        with ``status``).
    status : StepStatus
        The status of the step if the candidate passes its re-check.
    info : dict
        Solver facts for ``StepResult.info``.
    solve_time : float
        Seconds in the solver.
    check : Check or None
        The candidate's re-check when the solver already ran it (else it is run here).
    lower : float or None
        A certified lower bound of the step's optimal cost (global solvers).
    rejected : StepStatus
        The status when the candidate fails its re-check.
    source : str
        Who produced the candidate, for the rejection message.
    """

    u: FloatArray | None
    status: StepStatus
    info: dict[str, Any]
    solve_time: float
    check: Check | None = None
    lower: float | None = None
    rejected: StepStatus = StepStatus.FALLBACK
    source: str = "the solver"


class TemplateStep(StepSolver):
    """A step solver that follows the template: prepare, search, check, fall back.

    Subclasses set :attr:`options` (the names their ``__init__`` takes), call
    :meth:`_reject_unknown` with the keyword arguments left over, set ``check_tol``, and
    implement :meth:`_prepare`, :meth:`_search` and :meth:`_check`.
    """

    #: Names of the options the class accepts (subclasses extend it).
    options: ClassVar[tuple[str, ...]] = ()
    #: Whether an empty control set or an infeasibility found before solving proves the
    #: step infeasible (a lower bound of +inf; the global solvers report it).
    certifies_infeasibility: ClassVar[bool] = False

    check_tol: float

    def _reject_unknown(self, unknown: dict[str, Any]) -> None:
        check_no_kwargs(f"the ({self.formulation!r}, {self.solver!r}) formulation", unknown, self.options)

    # ------------------------------------------------------------------ hooks
    @abstractmethod
    def _prepare(self, x: FloatArray, refs: FloatArray, context: StepContext) -> PreparedStep:
        """Per-step sets and data; ``failed``/``infeasible`` end the step before solving."""

    @abstractmethod
    def _search(self, x: FloatArray, refs: FloatArray, context: StepContext, prep: PreparedStep) -> Candidate:
        """Run the solver on the prepared step (``prep.controls`` is not None)."""

    @abstractmethod
    def _check(self, x: FloatArray, u: FloatArray, prep: PreparedStep) -> Check:
        """Re-check candidate controls ``u`` ``(N, n_u)`` in numpy against the formulation."""

    def _applied(self, x: FloatArray, u: FloatArray, xs: FloatArray, prep: PreparedStep) -> FloatArray:
        """The control applied at ``x`` given the nominal solution (default: ``û_0``)."""
        return np.array(u[0])

    def _accepted(self, candidate: Candidate) -> None:
        """Hook: the candidate passed its re-check and is applied (solvers keep warm starts)."""

    # ------------------------------------------------------------------ the step
    def solve(self, x: FloatArray, refs: FloatArray, context: StepContext) -> StepResult:
        # A step's products are of a few rows, where BLAS threads only cost (and, on a
        # loaded machine, spin through the Python between products): one thread throughout.
        with blas_single_threaded():
            return self._solve(x, refs, context)

    def _solve(self, x: FloatArray, refs: FloatArray, context: StepContext) -> StepResult:
        prep = self._prepare(x, refs, context)
        if prep.failed is not None:
            return self._fallback(x, refs, context, prep, StepStatus.FALLBACK, {"reason": prep.failed}, 0.0)
        if prep.controls is None or prep.infeasible is not None:
            reason = prep.infeasible or "the control constraint set is empty"
            lower = math.inf if self.certifies_infeasibility else None
            return self._fallback(x, refs, context, prep, StepStatus.INFEASIBLE, {"reason": reason}, 0.0, lower)
        found = self._search(x, refs, context, prep)
        if found.u is None:
            return self._fallback(x, refs, context, prep, found.status, found.info, found.solve_time, found.lower)
        u = found.u
        check = found.check if found.check is not None else self._check(x, u, prep)
        info = {**found.info, **check.info, "violation": check.violation}
        info["verified"] = bool(check.violation <= self.check_tol)
        if not info["verified"]:
            info["reason"] = (
                f"{found.source} returned controls that violate the constraints by {check.violation:.3g} "
                f"(re-check tolerance {self.check_tol:.3g})"
            )
            info["rejected_u_nominal"] = u
            return self._fallback(x, refs, context, prep, found.rejected, info, found.solve_time, found.lower)
        self._accepted(found)
        prob = self.prob
        xs = nominal_rollout(prob.dyn, x, u)
        cost = prob.objective(xs, u, refs)
        return StepResult(
            u=self._applied(x, u, xs, prep),
            u_nominal=u,
            x_nominal=xs,
            cost=cost,
            status=found.status,
            sets=check.sets,
            set_time=prep.set_time + check.set_time,
            solve_time=found.solve_time,
            formulation=self.formulation,
            solver=self.solver,
            # the solver's cost and this one sum in different orders: a bound a rounding error
            # above the cost is clipped to it (still a lower bound: the optimum is <= cost)
            lower_bound=None if found.lower is None else float(min(found.lower, cost)),
            upper_bound=None if found.lower is None else float(cost),
            info=info,
        )

    def _fallback(
        self,
        x: FloatArray,
        refs: FloatArray,
        context: StepContext,
        prep: PreparedStep,
        status: StepStatus,
        info: dict[str, Any],
        solve_time: float,
        lower: float | None = None,
    ) -> StepResult:
        """Apply :func:`fallback_controls` and report it, re-checked like any solution.

        The sequence is clipped to the formulation's control set when it is not empty
        (``U ⊖ W`` for reach, ``U`` for naive, ``U ⊖ K Z ⊖ W`` for tube), else to ``U ⊖ W``
        or ``U``. ``info["fallback_violation"]`` says how far it is from feasible (NaN,
        with ``info["fallback_check_error"]``, when the re-check itself cannot run).
        """
        prob: RobustTracking = self.prob
        name, u = fallback_controls(prob, context.previous, prep.controls)
        sets: tuple[Any, ...] = ()
        set_time = 0.0
        try:
            check = self._check(x, u, prep)
        except (ValidationError, SolverError) as exc:
            info = {**info, "fallback_violation": math.nan, "fallback_check_error": str(exc)}
        else:
            extra = {f"fallback_{k}": v for k, v in check.info.items()}
            info = {**info, "fallback_violation": check.violation, **extra}
            sets, set_time = check.sets, check.set_time
        xs = nominal_rollout(prob.dyn, x, u)
        return StepResult(
            u=self._applied(x, u, xs, prep),
            u_nominal=u,
            x_nominal=xs,
            cost=prob.objective(xs, u, refs),
            status=status,
            sets=sets,
            set_time=prep.set_time + set_time,
            solve_time=solve_time,
            formulation=self.formulation,
            solver=self.solver,
            fallback=name,
            lower_bound=None if lower is None else float(lower),
            upper_bound=None,
            info=info,
        )
