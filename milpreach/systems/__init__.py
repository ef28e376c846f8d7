"""The benchmark systems (the paper's Pendulum and DubinsCar, a unicycle) with shipped NNDMs.

``pendulum()`` and ``dubins_car()`` give a :class:`System`: the trained NNDM, the sets and
costs of the paper's Section 5.1, its tracking task and the true RobotZoo.jl dynamics.
``unicycle(size)`` gives a unicycle with speed as a state, with a network of size
``"2x32"``, ``"2x64"``, ``"3x128"`` or ``"4x256"``.
``train_system`` / ``train_and_save`` refit the networks with torch.

Tasks plug into closed-loop simulation as ``(k, x_k) -> refs`` callables::

    pend = pendulum()
    refs_fn = pend.planner(horizon=1)              # r: θ = 0.12 k dt, θ̇ = 0.12
    car = dubins_car()
    refs_fn = car.planner([0.5, -0.3], horizon=1)  # the paper's planner towards a target
    refs = refs_fn(0, [0.0, 0.0, 0.0])             # shape (horizon + 1, n_x)
    uni = unicycle(size="3x128")
    refs_fn = uni.planner(horizon=5)               # its figure-eight; planner(target, 5) to a point
"""

from milpreach.systems._training import TrainRecipe, TrainResult, train_and_save, train_system
from milpreach.systems.base import (
    SYSTEMS,
    UNICYCLE_SIZES,
    System,
    SystemSpec,
    dubins_car,
    dubins_near_constraint_tasks,
    dubins_tasks,
    get_spec,
    pendulum,
    pendulum_initial_states,
    unicycle,
    unicycle_near_constraint_tasks,
    unicycle_tasks,
)
from milpreach.systems.dynamics import dubins_ode, pendulum_ode, rk4_step, unicycle_ode
from milpreach.systems.references import (
    DubinsPlanner,
    PendulumReference,
    Planner,
    ReferenceTask,
    UnicycleFigureEight,
    UnicyclePlanner,
)

__all__ = [
    "SYSTEMS",
    "UNICYCLE_SIZES",
    "DubinsPlanner",
    "PendulumReference",
    "Planner",
    "ReferenceTask",
    "System",
    "SystemSpec",
    "TrainRecipe",
    "TrainResult",
    "UnicycleFigureEight",
    "UnicyclePlanner",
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
    "unicycle",
    "unicycle_near_constraint_tasks",
    "unicycle_ode",
    "unicycle_tasks",
]
