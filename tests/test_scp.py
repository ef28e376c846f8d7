"""The reach step's SCP path (control/scp.py through ReachIpopt(method=...)): feasibility, agreement, options."""

from __future__ import annotations

import re

import numpy as np
import pytest

import milpreach as mr
from milpreach.bounds.reach import reach
from milpreach.control.ipopt.steps import AUTO_IPOPT_SIZE, ReachIpopt
from milpreach.control.mpc import MPC
from milpreach.control.problem import RobustTracking
from milpreach.control.results import StepStatus
from milpreach.core.errors import ValidationError
from milpreach.core.network import ReLUNetwork
from milpreach.core.nndm import NNDM
from milpreach.core.sets import Box


def random_problem(seed: int, hidden: list[int], horizon: int, nx: int = 3, nu: int = 2) -> RobustTracking:
    rng = np.random.default_rng(seed)
    widths = [nx + nu, *hidden, nx]
    Ws = [rng.normal(size=(widths[i + 1], widths[i])) / np.sqrt(widths[i]) for i in range(len(widths) - 1)]
    bs = [0.1 * rng.normal(size=widths[i + 1]) for i in range(len(widths) - 1)]
    dyn = NNDM(ReLUNetwork(Ws, bs), nx, 0.1)
    return RobustTracking(
        dyn,
        Q=np.eye(nx),
        R=0.01 * np.eye(nu),
        X=Box.linf(np.zeros(nx), 1.0),
        U=Box.linf(np.zeros(nu), 3.0),
        eps=0.1,
        horizon=horizon,
    )


@pytest.mark.parametrize(("seed", "hidden"), [(0, [16]), (1, [24, 24]), (2, [12, 12, 12])])
@pytest.mark.parametrize("horizon", [1, 3])
def test_scp_closed_loop_is_feasible_under_the_numpy_recursion(seed: int, hidden: list[int], horizon: int) -> None:
    prob = random_problem(seed, hidden, horizon)
    ctl = MPC(prob, "reach", "ipopt", method="scp")
    # the reference sits on the edge of X: the reach rows bind
    traj = mr.simulate(ctl, np.zeros(prob.state_dim), np.full(prob.state_dim, 0.95), steps=8, seed=seed)
    assert traj.violations == 0
    for step in traj.steps:
        assert step.info["path"] == "scp"
        assert step.info["scp_status"] in ("converged", "stalled", "infeasible", "iteration_limit")
        if step.fallback is not None:
            continue
        assert step.info["verified"] and step.info["violation"] <= 1e-7
    # the sets of a step are numpy's recursion at its controls
    last = traj.steps[-1]
    x = traj.states[-2]
    boxes = reach(prob.dyn, x, last.u_nominal, prob.eps, method="recursion").boxes
    for got, want in zip(last.sets, boxes, strict=True):
        np.testing.assert_array_equal(got.lower, want.lower)
        np.testing.assert_array_equal(got.upper, want.upper)


def test_scp_agrees_with_ipopt_on_the_shipped_pendulum() -> None:
    sysm = mr.systems.pendulum()
    prob = RobustTracking(sysm.dyn, Q=sysm.Q, R=sysm.R, Qf=sysm.Qf, X=sysm.X, U=sysm.U, eps=0.1, horizon=1)
    planner = sysm.planner(horizon=1)
    scp, ipopt = MPC(prob, "reach", "ipopt", method="scp"), MPC(prob, "reach", "ipopt", method="ipopt")
    compared = 0
    for x in mr.systems.pendulum_initial_states(6, 0):
        refs = planner(0, x)
        a, b = scp.solve(x, refs), ipopt.solve(x, refs)
        assert a.info["path"] == "scp" and b.info["path"] == "ipopt"
        if a.status is StepStatus.LOCAL and b.status is StepStatus.LOCAL:
            assert a.cost == pytest.approx(b.cost, rel=1e-4, abs=1e-6)
            compared += 1
        scp.reset()
        ipopt.reset()
    assert compared >= 4


def test_auto_takes_ipopt_on_small_networks_and_scp_on_large_ones() -> None:
    small = random_problem(0, [8], 1)
    assert small.dyn.net.n_relu * small.horizon <= AUTO_IPOPT_SIZE
    step = MPC(small, "reach", "ipopt").solve(np.zeros(3), np.zeros((2, 3)))
    assert step.info["path"] == "ipopt"
    large = random_problem(0, [64, 64], 3)
    assert large.dyn.net.n_relu * large.horizon > AUTO_IPOPT_SIZE
    solver = ReachIpopt(large)
    assert solver._nlp is None  # no CasADi graph built for the SCP path
    step = MPC(large, "reach", "ipopt").solve(np.zeros(3), np.zeros((4, 3)))
    assert step.info["path"] == "scp"


def test_method_is_validated() -> None:
    prob = random_problem(0, [8], 1)
    msg = "`method` must be one of 'auto', 'scp', 'ipopt'; got 'sqp'."
    with pytest.raises(ValidationError, match=re.escape(msg)):
        MPC(prob, "reach", "ipopt", method="sqp")


def test_scp_step_that_cannot_be_made_feasible_says_so() -> None:
    # a state at the edge of X with eps so large that R_1 cannot fit inside X
    prob = random_problem(3, [16], 1)
    wide = RobustTracking(prob.dyn, Q=prob.Q, R=prob.R, X=prob.X, U=Box.linf(np.zeros(2), 3.0), eps=2.5, horizon=1)
    step = MPC(wide, "reach", "ipopt", method="scp").solve(np.full(3, 0.999), np.zeros((2, 3)))
    assert step.status in (StepStatus.INFEASIBLE, StepStatus.FALLBACK)
    assert step.fallback is not None and "violate the constraints" in step.info["reason"]
    assert step.info["fallback_violation"] > 1e-7
