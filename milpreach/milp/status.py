"""Solver statuses: one explicit enum, mapped one by one from every backend.

HiGHS (``HighsModelStatus``), ``scipy.optimize.milp`` and SCIP each report why they
stopped in their own words; :class:`SolveStatus` is the common vocabulary.
"""

from __future__ import annotations

import sys
from enum import Enum
from typing import Any

if sys.version_info >= (3, 11):
    from enum import StrEnum
else:  # pragma: no cover - Python 3.10

    class StrEnum(str, Enum):
        """``enum.StrEnum`` of Python 3.11: members are strings and print as their value."""

        def __str__(self) -> str:
            return str(self.value)


__all__ = ["SolveStatus", "from_cvxpy", "from_highs", "from_scip", "from_scipy"]


class SolveStatus(StrEnum):
    """Why a solver stopped.

    Only :attr:`OPTIMAL` means the incumbent is (within the gap tolerance) the optimum;
    every limit status keeps a dual bound beside a possibly missing incumbent.
    """

    OPTIMAL = "optimal"
    INFEASIBLE = "infeasible"
    UNBOUNDED = "unbounded"
    INFEASIBLE_OR_UNBOUNDED = "infeasible_or_unbounded"
    TIME_LIMIT = "time_limit"
    NODE_LIMIT = "node_limit"
    ITERATION_LIMIT = "iteration_limit"
    SOLUTION_LIMIT = "solution_limit"
    GAP_LIMIT = "gap_limit"
    GAP_REACHED = "gap_limit"  # alias: stopped at a gap tolerance (SCIP's "gaplimit")
    OBJECTIVE_BOUND = "objective_bound"
    OBJECTIVE_TARGET = "objective_target"
    MEMORY_LIMIT = "memory_limit"
    INTERRUPTED = "interrupted"
    NOT_SOLVED = "not_solved"
    ERROR = "error"
    UNKNOWN = "unknown"

    @property
    def is_limit(self) -> bool:
        """True when the solver stopped on a budget: the dual bound is valid, the incumbent may not be optimal."""
        return self in _LIMITS


_LIMITS = frozenset(
    {
        SolveStatus.TIME_LIMIT,
        SolveStatus.NODE_LIMIT,
        SolveStatus.ITERATION_LIMIT,
        SolveStatus.SOLUTION_LIMIT,
        SolveStatus.GAP_LIMIT,
        SolveStatus.OBJECTIVE_BOUND,
        SolveStatus.OBJECTIVE_TARGET,
        SolveStatus.MEMORY_LIMIT,
        SolveStatus.INTERRUPTED,
    }
)

# HighsModelStatus member name -> SolveStatus. Names (not ints) so a renumbering in a
# future highspy cannot silently change the meaning; anything not listed is UNKNOWN.
_HIGHS: dict[str, SolveStatus] = {
    "kOptimal": SolveStatus.OPTIMAL,
    "kInfeasible": SolveStatus.INFEASIBLE,
    "kUnbounded": SolveStatus.UNBOUNDED,
    "kUnboundedOrInfeasible": SolveStatus.INFEASIBLE_OR_UNBOUNDED,
    "kTimeLimit": SolveStatus.TIME_LIMIT,
    "kIterationLimit": SolveStatus.ITERATION_LIMIT,
    # HiGHS reports its node limit (mip_max_nodes) as a solution limit; the caller that
    # set a node limit refines it to NODE_LIMIT (see ``from_highs``).
    "kSolutionLimit": SolveStatus.SOLUTION_LIMIT,
    "kObjectiveBound": SolveStatus.OBJECTIVE_BOUND,
    "kObjectiveTarget": SolveStatus.OBJECTIVE_TARGET,
    "kInterrupt": SolveStatus.INTERRUPTED,
    "kHighsInterrupt": SolveStatus.INTERRUPTED,
    "kMemoryLimit": SolveStatus.MEMORY_LIMIT,
    "kNotset": SolveStatus.NOT_SOLVED,
    "kLoadError": SolveStatus.ERROR,
    "kModelError": SolveStatus.ERROR,
    "kPresolveError": SolveStatus.ERROR,
    "kSolveError": SolveStatus.ERROR,
    "kPostsolveError": SolveStatus.ERROR,
    # An empty model (no columns) is trivially solved at its objective offset.
    "kModelEmpty": SolveStatus.OPTIMAL,
    "kUnknown": SolveStatus.UNKNOWN,
}

# scipy.optimize.milp: 0 optimal, 1 iteration or time limit, 2 infeasible, 3 unbounded, 4 other.
_SCIPY: dict[int, SolveStatus] = {
    0: SolveStatus.OPTIMAL,
    1: SolveStatus.UNKNOWN,  # a limit the message does not name
    2: SolveStatus.INFEASIBLE,
    3: SolveStatus.UNBOUNDED,
    4: SolveStatus.UNKNOWN,
}

# pyscipopt ``Model.getStatus()`` strings.
_SCIP: dict[str, SolveStatus] = {
    "optimal": SolveStatus.OPTIMAL,
    "infeasible": SolveStatus.INFEASIBLE,
    "unbounded": SolveStatus.UNBOUNDED,
    "inforunbd": SolveStatus.INFEASIBLE_OR_UNBOUNDED,
    "timelimit": SolveStatus.TIME_LIMIT,
    "nodelimit": SolveStatus.NODE_LIMIT,
    "totalnodelimit": SolveStatus.NODE_LIMIT,
    "stallnodelimit": SolveStatus.NODE_LIMIT,
    "gaplimit": SolveStatus.GAP_LIMIT,
    "sollimit": SolveStatus.SOLUTION_LIMIT,
    "bestsollimit": SolveStatus.SOLUTION_LIMIT,
    "memlimit": SolveStatus.MEMORY_LIMIT,
    "userinterrupt": SolveStatus.INTERRUPTED,
    "terminate": SolveStatus.INTERRUPTED,
    "restartlimit": SolveStatus.ITERATION_LIMIT,
    "unknown": SolveStatus.UNKNOWN,
}


# cvxpy ``Problem.status`` strings. "inaccurate" answers are not proofs: UNKNOWN.
_CVXPY: dict[str, SolveStatus] = {
    "optimal": SolveStatus.OPTIMAL,
    "infeasible": SolveStatus.INFEASIBLE,
    "unbounded": SolveStatus.UNBOUNDED,
    "user_limit": SolveStatus.TIME_LIMIT,
    "infeasible_or_unbounded": SolveStatus.INFEASIBLE_OR_UNBOUNDED,
    "optimal_inaccurate": SolveStatus.UNKNOWN,
    "infeasible_inaccurate": SolveStatus.UNKNOWN,
    "unbounded_inaccurate": SolveStatus.UNKNOWN,
    "solver_error": SolveStatus.ERROR,
}


def from_highs(model_status: Any, *, node_limit_set: bool = False) -> SolveStatus:
    """Map a ``highspy.HighsModelStatus`` (or its member name) to :class:`SolveStatus`.

    Parameters
    ----------
    model_status : highspy.HighsModelStatus or str
    node_limit_set : bool
        True when the solve ran with ``mip_max_nodes``; HiGHS then reports the node
        limit as ``kSolutionLimit``, which is refined to :attr:`SolveStatus.NODE_LIMIT`.
    """
    name = model_status if isinstance(model_status, str) else getattr(model_status, "name", str(model_status))
    status = _HIGHS.get(name, SolveStatus.UNKNOWN)
    if status is SolveStatus.SOLUTION_LIMIT and node_limit_set:
        return SolveStatus.NODE_LIMIT
    return status


def from_scipy(status: int, message: str = "", *, node_limit_set: bool = False) -> SolveStatus:
    """Map ``scipy.optimize.milp``'s ``status`` (and its ``message``) to :class:`SolveStatus`.

    scipy folds every limit into status 1 and reports HiGHS statuses it does not know
    (the node limit, HiGHS's "solution limit") as status 4; its message quotes HiGHS's
    own words, which tell them apart.
    """
    text = message.lower()
    if int(status) in (1, 4):
        if "time limit" in text:
            return SolveStatus.TIME_LIMIT
        if "solution limit" in text or "node limit" in text:
            return SolveStatus.NODE_LIMIT if node_limit_set else SolveStatus.SOLUTION_LIMIT
        if "iteration limit" in text:
            return SolveStatus.ITERATION_LIMIT
        if "interrupt" in text:
            return SolveStatus.INTERRUPTED
    return _SCIPY.get(int(status), SolveStatus.UNKNOWN)


def from_scip(status: str) -> SolveStatus:
    """Map a pyscipopt ``Model.getStatus()`` string to :class:`SolveStatus`."""
    return _SCIP.get(str(status).lower(), SolveStatus.UNKNOWN)


def from_cvxpy(status: str) -> SolveStatus:
    """Map a cvxpy ``Problem.status`` string to :class:`SolveStatus`."""
    return _CVXPY.get(str(status).lower(), SolveStatus.UNKNOWN)
