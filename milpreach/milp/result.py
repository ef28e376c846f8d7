"""The result of one MILP / MIQP / LP solve, whatever the backend.

A :class:`MILPResult` keeps the dual bound beside the incumbent and says which one an
answer rests on, so a time-limited solve can never pass for an optimal one.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from milpreach.core.errors import InfeasibleError, SolverError
from milpreach.core.validation import FloatArray
from milpreach.milp.status import SolveStatus

__all__ = ["MILPResult", "relative_gap"]

Basis = Literal["incumbent", "dual_bound"]
Sense = Literal["min", "max"]


def relative_gap(objective: float | None, dual_bound: float, sense: Sense = "min") -> float:
    r"""The gap :math:`|f - d| / \max(1, |f|)` between incumbent ``f`` and dual bound ``d``.

    ``inf`` without an incumbent or without a finite dual bound. The ``max(1, |f|)``
    keeps the gap of an objective near 0 meaningful (HiGHS divides by ``|f|`` alone).
    """
    if objective is None or not math.isfinite(objective) or not math.isfinite(dual_bound):
        return math.inf
    diff = objective - dual_bound if sense == "min" else dual_bound - objective
    return max(diff, 0.0) / max(1.0, abs(objective))


@dataclass(frozen=True, eq=False)
class MILPResult:
    """Outcome of a solve.

    Attributes
    ----------
    status : SolveStatus
        Why the solver stopped.
    x : ndarray, shape ``(n_cols,)``, or None
        The incumbent (best feasible point found), read-only; None when none was found.
    objective : float or None
        Objective value at ``x`` in the problem's own sense (for an MIQP the true
        quadratic objective, not the outer approximation's).
    dual_bound : float
        A proven bound on the optimum: a lower bound when ``sense == "min"``, an upper
        bound when ``"max"``; ``±inf`` when the solver proved nothing. An infeasible
        minimization has ``dual_bound = +inf`` (its optimum is ``+inf``).
    gap : float
        ``|objective - dual_bound| / max(1, |objective|)``, ``inf`` when undefined.
    nodes : int
        Branch-and-bound nodes (0 for an LP).
    time : float
        Wall-clock seconds spent in the solver.
    basis : {"incumbent", "dual_bound"}
        Which number an answer built on this result rests on: the incumbent when the
        solve closed (``OPTIMAL``), the dual bound otherwise (still sound).
    sense : {"min", "max"}
    backend : str
        ``"highs"``, ``"highs-oa"``, ``"scipy"``, ``"cvxpy"`` or ``"scip"``.
    iterations : int
        Outer-approximation iterations (MIQP), simplex iterations (LP) or 0.
    message : str
        The backend's own words on why it stopped.
    info : dict
        Backend-specific extras (e.g. the OA bound history).
    """

    status: SolveStatus
    x: FloatArray | None
    objective: float | None
    dual_bound: float
    gap: float
    nodes: int
    time: float
    basis: Basis
    sense: Sense = "min"
    backend: str = "highs"
    iterations: int = 0
    message: str = ""
    info: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.x is not None:
            x = np.array(self.x, dtype=np.float64)
            x.flags.writeable = False
            object.__setattr__(self, "x", x)

    # ------------------------------------------------------------------ facts
    @property
    def closed(self) -> bool:
        """True when the solve proved optimality (within its gap tolerance)."""
        return self.status is SolveStatus.OPTIMAL

    @property
    def has_solution(self) -> bool:
        """True when there is an incumbent."""
        return self.x is not None

    @property
    def value(self) -> float:
        """The number an answer rests on: the objective when closed, else the (sound) dual bound.

        Raises
        ------
        InfeasibleError
            When the problem was proven infeasible.
        SolverError
            When there is neither an optimum nor a finite dual bound.
        """
        if self.status is SolveStatus.INFEASIBLE:
            raise InfeasibleError(f"the problem is infeasible ({self.backend}: {self.message or self.status}).")
        if self.basis == "incumbent" and self.objective is not None:
            return self.objective
        if math.isfinite(self.dual_bound):
            return self.dual_bound
        raise SolverError(
            f"{self.backend} stopped with status {self.status} and proved no finite bound; "
            "raise the time or node limit."
        )

    def require_optimal(self) -> MILPResult:
        """Return ``self`` if the solve closed, else raise :class:`SolverError` naming the status."""
        if self.status is SolveStatus.INFEASIBLE:
            raise InfeasibleError(f"the problem is infeasible ({self.backend}: {self.message or self.status}).")
        if not self.closed or self.x is None:
            raise SolverError(
                f"{self.backend} stopped with status {self.status} (objective {self.objective}, "
                f"dual bound {self.dual_bound}, gap {self.gap:.3g}); expected an optimal solution."
            )
        return self

    def __repr__(self) -> str:
        obj = "None" if self.objective is None else f"{self.objective:.6g}"
        return (
            f"MILPResult(status={self.status}, objective={obj}, dual_bound={self.dual_bound:.6g}, "
            f"gap={self.gap:.3g}, nodes={self.nodes}, time={self.time:.3g}s, basis={self.basis!r}, "
            f"backend={self.backend!r})"
        )
