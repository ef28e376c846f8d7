"""Solvers for the exact encodings: HiGHS (MILP, LP, QP; MIQP by outer approximation),
scipy.optimize.milp, cvxpy and optional SCIP, all returning one :class:`MILPResult`.
"""

from milpreach.milp.result import MILPResult
from milpreach.milp.status import SolveStatus
from milpreach.solvers.highs import HighsSolver, solve_milp
from milpreach.solvers.quadratic import solve_miqp, solve_miqp_oa, solve_qp

__all__ = [
    "HighsSolver",
    "MILPResult",
    "SolveStatus",
    "solve_milp",
    "solve_miqp",
    "solve_miqp_oa",
    "solve_qp",
]
