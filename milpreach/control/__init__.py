"""Robust tracking MPC for NNDMs: problems, formulations, tube sets, controllers and closed-loop simulation."""

from milpreach.control.crossval import CrossValidation, adversary, cross_validate
from milpreach.control.mpc import MPC, StepContext, StepSolver, available_formulations, fallback_controls, register
from milpreach.control.problem import RobustTracking, as_hpolytope, reach_linear_constraints
from milpreach.control.results import StepResult, StepStatus, Trajectory, set_area
from milpreach.control.simulate import simulate
from milpreach.control.tube.mrpi import MRPIApproximation, dlqr, mrpi_approximation, mrpi_outer
from milpreach.control.tube.sets import TubeSets, linearize, tube_sets_at

__all__ = [
    "MPC",
    "CrossValidation",
    "MRPIApproximation",
    "RobustTracking",
    "StepContext",
    "StepResult",
    "StepSolver",
    "StepStatus",
    "Trajectory",
    "TubeSets",
    "adversary",
    "as_hpolytope",
    "available_formulations",
    "cross_validate",
    "dlqr",
    "fallback_controls",
    "linearize",
    "mrpi_approximation",
    "mrpi_outer",
    "reach_linear_constraints",
    "register",
    "set_area",
    "simulate",
    "tube_sets_at",
]
