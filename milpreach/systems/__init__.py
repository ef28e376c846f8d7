"""The paper's benchmark systems (Pendulum, DubinsCar) with shipped pretrained NNDMs.

``pendulum()`` and ``dubins_car()`` give a :class:`System`: the trained NNDM, the sets and
costs of the paper's Section 5.1, its tracking task and the true RobotZoo.jl dynamics.
``train_system`` / ``train_and_save`` refit the networks with torch.

Tasks plug into closed-loop simulation as ``(k, x_k) -> refs`` callables::

    pend = pendulum()
    refs_fn = pend.planner(horizon=1)              # r: θ = 0.12 k dt, θ̇ = 0.12
    car = dubins_car()
    refs_fn = car.planner([0.5, -0.3], horizon=1)  # the paper's planner towards a target
    refs = refs_fn(0, [0.0, 0.0, 0.0])             # shape (horizon + 1, n_x)
"""

from milpreach.systems._training import TrainRecipe, TrainResult, train_and_save, train_system
from milpreach.systems.base import (
    SYSTEMS,
    System,
    SystemSpec,
    dubins_car,
    dubins_near_constraint_tasks,
    dubins_tasks,
    get_spec,
    pendulum,
    pendulum_initial_states,
)
from milpreach.systems.dynamics import dubins_ode, pendulum_ode, rk4_step
from milpreach.systems.references import DubinsPlanner, PendulumReference, Planner, ReferenceTask

__all__ = [
    "SYSTEMS",
    "DubinsPlanner",
    "PendulumReference",
    "Planner",
    "ReferenceTask",
    "System",
    "SystemSpec",
    "TrainRecipe",
    "TrainResult",
    "dubins_car",
    "dubins_near_constraint_tasks",
    "dubins_ode",
    "dubins_tasks",
    "get_spec",
    "pendulum",
    "pendulum_initial_states",
    "pendulum_ode",
    "rk4_step",
    "train_and_save",
    "train_system",
]
