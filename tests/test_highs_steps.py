"""The HiGHS formulations (exact, reach-linear, naive, tube): known answers, global optimality, robustness, limits."""

from __future__ import annotations

import math
import re
from typing import Any

import numpy as np
import pytest
import scipy.sparse as sp
from conftest import seeded_nndm
from hypothesis import given, settings
from hypothesis import strategies as st

from milpreach.control.highs.adversary import adversary
from milpreach.control.highs.cell_problem import CellProblem, StateRows
from milpreach.control.highs.cells import CellSearch, _Cell
from milpreach.control.highs.search_types import CellOptions
from milpreach.control.highs.steps import ExactHighs, NaiveHighs, formulation_violation
from milpreach.control.mpc import MPC, available_formulations
from milpreach.control.problem import RobustTracking, state_constraint_blocks
from milpreach.control.results import StepStatus
from milpreach.control.simulate import simulate, violation_tolerance
from milpreach.core.errors import ShapeError, ValidationError
from milpreach.core.network import ReLUNetwork
from milpreach.core.nndm import NNDM
from milpreach.core.sets import Box, HPolytope
from milpreach.encoders import encode
from milpreach.milp.status import SolveStatus
from milpreach.solvers.qp import SmallQP, box_lower_bounds, certified_lower_bound
from milpreach.solvers.quadratic import solve_miqp_oa
from milpreach.systems import dubins_car, pendulum

DT = 0.1
HIGHS_PAIRS = [("exact", "highs"), ("naive", "highs"), ("reach-linear", "highs"), ("tube", "highs")]


# ---------------------------------------------------------------------- handmade models
def affine_relu_pairs(M: np.ndarray, c: np.ndarray) -> ReLUNetwork:
    """f(z) = M z + c exactly, for every z, with unstable neurons wherever M z + c changes sign.

    z --[M; -M], [c; -c]--> relu --[I, -I], 0--> f      (relu(a) - relu(-a) = a)
    """
    n = M.shape[0]
    return ReLUNetwork([np.vstack([M, -M]), np.hstack([np.eye(n), -np.eye(n)])], [np.concatenate([c, -c]), np.zeros(n)])


def affine_all_active(M: np.ndarray, c: np.ndarray, offset: float = 50.0) -> ReLUNetwork:
    """f(z) = M z + c where M z + c + offset > 0 (every neuron active, no binaries at all).

    z --M, c + offset--> relu --I, -offset--> f
    """
    n = M.shape[0]
    return ReLUNetwork([M, np.eye(n)], [c + offset, np.full(n, -offset)])


# double integrator p' = v, v' = u: f(p, v, u) = (v, u)
DOUBLE_INTEGRATOR = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])


def random_nndm(seed: int, nx: int = 2, nu: int = 1, hidden: tuple[int, ...] = (8, 8), scale: float = 1.0) -> NNDM:
    return seeded_nndm(seed, nx, nu, hidden, scale, DT)


def lqr_least_squares(
    prob: RobustTracking, M: np.ndarray, c: np.ndarray, x: np.ndarray, refs: np.ndarray
) -> np.ndarray:
    """The minimizer of the step cost for the affine model x+ = A x + B u + d, no constraints."""
    nx, nu, N = prob.state_dim, prob.control_dim, prob.horizon
    A = np.eye(nx) + DT * M[:, :nx]
    B = DT * M[:, nx:]
    d = DT * c
    F, G = [x], [np.zeros((nx, N * nu))]
    for i in range(N):
        Gi = A @ G[-1]
        Gi[:, i * nu : (i + 1) * nu] += B
        F.append(A @ F[-1] + d)
        G.append(Gi)
    H = np.kron(np.eye(N), prob.R)
    g = np.zeros(N * nu)
    for i in range(N + 1):
        W = prob.Qf if i == N else prob.Q
        H = H + G[i].T @ W @ G[i]
        g = g + G[i].T @ W @ (F[i] - refs[i])
    return np.linalg.solve(H, -g).reshape(N, nu)


def near_bound_problem(eps: float = 0.5, horizon: int = 1, all_active: bool = True) -> RobustTracking:
    build = affine_all_active if all_active else affine_relu_pairs
    dyn = NNDM(build(DOUBLE_INTEGRATOR, np.zeros(2)), 2, DT)
    return RobustTracking(dyn, Q=np.eye(2), R=0.01, X=Box([-1, -2], [1, 2]), U=Box([-5], [5]), eps=eps, horizon=horizon)


# x = (0, 1.9), r_1 = (0.5, 3): the cost alone wants u = 5.5; v+ = 1.9 + 0.1 (u + w) <= 2
X_NEAR = np.array([0.0, 1.9])
REFS_NEAR = np.array([[0.0, 0.0], [0.5, 3.0]])


# ====================================================================== registry and options
def test_the_four_highs_pairs_are_registered() -> None:
    pairs = available_formulations()
    for pair in HIGHS_PAIRS:
        assert pair in pairs
    ctl = MPC(near_bound_problem(), "exact", "highs")
    assert isinstance(ctl.implementation, ExactHighs)
    assert (ctl.formulation, ctl.solver) == ("exact", "highs")


BAD_OPTIONS = [
    ({"gap_abs": -1.0}, ValidationError, "`gap_abs` must be a finite number >= 0; got -1.0."),
    ({"gap_rel": "x"}, ValidationError, "`gap_rel` must be a finite number >= 0; got 'x'."),
    ({"time_limit": 0.0}, ValidationError, "`time_limit` must be a finite number > 0; got 0.0."),
    ({"node_limit": 0}, ValidationError, "`node_limit` must be an integer >= 1; got 0."),
    ({"max_patterns": 2.5}, ValidationError, "`max_patterns` must be an integer >= 1; got 2.5."),
    ({"qp": "gurobi"}, ValidationError, "`qp` must be one of ['auto', 'highs', 'clarabel', 'daqp']; got 'gurobi'."),
    ({"warm_start": True}, ValidationError, "`warm_start` must be one of ['previous', 'ipopt', 'none']; got True."),
    ({"check_tol": -1e-9}, ValidationError, "`check_tol` must be a finite number > 0; got -1e-09."),
    ({"method": "bnb"}, ValidationError, "`method` must be one of ['cells', 'milp']; got 'bnb'."),
    ({"hessian": "exact"}, TypeError, "the ('naive', 'highs') formulation got unexpected option(s) hessian; its"),
]


@pytest.mark.parametrize(("options", "error", "message"), BAD_OPTIONS)
def test_options_are_validated(options: dict[str, Any], error: type[Exception], message: str) -> None:
    with pytest.raises(error, match=re.escape(message)):
        MPC(near_bound_problem(), "naive", "highs", **options)


def test_controllers_pickle_before_and_after_a_step() -> None:
    import pickle

    ctl = MPC(near_bound_problem(), "exact", "highs")
    first = pickle.loads(pickle.dumps(ctl)).solve(X_NEAR, REFS_NEAR)
    ctl.solve(X_NEAR, REFS_NEAR)
    again = pickle.loads(pickle.dumps(ctl)).solve(X_NEAR, REFS_NEAR)  # with its kept scenarios
    np.testing.assert_allclose(again.u, first.u, atol=1e-9)


def test_tube_options_are_validated() -> None:
    with pytest.raises(ValidationError, match=re.escape("`mrpi_relative` must be True or False; got 1.")):
        MPC(near_bound_problem(), "tube", "highs", mrpi_relative=1)
    with pytest.raises(ValidationError, match=re.escape("`mrpi_epsilon` must be a finite number > 0; got 0.")):
        MPC(near_bound_problem(), "tube", "highs", mrpi_epsilon=0)


# ====================================================================== known answers
@pytest.mark.parametrize("formulation", ["exact", "reach-linear", "naive", "tube"])
@pytest.mark.parametrize("horizon", [1, 3])
@pytest.mark.parametrize("all_active", [True, False])
def test_unconstrained_step_is_the_least_squares_answer(formulation: str, horizon: int, all_active: bool) -> None:
    # An affine model (as a ReLU network, with or without unstable neurons) with X and U far
    # away: every HiGHS formulation is the LQR/least-squares problem, solved to its optimum.
    rng = np.random.default_rng(horizon)
    M = np.array([[0.0, 1.0, 0.0], [-0.5, -0.2, 1.0]])
    c = np.array([0.1, -0.2])
    build = affine_all_active if all_active else affine_relu_pairs
    dyn = NNDM(build(M, c), 2, DT)
    # |u| <= 40 keeps every neuron of the all-active net active (its offset is 50)
    prob = RobustTracking(
        dyn,
        Q=np.diag([1.0, 0.5]),
        R=0.05,
        Qf=np.diag([2.0, 1.0]),
        X=Box.linf(np.zeros(2), 1e3),
        U=Box([-40.0], [40.0]),
        eps=0.01,
        horizon=horizon,
    )
    x = rng.normal(size=2)
    refs = rng.normal(size=(horizon + 1, 2))
    step = MPC(prob, formulation, "highs").solve(x, refs)
    expected = lqr_least_squares(prob, M, c, x, refs)
    assert step.status is StepStatus.OPTIMAL
    np.testing.assert_allclose(step.u_nominal, expected, atol=1e-6)
    np.testing.assert_allclose(step.u, expected[0], atol=1e-6)
    np.testing.assert_allclose(step.x_nominal, dyn.rollout(x, step.u_nominal))
    assert step.cost == pytest.approx(prob.objective(step.x_nominal, step.u_nominal, refs), abs=1e-12)
    assert step.lower_bound is not None and step.upper_bound is not None
    assert step.lower_bound <= step.upper_bound + 1e-12
    # the proven bound is the final cut, upper - gap_tol (up to the rounding of that difference)
    assert step.upper_bound - step.lower_bound <= step.info["gap_tol"] + 1e-14 * abs(step.upper_bound)
    assert step.info["verified"] and step.info["state_error"] <= 1e-9
    if all_active:
        assert step.info["binaries"] == 0  # the big-M MILP would have no binaries at all


@pytest.mark.parametrize("all_active", [True, False])
def test_near_bound_answers(all_active: bool) -> None:
    # naive: v+ = 1.9 + 0.1 u <= 2 gives u <= 1; exact: the worst w = +eps gives
    # 1.9 + 0.1 (u + 0.5) <= 2, u <= 0.5, however the linear model is written as a network.
    # reach-linear is that too when every neuron is active (CROWN is exact); with the
    # relu(a) - relu(-a) pairs its relaxation over all of U is looser, as under IPOPT.
    prob = near_bound_problem(all_active=all_active)
    steps = {f: MPC(prob, f, "highs").solve(X_NEAR, REFS_NEAR) for f in ("exact", "reach-linear", "naive")}
    np.testing.assert_allclose(steps["naive"].u, [1.0], atol=1e-6)
    np.testing.assert_allclose(steps["exact"].u, [0.5], atol=1e-6)
    if all_active:
        np.testing.assert_allclose(steps["reach-linear"].u, [0.5], atol=1e-6)
    else:
        ipopt = MPC(prob, "reach-linear", "ipopt").solve(X_NEAR, REFS_NEAR)
        np.testing.assert_allclose(steps["reach-linear"].u, ipopt.u, atol=1e-6)
        assert steps["reach-linear"].u[0] < 0.5 - 1e-3
    for step in steps.values():
        assert step.status is StepStatus.OPTIMAL
        assert step.info["violation"] <= violation_tolerance(prob)
    exact = steps["exact"]
    assert exact.info["adversary"].certified
    (R1,) = exact.sets
    assert R1.upper[1] <= 2.0 + 1e-8 and R1.upper[1] >= 2.0 - 1e-6  # the robust constraint is active
    assert exact.info["scenarios"] >= 1  # the worst perturbation became a scenario


def test_tube_highs_matches_tube_ipopt_and_applies_the_feedback_law() -> None:
    prob = near_bound_problem(eps=0.2)
    hi = MPC(prob, "tube", "highs").solve(X_NEAR, REFS_NEAR)
    ip = MPC(prob, "tube", "ipopt").solve(X_NEAR, REFS_NEAR)
    assert hi.status is StepStatus.OPTIMAL
    np.testing.assert_allclose(hi.u_nominal, ip.u_nominal, atol=1e-6)
    assert hi.cost <= ip.cost + 1e-6 * (1 + abs(ip.cost))
    assert len(hi.sets) == 1 and hi.sets[0].dim == 2  # (Z_k,)
    K = hi.info["K"]
    np.testing.assert_allclose(hi.u, hi.u_nominal[0] + K @ (X_NEAR - hi.x_nominal[0]))


def test_qp_backends_agree() -> None:
    prob = RobustTracking(
        random_nndm(3), Q=np.eye(2), R=0.01, X=Box([-1, -1], [1, 1]), U=Box([-3], [3]), eps=0.1, horizon=2
    )
    x, refs = np.array([0.3, -0.2]), np.tile([0.6, 0.9], (3, 1))
    a = MPC(prob, "naive", "highs", qp="highs").solve(x, refs)
    b = MPC(prob, "naive", "highs", qp="clarabel").solve(x, refs)
    assert a.status is b.status is StepStatus.OPTIMAL
    assert a.cost == pytest.approx(b.cost, rel=1e-8, abs=1e-10)


# ====================================================================== global optimality
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_cell_search_equals_the_big_m_miqp(seed: int) -> None:
    # The nominal problem of a small random net, N = 2: the cells' optimum is the big-M MIQP's
    # (HiGHS outer approximation on the whole box), an independent exact solver.
    dyn = random_nndm(seed, hidden=(6, 6), scale=2.0)
    N = 2
    rng = np.random.default_rng(seed)
    x = rng.uniform(-0.5, 0.5, 2)
    refs = rng.uniform(-1, 1, (N + 1, 2))
    Q, R = np.eye(2), np.array([[0.01]])
    U = Box([-2.0], [2.0])
    enc = encode(dyn, N, x, U)
    n = enc.model.n_cols
    P = sp.lil_array((n, n))
    cvec = np.zeros(n)
    offset = float((x - refs[0]) @ Q @ (x - refs[0]))
    for i in range(1, N + 1):
        cols = enc.state_columns(i)
        P[np.ix_(cols, cols)] = Q
        cvec[cols] = -2.0 * Q @ refs[i]
        offset += float(refs[i] @ Q @ refs[i])
    for i in range(N):
        ucol = enc.map.columns("u", i)
        P[np.ix_(ucol, ucol)] = R
    miqp = solve_miqp_oa(enc.model.with_objective(cvec, P.tocsr(), offset), tol=1e-9, rel_tol=1e-9)
    problem = CellProblem(dyn, x, refs, Q, Q, R, np.tile(U.lower, (N, 1)), np.tile(U.upper, (N, 1)))
    res = CellSearch(problem, CellOptions(qp="clarabel")).run()
    assert res.closed and miqp.closed
    assert res.upper == pytest.approx(miqp.objective, abs=1e-7)
    assert res.lower <= miqp.objective + 1e-7
    assert problem.cost(res.u) == pytest.approx(res.upper, abs=1e-12)


def test_naive_step_beats_a_dense_grid() -> None:
    # N = 2, one control: no point of a 161 x 161 grid is better than the global optimum,
    # and the optimum is within the grid's resolution of the best grid point.
    dyn = random_nndm(7, hidden=(8,), scale=3.0)
    X = Box([-1.0, -1.0], [1.0, 1.0])
    prob = RobustTracking(dyn, Q=np.eye(2), R=0.01, X=X, U=Box([-2], [2]), eps=0.1, horizon=2)
    x, refs = np.array([0.2, 0.1]), np.tile([0.8, -0.5], (3, 1))
    step = MPC(prob, "naive", "highs").solve(x, refs)
    assert step.status is StepStatus.OPTIMAL
    g = np.linspace(-2, 2, 161)
    us = np.stack(np.meshgrid(g, g, indexing="ij"), axis=-1).reshape(-1, 2, 1)
    traj = dyn.rollout(np.broadcast_to(x, (us.shape[0], 2)), us)
    feasible = np.all(np.abs(traj[:, 1:]) <= 1.0, axis=(1, 2))
    e = traj - refs
    cost = (e[:, :2] ** 2).sum(axis=(1, 2)) + (e[:, 2] ** 2).sum(axis=1) + 0.01 * (us**2).sum(axis=(1, 2))
    best = float(cost[feasible].min())
    assert step.cost <= best + 1e-9
    assert step.cost >= best - 0.05  # a grid spacing of 0.025 cannot hide more


def _max_on_window(dyn: NNDM, x: np.ndarray, lo: float, hi: float, row: np.ndarray) -> float:
    """Exact max of row' x_1(v) over v in [lo, hi] for a one-hidden-layer net (a PWL function of v)."""
    W, b = dyn.net.weights[0], dyn.net.biases[0]
    nx = dyn.state_dim
    pre0 = W[:, :nx] @ x + b
    slope = W[:, nx]
    with np.errstate(divide="ignore", invalid="ignore"):
        kinks = -pre0 / slope
    pts = np.concatenate([[lo, hi], kinks[np.isfinite(kinks) & (kinks > lo) & (kinks < hi)]])
    xs = dyn.step(np.broadcast_to(x, (pts.size, nx)), pts[:, None])
    return float((xs @ row).max())


def test_exact_step_is_the_robust_global_optimum_of_a_tiny_net() -> None:
    # One control, N = 1, one hidden layer: x_1 is piecewise linear in v = u + w, so the
    # worst case of each row over the window [u - eps, u + eps] is exact at its ends and
    # kinks. On a grid of u, the best robustly feasible point bounds the optimum from
    # above; the exact step must be at most it, robust, and within the grid resolution.
    dyn = random_nndm(11, hidden=(10,), scale=4.0)
    eps = 0.3
    X = Box([-0.6, -0.6], [0.6, 0.6])
    prob = RobustTracking(dyn, Q=np.eye(2), R=0.01, X=X, U=Box([-3], [3]), eps=eps, horizon=1)
    x, refs = np.array([0.3, 0.4]), np.array([[0.0, 0.0], [0.9, 0.9]])
    step = MPC(prob, "exact", "highs").solve(x, refs)
    assert step.status is StepStatus.OPTIMAL
    rows = [(P.H[j], P.h[j]) for P, _ in state_constraint_blocks(prob) for j in range(P.n_constraints)]

    def robust(u: float) -> bool:
        return all(_max_on_window(dyn, x, u - eps, u + eps, r) <= h for r, h in rows)

    u_star = float(step.u_nominal[0, 0])
    assert all(_max_on_window(dyn, x, u_star - eps, u_star + eps, r) <= h + 1e-8 for r, h in rows)
    grid = np.linspace(-3 + eps, 3 - eps, 2001)
    ok = np.array([robust(u) for u in grid])
    assert ok.any()
    xs = dyn.step(np.broadcast_to(x, (grid.size, 2)), grid[:, None])
    cost = ((x - refs[0]) ** 2).sum() + ((xs - refs[1]) ** 2).sum(axis=1) + 0.01 * grid**2
    best = float(cost[ok].min())
    assert step.cost <= best + 1e-9
    assert step.cost >= best - 0.05
    # the robust constraint binds here: naive goes further and is not robust
    naive = MPC(prob, "naive", "highs").solve(x, refs)
    assert naive.cost < step.cost - 1e-6
    assert not robust(float(naive.u_nominal[0, 0]))


# ====================================================================== robustness in closed loop
def near_constraint_pendulum(eps: float, horizon: int = 1) -> RobustTracking:
    pend = pendulum()
    return RobustTracking(
        pend.dyn, Q=pend.Q, R=pend.R, X=Box([-np.pi, -1.0], [np.pi, 1.0]), U=pend.U, eps=eps, horizon=horizon
    )


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_exact_keeps_every_closed_loop_trajectory_in_X(seed: int) -> None:
    # The reference runs away past theta_dot = 1: naive rides the bound and the perturbation
    # pushes it out; exact never leaves X.
    prob = near_constraint_pendulum(eps=0.5)
    refs = np.tile([0.8, 2.5], (12, 1))
    exact = simulate(MPC(prob, "exact", "highs"), [0.0, 0.5], refs, steps=8, seed=seed)
    naive = simulate(MPC(prob, "naive", "highs"), [0.0, 0.5], refs, steps=8, seed=seed)
    assert exact.violations == 0
    assert exact.fallback_steps == 0
    assert all(s.status is StepStatus.OPTIMAL for s in exact.steps)
    assert naive.violations > 0


def test_exact_cost_is_at_most_reach_cost_along_a_closed_loop() -> None:
    prob = near_constraint_pendulum(eps=0.3)
    refs = np.tile([0.8, 2.5], (12, 1))
    traj = simulate(MPC(prob, "exact", "highs"), [0.0, 0.5], refs, steps=6, seed=0)
    reach_ctl = MPC(prob, "reach", "ipopt")
    for k, step in enumerate(traj.steps):
        reach_step = reach_ctl.solve(traj.states[k], traj.references[k])
        assert reach_step.status.solved
        # IPOPT meets its constraints to ~1e-9, which can buy it a cost ~1e-9 below the optimum
        slack = 1e-8 * (1 + abs(reach_step.cost))
        assert step.cost <= reach_step.cost + slack
        assert step.lower_bound is not None and step.lower_bound <= reach_step.cost + slack


def test_exact_keeps_its_scenarios_between_steps_and_forgets_them_on_reset() -> None:
    prob = near_bound_problem()
    ctl = MPC(prob, "exact", "highs")
    first = ctl.solve(X_NEAR, REFS_NEAR)
    assert first.info["scenarios"] >= 1
    impl = ctl.implementation
    assert isinstance(impl, ExactHighs)
    assert len(impl._scenarios) == first.info["scenarios"]
    second = ctl.solve(X_NEAR, REFS_NEAR)
    np.testing.assert_allclose(second.u_nominal, first.u_nominal, atol=1e-9)
    assert second.info["iterations"] == 1  # the kept scenario already cuts the naive optimum off
    ctl.reset()
    assert impl._scenarios == ()


@pytest.mark.parametrize("system", ["pendulum", "dubins"])
def test_shipped_models_steps_are_certified(system: str) -> None:
    sysm = pendulum() if system == "pendulum" else dubins_car()
    prob = RobustTracking(sysm.dyn, Q=sysm.Q, R=sysm.R, X=sysm.X, U=sysm.U, eps=0.1, horizon=1)
    rng = np.random.default_rng(0)
    for _ in range(2):
        x = sysm.X.sample(1, rng)[0] * 0.5
        refs = np.tile(x + 0.1, (2, 1))
        step = MPC(prob, "exact", "highs").solve(x, refs)
        assert step.status is StepStatus.OPTIMAL
        assert step.info["adversary"].certified
        assert step.info["state_error"] <= 1e-6
        assert formulation_violation(prob, "exact", x, step.u_nominal) <= violation_tolerance(prob)


# ====================================================================== infeasible, limits
def test_empty_tightened_controls_is_infeasible_with_the_zero_fallback() -> None:
    prob = near_bound_problem(eps=6.0)  # U = [-5, 5] is narrower than W
    step = MPC(prob, "exact", "highs").solve(X_NEAR, REFS_NEAR)
    assert step.status is StepStatus.INFEASIBLE and step.fallback == "zero"
    assert step.lower_bound == math.inf and step.upper_bound is None
    assert "empty" in step.info["reason"]
    np.testing.assert_array_equal(step.u, [0.0])


def test_a_proven_infeasible_step_reports_an_infinite_lower_bound() -> None:
    # From v = 1.99 no control in [-5, 5] keeps v+ = v + 0.1 u inside [-2, 2] after a jump:
    # X_f = {v >= 2.5} is out of reach (v+ <= 2.49).
    base = near_bound_problem()
    Xf = HPolytope([[0.0, -1.0]], [-2.5])
    prob = RobustTracking(base.dyn, Q=base.Q, R=base.R, X=Box([-1, -3], [1, 3]), U=base.U, eps=0.0, Xf=Xf)
    for f in ("exact", "naive"):
        step = MPC(prob, f, "highs").solve([0.0, 1.99], REFS_NEAR)
        assert step.status is StepStatus.INFEASIBLE, f
        assert step.lower_bound == math.inf
        assert step.fallback == "zero"


def test_a_node_limit_reports_both_bounds_never_optimal() -> None:
    prob = RobustTracking(
        random_nndm(5, hidden=(16, 16), scale=2.0),
        Q=np.eye(2),
        R=0.01,
        X=Box([-2, -2], [2, 2]),
        U=Box([-3], [3]),
        eps=0.1,
        horizon=3,
    )
    x, refs = np.array([0.5, -0.4]), np.tile([1.2, 0.8], (4, 1))
    full = MPC(prob, "naive", "highs").solve(x, refs)
    assert full.status is StepStatus.OPTIMAL and full.info["nodes"] > 4
    limited = MPC(prob, "naive", "highs", node_limit=2).solve(x, refs)
    assert limited.status in (StepStatus.FEASIBLE, StepStatus.FALLBACK)
    assert "node limit (2) reached" in limited.info["message"]
    assert limited.lower_bound is not None and limited.lower_bound <= full.cost + 1e-9
    if limited.status is StepStatus.FEASIBLE:
        assert limited.upper_bound == pytest.approx(limited.cost)
        assert limited.cost >= full.cost - 1e-9
    else:
        assert limited.upper_bound is None and limited.fallback is not None


def test_a_time_limit_stops_the_search_with_its_bounds() -> None:
    prob = RobustTracking(
        random_nndm(5, hidden=(16, 16), scale=2.0),
        Q=np.eye(2),
        R=0.01,
        X=Box([-2, -2], [2, 2]),
        U=Box([-3], [3]),
        eps=0.1,
        horizon=3,
    )
    x, refs = np.array([0.5, -0.4]), np.tile([1.2, 0.8], (4, 1))
    step = MPC(prob, "exact", "highs", time_limit=1e-9).solve(x, refs)
    assert step.status in (StepStatus.FEASIBLE, StepStatus.FALLBACK)
    assert "time limit" in step.info["message"]
    assert step.lower_bound is not None


def test_warm_start_from_ipopt_and_previous_is_offered() -> None:
    prob = near_bound_problem()
    ctl = MPC(prob, "exact", "highs", warm_start="ipopt")
    first = ctl.solve(X_NEAR, REFS_NEAR)
    assert "ipopt" in first.info["warm_started"]
    second = ctl.solve(X_NEAR, REFS_NEAR)
    assert "previous" in second.info["warm_started"]
    none = MPC(prob, "exact", "highs", warm_start="none")
    none.solve(X_NEAR, REFS_NEAR)
    assert none.solve(X_NEAR, REFS_NEAR).info["warm_started"] == ()


# ====================================================================== the adversary
@pytest.mark.parametrize("horizon", [1, 3])
def test_adversary_bounds_every_sampled_perturbation(horizon: int) -> None:
    dyn = random_nndm(2, hidden=(12, 12), scale=2.0)
    prob = RobustTracking(dyn, Q=np.eye(2), R=0.01, X=Box([-1, -1], [1, 1]), U=Box([-3], [3]), eps=0.4, horizon=horizon)
    rng = np.random.default_rng(horizon)
    x, us = np.array([0.3, -0.5]), rng.uniform(-2, 2, (horizon, 1))
    full = adversary(prob, x, us, precheck=False)
    quick = adversary(prob, x, us)
    assert full.milps == len(full.rows) and quick.milps <= full.milps
    ws = rng.uniform(-0.4, 0.4, (4000, horizon, 1))
    traj = dyn.rollout(np.broadcast_to(x, (4000, 2)), us[None] + ws)
    blocks = state_constraint_blocks(prob)
    for row, other in zip(full.rows, quick.rows, strict=True):
        P, i = blocks[row.block]
        sampled = float((traj[:, i] @ P.H[row.row]).max())
        assert sampled <= row.bound + 1e-9
        assert row.value <= row.bound + 1e-9 and row.bound - row.value <= 1e-6  # the MILP closed
        assert row.w is not None and np.all(np.abs(row.w) <= 0.4)
        reached = float(P.H[row.row] @ dyn.rollout(x, us, row.w)[i])
        assert reached == pytest.approx(row.value, abs=1e-9)
        assert other.bound >= row.bound - 1e-9  # CROWN never beats the exact worst case
    assert full.state_error <= 1e-6
    assert full.certified == (full.bound_violation <= full.tol)


def test_adversary_scenarios_are_the_violating_perturbations() -> None:
    prob = near_bound_problem(eps=0.5)
    rep = adversary(prob, X_NEAR, [[4.0]])
    # v+ = 1.9 + 0.1 (4 + w) > 2 for every w: the worst is w = +0.5, a violation of 0.35
    assert not rep.certified
    assert rep.violation == pytest.approx(0.35, abs=1e-8)
    (w,) = rep.scenarios()
    np.testing.assert_allclose(w, [[0.5]], atol=1e-8)
    assert rep.worst().bound == pytest.approx(2.35, abs=1e-8)


def test_adversary_rejects_bad_input() -> None:
    prob = near_bound_problem(horizon=2)
    with pytest.raises(TypeError, match=re.escape("`prob` must be a RobustTracking; got str.")):
        adversary("prob", X_NEAR, [[0.0], [0.0]])  # type: ignore[arg-type]
    with pytest.raises(ShapeError, match=re.escape("`us` has shape (3, 1); expected (2, 1): one control per step")):
        adversary(prob, X_NEAR, np.zeros((3, 1)))
    with pytest.raises(ValidationError, match=re.escape("`us` must be finite; `us[1, 0]` is nan.")):
        adversary(prob, X_NEAR, [[0.0], [np.nan]])
    with pytest.raises(ShapeError, match=re.escape("`x` has length 3; expected 2.")):
        adversary(prob, [0.0, 0.0, 0.0], np.zeros((2, 1)))
    with pytest.raises(ValidationError, match=re.escape("`precheck` must be True or False; got 1.")):
        adversary(prob, X_NEAR, np.zeros((2, 1)), precheck=1)  # type: ignore[arg-type]
    with pytest.raises(ValidationError, match=re.escape("`tol` must be a finite number >= 0; got -1.")):
        adversary(prob, X_NEAR, np.zeros((2, 1)), tol=-1)
    with pytest.raises(ValidationError, match=re.escape("`time_limit` must be a finite number > 0; got 0.0.")):
        adversary(prob, X_NEAR, np.zeros((2, 1)), time_limit=0.0)


def test_formulation_violation_rejects_unknown_formulations() -> None:
    with pytest.raises(ValidationError, match=re.escape("`formulation` must be one of 'exact', 'naive', 'reach'")):
        formulation_violation(near_bound_problem(), "robust", X_NEAR, [[0.0]])


# ====================================================================== the QP certificate
@settings(derandomize=True, deadline=None, max_examples=40)
@given(seed=st.integers(0, 10_000), d=st.integers(1, 5), m=st.integers(0, 6))
def test_certified_lower_bound_is_below_the_optimum_for_any_multipliers(seed: int, d: int, m: int) -> None:
    rng = np.random.default_rng(seed)
    L = rng.normal(size=(d, d))
    H = L @ L.T / d
    g, A = rng.normal(size=d), rng.normal(size=(m, d))
    lo, hi = -np.ones(d), np.ones(d)
    b = np.abs(A).sum(axis=1) * rng.uniform(-0.2, 0.8, m)  # some rows cut the box, some do not
    out = SmallQP("clarabel").solve(H, g, 0.5, lo, hi, A, b)
    if not out.feasible:
        return
    assert out.u is not None
    assert out.lower <= out.value + 1e-9 * (1 + abs(out.value))
    assert out.value - out.lower <= 1e-7 * (1 + abs(out.value))  # tight at the solution
    for _ in range(5):  # any point and any multipliers give a valid bound
        u, lam = rng.uniform(-1, 1, d), rng.uniform(0, 2, m)
        assert certified_lower_bound(H, g, 0.5, lo, hi, A, b, u, lam) <= out.value + 1e-9


@settings(derandomize=True, deadline=None, max_examples=30)
@given(seed=st.integers(0, 10_000), d=st.integers(1, 4), rank=st.integers(0, 4))
def test_box_lower_bounds_are_below_every_box_minimum(seed: int, d: int, rank: int) -> None:
    # PSD Hessians of every rank (singular ones included), minimizers inside and outside the
    # box: each bound is at most the QP's minimum over the box and at most every sampled value
    rng = np.random.default_rng(seed)
    P = 6
    L = rng.normal(size=(P, d, min(rank, d)))
    H = np.einsum("pik,pjk->pij", L, L)
    g, c = rng.normal(scale=3.0, size=(P, d)), rng.normal(size=P)
    lo = rng.uniform(-1.0, 0.0, d)
    hi = lo + rng.uniform(0.1, 2.0, d)
    lb = box_lower_bounds(H, g, c, lo, hi)
    assert lb.shape == (P,) and np.all(np.isfinite(lb))
    U = rng.uniform(lo, hi, size=(400, d))
    for p in range(P):
        vals = np.einsum("ni,ij,nj->n", U, H[p], U) + U @ g[p] + c[p]
        assert lb[p] <= vals.min() + 1e-9 * (1 + abs(vals.min()))
        out = SmallQP("clarabel").solve(H[p], g[p], float(c[p]), lo, hi, np.zeros((0, d)), np.zeros(0))
        assert lb[p] <= out.value + 1e-7 * (1 + abs(out.value))
        if rank >= d and np.all(np.abs(np.linalg.solve(H[p], g[p]) / 2 + (lo + hi) / 2) < (hi - lo) / 2 - 1e-3):
            # the minimizer inside the box: the bound is the minimum itself
            assert out.value - lb[p] <= 1e-6 * (1 + abs(out.value))


def test_cell_search_reports_a_feasible_incumbent_and_its_model_error() -> None:
    dyn = random_nndm(4, hidden=(8, 8), scale=2.0)
    N = 2
    rows = (StateRows(np.vstack([np.eye(2), -np.eye(2)]), np.full(4, 0.7), 1),)
    problem = CellProblem(
        dyn,
        np.array([0.1, 0.2]),
        np.tile([0.9, 0.9], (N + 1, 1)),
        np.eye(2),
        np.eye(2),
        np.array([[0.01]]),
        np.full((N, 1), -2.0),
        np.full((N, 1), 2.0),
        nominal_rows=rows,
    )
    res = CellSearch(problem, CellOptions()).run()
    assert res.closed and res.u is not None
    assert problem.violation(res.u) <= problem.feas_tol
    assert res.state_error <= 1e-9
    assert res.nodes >= res.leaves >= 1 and res.qps >= res.leaves
    assert res.lower <= res.upper <= res.lower + 1e-7
    assert isinstance(NaiveHighs, type)


# ====================================================================== the MILP method, polytopes, bounds
MILP_CASES = [
    ("near", lambda: near_bound_problem(all_active=False), X_NEAR, REFS_NEAR),
    (
        "tiny",
        lambda: RobustTracking(
            random_nndm(11, hidden=(10,), scale=4.0),
            Q=np.eye(2),
            R=0.01,
            X=Box([-0.6, -0.6], [0.6, 0.6]),
            U=Box([-3], [3]),
            eps=0.3,
        ),
        np.array([0.3, 0.4]),
        np.array([[0.0, 0.0], [0.9, 0.9]]),
    ),
]


@pytest.mark.parametrize("formulation", ["exact", "naive", "reach-linear"])
@pytest.mark.parametrize(("name", "make", "x", "refs"), MILP_CASES, ids=[c[0] for c in MILP_CASES])
def test_the_milp_master_and_the_cells_find_the_same_optimum(
    formulation: str, name: str, make: Any, x: np.ndarray, refs: np.ndarray
) -> None:
    prob = make()
    cells = MPC(prob, formulation, "highs").solve(x, refs)
    milp = MPC(prob, formulation, "highs", method="milp").solve(x, refs)
    assert cells.status is milp.status
    if cells.status is StepStatus.OPTIMAL:
        assert milp.cost == pytest.approx(cells.cost, abs=1e-7)
        assert milp.lower_bound is not None and milp.lower_bound <= cells.cost + 1e-7
        assert cells.lower_bound is not None and cells.lower_bound <= milp.cost + 1e-7
        assert milp.info["method"] == "milp" and milp.info["state_error"] <= 1e-6
        if formulation == "exact":
            assert milp.info["adversary"].certified


def test_exact_on_a_polytope_matches_reach_on_a_linear_model() -> None:
    # p + v <= 2.05 cuts the box: for the linear model CROWN is exact, so reach's answer
    # (u = -0.9, from test_mpc) is exact's as well.
    base = near_bound_problem()
    H = np.vstack([np.eye(2), -np.eye(2), [[1.0, 1.0]]])
    prob = RobustTracking(base.dyn, Q=base.Q, R=base.R, X=HPolytope(H, [1, 2, 1, 2, 2.05]), U=base.U, eps=0.5)
    step = MPC(prob, "exact", "highs").solve(X_NEAR, REFS_NEAR)
    assert step.status is StepStatus.OPTIMAL
    np.testing.assert_allclose(step.u, [-0.9], atol=1e-6)
    assert step.info["adversary"].certified


@pytest.mark.parametrize("seed", [0, 1])
def test_cell_lower_bounds_are_below_every_feasible_cost_in_the_cell(seed: int) -> None:
    # Soundness of both cell bounds by sampling: random cells of a random net, N = 2.
    dyn = random_nndm(seed, hidden=(8, 8), scale=2.0)
    N = 2
    rows = (StateRows(np.vstack([np.eye(2), -np.eye(2)]), np.full(4, 1.0), 1),)
    rng = np.random.default_rng(seed)
    problem = CellProblem(
        dyn,
        np.array([0.2, -0.1]),
        rng.uniform(-1, 1, (N + 1, 2)),
        np.eye(2),
        np.eye(2),
        np.array([[0.05]]),
        np.full((N, 1), -2.0),
        np.full((N, 1), 2.0),
        nominal_rows=rows,
    )
    search = CellSearch(problem, CellOptions())
    for _ in range(6):
        c = rng.uniform(-1.5, 1.5, (N, 1))
        r = rng.uniform(0.05, 0.5, (N, 1))
        lo, hi = np.maximum(c - r, -2.0), np.minimum(c + r, 2.0)
        copies = search._bounds(lo[None], hi[None], search.shifts)[0]
        sep, _, _ = search.qps.separable_lb(lo[None], hi[None], [copies[0]], np.inf)
        qp = search._relaxation_lb(_Cell(lo, hi, -np.inf, copies))
        us = rng.uniform(lo.reshape(-1), hi.reshape(-1), (500, N))
        feasible = [u for u in us if problem.violation(u) <= 0.0]
        if not feasible:
            continue
        best = min(problem.cost(u) for u in feasible)
        assert sep[0] <= best + 1e-9
        assert qp <= best + 1e-9


@pytest.mark.parametrize("bound", [0.1, 50.0])
def test_cells_leave_out_the_rows_and_scenario_copies_they_imply(bound: float) -> None:
    # A scenario copy whose rows CROWN proves on the whole cell adds no neuron to the leaf
    # enumeration; with X wide (50) every row is implied, with X tight (0.1) some are not.
    dyn = random_nndm(3, hidden=(8, 8), scale=2.0)
    N = 2
    rows = (StateRows(np.vstack([np.eye(2), -np.eye(2)]), np.full(4, bound), 2),)
    problem = CellProblem(
        dyn,
        np.array([0.2, -0.1]),
        np.ones((N + 1, 2)),
        np.eye(2),
        np.eye(2),
        np.array([[0.05]]),
        np.full((N, 1), -2.0),
        np.full((N, 1), 2.0),
        nominal_rows=rows,
        scenario_rows=rows,
    )
    search = CellSearch(problem, CellOptions(), scenarios=[np.full((N, 1), 0.3)])
    lo, hi = np.full((N, 1), -0.5), np.full((N, 1), 0.5)
    cell = _Cell(lo, hi, -np.inf, search._bounds(lo[None], hi[None], search.shifts)[0])
    keep, live = search._live_copies(cell)
    for c, cb in zip(keep, live, strict=True):
        for r in cb:
            # every row kept can be violated somewhere on the cell, by its CROWN upper bound
            box = cell.copies[c]
            upper = np.maximum(r.H, 0.0) @ box.shi[r.step - 1] + np.minimum(r.H, 0.0) @ box.slo[r.step - 1]
            assert np.all(upper > r.h)
    if bound > 10:
        assert keep == [0] and live == [[]]
    else:
        assert keep == [0, 1] and all(live)
    # the search over the same problem agrees with a dense grid of the robust constraint;
    # regression: on X = 0.1 one relaxation QP made HiGHS's QP solver cycle for minutes
    # (CellOptions' default backend), now bounded by an iteration limit and retried by Clarabel
    res = search.run()
    g = np.linspace(-2.0, 2.0, 81)
    grid = np.stack(np.meshgrid(g, g, indexing="ij"), axis=-1).reshape(-1, N)
    feasible = [u for u in grid if problem.violation(u, search.scenarios) <= 0.0]
    assert res.status is SolveStatus.OPTIMAL and res.u is not None
    assert problem.violation(res.u, search.scenarios) <= problem.feas_tol
    assert res.upper <= min(problem.cost(u) for u in feasible) + 1e-9
