"""Issue 4's external check, rebuilt: cross_validate and simulate on models unlike the shipped ones.

The check runs ``simulate`` with ``reach``/``ipopt`` and ``exact``/``highs`` at horizons 1, 3 and 5
on a model with more states and a deeper network than Pendulum and DubinsCar, and expects
``cv.ok`` at states along the trajectories, no constraint violation in either closed loop,
and the ``exact`` cost at most the ``reach`` cost at every state checked. The models here are
random ReLU networks (4 or 5 states, 1 or 2 controls, three hidden layers of 16-24; at N = 5
smaller ones of 2 or 3 states), so
nothing is tuned to a shipped model.
"""

from __future__ import annotations

import numpy as np
import pytest

from milpreach.control.crossval import CrossValidation, cross_validate
from milpreach.control.mpc import MPC
from milpreach.control.problem import RobustTracking
from milpreach.control.results import StepStatus, Trajectory
from milpreach.control.simulate import reference_window, simulate
from milpreach.core.network import ReLUNetwork
from milpreach.core.nndm import NNDM
from milpreach.core.sets import Box

DT = 0.1


def unseen_nndm(seed: int, nx: int, nu: int, hidden: tuple[int, ...]) -> NNDM:
    """A random ReLU NNDM, weights ~ N(0, 1/fan_in): unit-scale dynamics on the unit box."""
    rng = np.random.default_rng(seed)
    widths = [nx + nu, *hidden, nx]
    Ws = [rng.normal(size=(widths[i + 1], widths[i])) / np.sqrt(widths[i]) for i in range(len(widths) - 1)]
    bs = [0.2 * rng.normal(size=widths[i + 1]) for i in range(len(widths) - 1)]
    return NNDM(ReLUNetwork(Ws, bs), nx, DT)


def unseen_task(
    seed: int, nx: int, nu: int, hidden: tuple[int, ...], horizon: int, ref_scale: float, steps: int
) -> tuple[RobustTracking, np.ndarray, np.ndarray]:
    """Problem, start state and references: X the unit box, U = [-2, 2]^nu, eps = 0.1.

    The reference sits at ``ref_scale`` times a random corner-ish point of ``X``: with
    ``ref_scale`` near 1 some of its coordinates lie outside ``X``, so the state
    constraints (and for ``exact`` the robust ones) bind.
    """
    prob = RobustTracking(
        unseen_nndm(seed, nx, nu, hidden),
        Q=np.eye(nx),
        R=0.01 * np.eye(nu),
        X=Box.linf(np.zeros(nx), 1.0),
        U=Box.linf(np.zeros(nu), 2.0),
        eps=0.1,
        horizon=horizon,
    )
    rng = np.random.default_rng(seed)
    x0 = rng.uniform(-0.5, 0.5, nx)
    ref = ref_scale * rng.uniform(0.8, 1.2, nx) * rng.choice([-1.0, 1.0], nx)
    return prob, x0, np.tile(ref, (steps + horizon + 1, 1))


def assert_exact_at_most_reach(cv: CrossValidation) -> None:
    """``exact`` cost <= ``reach`` cost: exactly when exact started from reach's point, else to ``cv``'s tolerance."""
    ex, re_ = cv.results[("exact", "highs")], cv.results[("reach", "ipopt")]
    if not re_.status.solved:
        return
    assert ex.status.solved, cv.table()
    if "previous" in ex.info["warm_started"]:
        # reach's point was certified and became exact's first incumbent: no tolerance at all
        assert ex.cost <= re_.cost, cv.table()
    else:
        assert ex.cost <= re_.cost + cv.cost_tol * (1.0 + abs(re_.cost)), cv.table()


def run_check(
    prob: RobustTracking, x0: np.ndarray, refs: np.ndarray, steps: int, seed: int, cv_at: dict[str, list[int]]
) -> None:
    """The external check on one task: both closed loops, then cross_validate at states ``cv_at`` of each."""
    trajs: dict[str, Trajectory] = {}
    for formulation, solver in (("reach", "ipopt"), ("exact", "highs")):
        traj = simulate(MPC(prob, formulation, solver), x0, refs, steps=steps, seed=seed)
        assert traj.violations == 0, (formulation, np.flatnonzero(traj.violation_flags))
        trajs[formulation] = traj
    for step in trajs["exact"].steps:
        # every exact step closed its gap and was certified by the adversary
        assert step.status is StepStatus.OPTIMAL, step.info.get("message")
        assert step.info["verified"] and step.info["adversary"].certified
        assert step.lower_bound is not None and step.lower_bound <= step.cost
    N = prob.horizon
    for formulation, traj in trajs.items():
        for k in cv_at.get(formulation, []):
            cv = cross_validate(prob, traj.states[k], reference_window(refs, k, N))
            assert cv.ok, cv.table()
            assert_exact_at_most_reach(cv)


# ====================================================================== default run
def test_four_states_two_controls_three_hidden_layers_at_horizon_one() -> None:
    prob, x0, refs = unseen_task(0, 4, 2, (16, 16, 16), horizon=1, ref_scale=1.0, steps=3)
    run_check(prob, x0, refs, steps=3, seed=0, cv_at={"reach": [2]})


def test_four_states_one_control_closed_loops_at_horizon_three() -> None:
    # cross_validate at N = 3 (about 10 s here: every pair, four CasADi builds) is in the slow runs
    prob, x0, refs = unseen_task(0, 4, 1, (16, 16, 16), horizon=3, ref_scale=1.0, steps=3)
    run_check(prob, x0, refs, steps=3, seed=0, cv_at={})


def test_a_step_infeasible_for_every_pair_cross_validates() -> None:
    # x_1 = x_0 + dt (c + 0.01 u) with c = 8 on the first coordinate: from x_0 = 0.5 no
    # control keeps x_1 <= 1 (0.5 + 0.8 - 0.02 > 1), so every formulation is infeasible
    # and every check must say so without failing.
    # z = (x, u) --[M; -M], [c; -c]--> relu --[I, -I]--> f = M z + c
    M = np.array([[0.0, 0.0, 0.01], [0.0, 0.0, 0.01]])
    c = np.array([8.0, 0.0])
    net = ReLUNetwork([np.vstack([M, -M]), np.hstack([np.eye(2), -np.eye(2)])], [np.concatenate([c, -c]), np.zeros(2)])
    prob = RobustTracking(
        NNDM(net, 2, DT), Q=np.eye(2), R=0.01, X=Box.linf(np.zeros(2), 1.0), U=Box([-2.0], [2.0]), eps=0.1, horizon=1
    )
    cv = cross_validate(prob, [0.5, 0.0], np.zeros((2, 2)))
    assert cv.ok, cv.table()
    assert cv.results[("exact", "highs")].status is StepStatus.INFEASIBLE
    assert cv.results[("naive", "highs")].status is StepStatus.INFEASIBLE
    assert not cv.results[("reach", "ipopt")].status.solved


# ====================================================================== the heavier runs
@pytest.mark.slow
@pytest.mark.parametrize(
    ("seed", "nx", "nu", "hidden", "horizon", "ref_scale"),
    [
        (1, 4, 2, (24, 24, 24), 1, 1.0),
        (3, 5, 2, (16, 20, 16), 1, 1.0),
        (5, 4, 2, (24, 16, 24), 1, 1.0),
        (0, 4, 1, (16, 16, 16), 3, 1.0),
        (1, 4, 1, (24, 24, 24), 3, 1.0),
        # closed loops with two controls at N = 3 are left out: a step there takes 10-60 s
        # (see HighsStep's `time_limit`), too long for the slow run's budget; one such step
        # is checked below
    ],
)
def test_unseen_models_closed_loop_and_cross_validation(
    seed: int, nx: int, nu: int, hidden: tuple[int, ...], horizon: int, ref_scale: float
) -> None:
    steps = 10
    prob, x0, refs = unseen_task(seed, nx, nu, hidden, horizon, ref_scale, steps)
    cv_at = {"reach": [5], "exact": [0, 9]} if horizon == 1 else {"reach": [9], "exact": [5]}
    run_check(prob, x0, refs, steps=steps, seed=seed, cv_at=cv_at)


@pytest.mark.slow
@pytest.mark.parametrize(("seed", "nx", "nu", "hidden"), [(0, 2, 1, (8, 8)), (1, 3, 1, (12,)), (2, 2, 2, (8,))])
def test_unseen_models_at_horizon_five_close_and_cross_validate(
    seed: int, nx: int, nu: int, hidden: tuple[int, ...]
) -> None:
    # N = 5 (5 to 10 control variables): every exact step of a short closed loop closes its
    # gap and is certified, and cross_validate holds at one state of each loop
    prob, x0, refs = unseen_task(seed, nx, nu, hidden, 5, 1.0, 4)
    run_check(prob, x0, refs, steps=4, seed=seed, cv_at={"reach": [3], "exact": [2]})


@pytest.mark.slow
def test_an_exact_step_with_two_controls_at_horizon_three_closes_its_gap() -> None:
    # Four states, two controls, three hidden layers of 16, N = 3: every one of the 144
    # neurons is unstable over the control box. The search closes its gap (triangle
    # relaxation bounds once the cells run into thousands; before them it stopped unclosed
    # at a 240 s limit on a step like this), certifies the answer, and it is no worse than
    # reach's, whose feasible set lies inside exact's.
    prob, x0, refs = unseen_task(2, 4, 2, (16, 16, 16), horizon=3, ref_scale=1.0, steps=1)
    window = reference_window(refs, 0, 3)
    step = MPC(prob, "exact", "highs").solve(x0, window)
    assert step.status is StepStatus.OPTIMAL, step.info.get("message")
    assert step.info["verified"] and step.info["adversary"].certified
    assert step.lower_bound is not None and step.lower_bound <= step.cost
    # the gap is the tolerance itself once closed (lower = upper - gap_tol, up to the rounding of the difference)
    assert step.info["gap"] <= step.info["gap_tol"] + 1e-14 * abs(step.cost)
    reach = MPC(prob, "reach", "ipopt").solve(x0, window)
    if reach.status.solved:
        # exact stops within its gap tolerance (1e-8 relative) of its optimum
        assert step.cost <= reach.cost + 1e-7 * (1.0 + abs(reach.cost))
