"""The backend-neutral MILP/MIQP model, solve results and statuses, and the scipy/cvxpy emitters."""

from milpreach.milp.model import MILPModel
from milpreach.milp.result import MILPResult
from milpreach.milp.status import SolveStatus

__all__ = ["MILPModel", "MILPResult", "SolveStatus"]
