"""Robust tracking MPC: the problem, the registry and the IPOPT formulations on models with known answers."""

from __future__ import annotations

import re
from typing import Any

import numpy as np
import pytest

from milpreach.bounds.reach import reach
from milpreach.control import mpc as mpc_module
from milpreach.control import step as step_module
from milpreach.control.ipopt import steps as ipopt_steps
from milpreach.control.mpc import (
    FORMULATIONS,
    MPC,
    StepContext,
    StepSolver,
    available_formulations,
    fallback_controls,
    register,
    shift_controls,
)
from milpreach.control.polish import affine_piece, kink_probe, polish_piecewise
from milpreach.control.problem import (
    RobustTracking,
    as_hpolytope,
    box_in_polytope_violation,
    reach_linear_bounds,
    reach_linear_constraints,
    state_constraint_blocks,
)
from milpreach.control.results import StepResult, StepStatus, set_area
from milpreach.control.tube.sets import linearize, tube_sets_at, tube_sets_from_linearization
from milpreach.core.errors import ShapeError, ValidationError
from milpreach.core.network import ReLUNetwork
from milpreach.core.nndm import NNDM
from milpreach.core.sets import Box, HPolytope, Zonotope

DT = 0.1


# ---------------------------------------------------------------------- handmade models
def affine_relu_pairs(M: np.ndarray, c: np.ndarray) -> ReLUNetwork:
    """f(z) = M z + c, exactly, for every z.

    z --[M; -M], [c; -c]--> relu --[I, -I], 0--> f     (relu(a) - relu(-a) = a)
    """
    n = M.shape[0]
    return ReLUNetwork([np.vstack([M, -M]), np.hstack([np.eye(n), -np.eye(n)])], [np.concatenate([c, -c]), np.zeros(n)])


def affine_all_active(M: np.ndarray, c: np.ndarray, offset: float = 50.0) -> ReLUNetwork:
    """f(z) = M z + c wherever M z + c + offset > 0 (every neuron active, so CROWN is exact).

    z --M, c + offset--> relu --I, -offset--> f
    """
    n = M.shape[0]
    return ReLUNetwork([M, np.eye(n)], [c + offset, np.full(n, -offset)])


# double integrator p' = v, v' = u: f(p, v, u) = (v, u)
DOUBLE_INTEGRATOR = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])


def double_integrator(all_active: bool = True) -> NNDM:
    build = affine_all_active if all_active else affine_relu_pairs
    return NNDM(build(DOUBLE_INTEGRATOR, np.zeros(2)), 2, DT)


def near_bound_problem(X: Box | HPolytope | None = None, eps: float = 0.5, U: Box | None = None) -> RobustTracking:
    return RobustTracking(
        double_integrator(),
        Q=np.eye(2),
        R=0.01,
        X=X if X is not None else Box([-1, -2], [1, 2]),
        U=U if U is not None else Box([-5], [5]),
        eps=eps,
    )


# x = (0, 1.9), r_1 = (0.5, 3): the unconstrained optimum is u = 5.5 (see test_near_bound_answers)
X_NEAR = np.array([0.0, 1.9])
REFS_NEAR = np.array([[0.0, 0.0], [0.5, 3.0]])


def random_nndm(rng: np.random.Generator, nx: int, nu: int, hidden: list[int]) -> NNDM:
    widths = [nx + nu, *hidden, nx]
    Ws = [rng.normal(size=(widths[i + 1], widths[i])) / np.sqrt(widths[i]) for i in range(len(widths) - 1)]
    bs = [0.3 * rng.normal(size=widths[i + 1]) for i in range(len(widths) - 1)]
    return NNDM(ReLUNetwork(Ws, bs), nx, DT)


def lqr_least_squares(
    prob: RobustTracking, M: np.ndarray, c: np.ndarray, x: np.ndarray, refs: np.ndarray
) -> np.ndarray:
    """The minimizer of the Problem 3 cost for the affine model x+ = A x + B u + d (no constraints)."""
    nx, nu, N = prob.state_dim, prob.control_dim, prob.horizon
    A = np.eye(nx) + DT * M[:, :nx]
    B = DT * M[:, nx:]
    d = DT * c
    # x_i = F_i + G_i u with u the stacked controls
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


# ====================================================================== the problem
def good_problem_args() -> dict[str, Any]:
    return {"dyn": double_integrator(), "Q": np.eye(2), "R": 0.01, "X": Box([-1, -2], [1, 2]), "U": Box([-5], [5])}


def test_problem_defaults_and_helpers() -> None:
    prob = RobustTracking(**good_problem_args(), eps=0.5, horizon=2)
    assert prob.state_dim == 2 and prob.control_dim == 1 and prob.horizon == 2
    np.testing.assert_array_equal(prob.Qf, prob.Q)
    np.testing.assert_array_equal(prob.R, [[0.01]])
    np.testing.assert_array_equal(prob.eps, [0.5])
    np.testing.assert_array_equal(prob.W.lower, [-0.5])
    tight = prob.tightened_controls()
    assert tight is not None
    np.testing.assert_array_equal(tight.lower, [-4.5])
    np.testing.assert_array_equal(tight.upper, [4.5])
    assert RobustTracking(**good_problem_args(), eps=5.5).tightened_controls() is None
    assert not prob.Q.flags.writeable and not prob.eps.flags.writeable
    x, u, r = np.array([1.0, 2.0]), np.array([3.0]), np.array([0.5, 0.0])
    assert prob.stage_cost(x, u, r) == pytest.approx(0.25 + 4.0 + 0.09)
    np.testing.assert_allclose(prob.stage_cost(np.stack([x, x]), np.stack([u, u]), r), [4.34, 4.34])
    xs = np.array([[1.0, 2.0], [0.0, 1.0], [1.0, 1.0]])
    us = np.array([[1.0], [2.0]])
    refs = np.zeros((3, 2))
    assert prob.objective(xs, us, refs) == pytest.approx(5.0 + 1.0 + 2.0 + 0.01 * 5)
    P = as_hpolytope(prob.X)
    np.testing.assert_array_equal(P.h, [1, 2, 1, 2])
    assert as_hpolytope(P) is P
    blocks = state_constraint_blocks(RobustTracking(**good_problem_args(), horizon=2, Xf=Box([-0.5, -0.5], [0.5, 0.5])))
    assert [i for _, i in blocks] == [1, 2, 2]


def test_problem_accepts_per_control_eps_and_matrix_R() -> None:
    rng = np.random.default_rng(0)
    dyn = random_nndm(rng, 3, 2, [4])
    prob = RobustTracking(
        dyn,
        Q=np.eye(3),
        R=0.01 * np.eye(2),
        X=Box.linf(np.zeros(3), 1.0),
        U=Box.linf(np.zeros(2), 5.0),
        eps=[0.1, 0.2],
        Qf=2 * np.eye(3),
    )
    np.testing.assert_array_equal(prob.eps, [0.1, 0.2])
    np.testing.assert_array_equal(prob.Qf, 2 * np.eye(3))


BAD_PROBLEMS = [
    ({"dyn": "pendulum"}, TypeError, "`dyn` must be an NNDM; got str."),
    ({"Q": np.eye(3)}, ShapeError, "`Q` has shape (3, 3); expected (2, 2) to match the NNDM's 2 states."),
    ({"Q": [[1.0, 1.0], [0.0, 1.0]]}, ValidationError, "`Q` must be symmetric; Q[0, 1] = 1.0 but Q[1, 0] = 0.0."),
    ({"Q": -np.eye(2)}, ValidationError, "`Q` must be positive semidefinite; its smallest eigenvalue is -1."),
    ({"Q": [[np.nan, 0.0], [0.0, 1.0]]}, ValidationError, "`Q` must be finite; `Q[0, 0]` is nan."),
    ({"Q": 1.0}, ShapeError, "`Q` is a scalar; expected a (2, 2) matrix for the 2 states"),
    ({"R": np.eye(2)}, ShapeError, "`R` has shape (2, 2); expected (1, 1) to match the NNDM's 1 controls."),
    ({"R": -1.0}, ValidationError, "`R` must be positive semidefinite; its smallest eigenvalue is -1."),
    ({"Qf": np.eye(1)}, ShapeError, "`Qf` has shape (1, 1); expected (2, 2) to match the NNDM's 2 states."),
    ({"X": None}, ValidationError, "`X` is required: pass the state constraint set as a Box or an HPolytope."),
    ({"X": [[-1, 1]]}, TypeError, "`X` must be a Box or an HPolytope; got list."),
    ({"X": Box([-1], [1])}, ShapeError, "`X` has dimension 1; expected 2 to match the NNDM's 2 states."),
    (
        {"X": Box([[-1, -1], [-2, -2]], [[1, 1], [2, 2]])},
        ShapeError,
        "`X` must be a single Box; got a batch of 2 boxes.",
    ),
    (
        {"X": Box([0, -1], [1, 1])},
        ValidationError,
        "`X` must contain the origin in its interior; coordinate 0 spans [0.0, 1.0].",
    ),
    (
        {"X": HPolytope([[1, 0], [-1, 0], [0, 1]], [1, 0, 1])},
        ValidationError,
        "`X` must contain the origin in its interior; row 1 of `H x <= h` has h[1] = 0.0 <= 0.",
    ),
    ({"U": None}, ValidationError, "`U` is required: pass the control constraint set as a Box."),
    ({"U": HPolytope([[1.0]], [1.0])}, TypeError, "`U` must be a Box; got HPolytope."),
    ({"U": Box([-1, -1], [1, 1])}, ShapeError, "`U` has dimension 2; expected 1 to match the NNDM's 1 controls."),
    (
        {"U": Box([-1], [0])},
        ValidationError,
        "`U` must contain the origin in its interior; coordinate 0 spans [-1.0, 0.0].",
    ),
    ({"eps": -0.1}, ValidationError, "`eps` must be a finite number >= 0; got -0.1."),
    ({"eps": np.inf}, ValidationError, "`eps` must be a finite number >= 0; got inf."),
    ({"eps": [0.1, 0.2]}, ShapeError, "`eps` has shape (2,); expected a scalar or (1,), one radius per control."),
    ({"horizon": 0}, ValidationError, "`horizon` must be an integer >= 1; got 0."),
    ({"horizon": 1.5}, ValidationError, "`horizon` must be an integer >= 1; got 1.5."),
    ({"Xf": Box([-1], [1])}, ShapeError, "`Xf` has dimension 1; expected 2 to match the NNDM's 2 states."),
]


@pytest.mark.parametrize(("change", "error", "message"), BAD_PROBLEMS)
def test_problem_rejects_bad_input(change: dict[str, Any], error: type[Exception], message: str) -> None:
    args = {**good_problem_args(), **change}
    with pytest.raises(error, match=re.escape(message)):
        RobustTracking(**args)


def test_scalar_R_needs_one_control() -> None:
    rng = np.random.default_rng(0)
    dyn = random_nndm(rng, 2, 2, [3])
    with pytest.raises(
        ShapeError,
        match=re.escape(
            "`R` is a scalar; expected a (2, 2) matrix for the 2 controls "
            "(a scalar is accepted only when there is one control)."
        ),
    ):
        RobustTracking(dyn, Q=np.eye(2), R=0.01, X=Box.linf(np.zeros(2), 1.0), U=Box.linf(np.zeros(2), 1.0))


def test_step_inputs_are_validated() -> None:
    ctl = MPC(near_bound_problem(), "naive")
    with pytest.raises(
        ShapeError,
        match=re.escape("`refs` has shape (2,); expected (2, 2): the reference states r_k..r_(k+N) for horizon N = 1."),
    ):
        ctl.solve(X_NEAR, [0.5, 3.0])
    with pytest.raises(ValidationError, match=re.escape("`refs` must be finite; `refs[1, 0]` is nan.")):
        ctl.solve(X_NEAR, [[0.0, 0.0], [np.nan, 0.0]])
    with pytest.raises(ShapeError, match=re.escape("`x` has length 3; expected 2.")):
        ctl.solve([0.0, 1.0, 2.0], REFS_NEAR)


# ====================================================================== registry
def test_unknown_pair_lists_the_allowed_pairs() -> None:
    prob = near_bound_problem()
    with pytest.raises(ValidationError) as info:
        MPC(prob, "bogus", "ipopt")
    msg = str(info.value)
    assert msg.startswith(
        "no implementation of formulation='bogus' with solver='ipopt'; the allowed (formulation, solver) pairs are: "
    )
    for pair in [("naive", "ipopt"), ("reach", "ipopt"), ("reach-linear", "ipopt"), ("tube", "ipopt")]:
        assert f"{pair!r}" in msg
        assert pair in available_formulations()
    msg = "no implementation of formulation='reach' with solver='cplex';"
    with pytest.raises(ValidationError, match=re.escape(msg)):
        MPC(prob, "reach", "cplex")
    with pytest.raises(TypeError, match=re.escape("`prob` must be a RobustTracking; got dict.")):
        MPC({}, "reach")  # type: ignore[arg-type]


def test_options_are_validated() -> None:
    prob = near_bound_problem()
    with pytest.raises(
        TypeError,
        match=re.escape(
            "the ('reach', 'ipopt') formulation got unexpected option(s) foo; its options are "
            "check_tol, hessian, ipopt, max_iter, method, polish, warm_start."
        ),
    ):
        MPC(prob, "reach", "ipopt", foo=1)
    msg = "`hessian` must be one of 'limited-memory', 'exact', 'objective'; got 'bfgs'."
    with pytest.raises(ValidationError, match=re.escape(msg)):
        MPC(prob, "naive", hessian="bfgs")
    with pytest.raises(ValidationError, match=re.escape("`polish` must be True or False; got 'yes'.")):
        MPC(prob, "naive", polish="yes")
    with pytest.raises(ValidationError, match=re.escape("`max_iter` must be an integer >= 1; got 0.")):
        MPC(prob, "naive", max_iter=0)
    with pytest.raises(ValidationError, match=re.escape("`warm_start` must be True or False; got 1.")):
        MPC(prob, "naive", warm_start=1)
    with pytest.raises(ValidationError, match=re.escape("No such IPOPT option: foo_bar")):
        MPC(prob, "naive", ipopt={"foo_bar": 1})
    with pytest.raises(TypeError, match=re.escape("`ipopt` must be a dict of IPOPT options; got list.")):
        MPC(prob, "naive", ipopt=["tol"])
    with pytest.raises(ValidationError, match=re.escape("`mrpi_epsilon` must be a finite number > 0; got 0.")):
        MPC(prob, "tube", mrpi_epsilon=0)


def test_register_adds_a_pair_and_refuses_conflicts() -> None:
    class HoldStep(StepSolver):
        """Applies the zero control: enough to show a new pair plugs into MPC."""

        def solve(self, x: np.ndarray, refs: np.ndarray, context: StepContext) -> StepResult:
            u = np.zeros((self.prob.horizon, self.prob.control_dim))
            xs = self.prob.dyn.rollout(x, u)
            return StepResult(
                u[0],
                u,
                xs,
                self.prob.objective(xs, u, refs),
                StepStatus.FEASIBLE,
                (),
                0.0,
                0.0,
                self.formulation,
                self.solver,
            )

    try:
        register("hold-test", "none")(HoldStep)
        ctl = MPC(near_bound_problem(), "hold-test", "none")
        step = ctl.solve(X_NEAR, REFS_NEAR)
        assert (step.formulation, step.solver) == ("hold-test", "none")
        np.testing.assert_array_equal(step.u, [0.0])
        with pytest.raises(ValidationError, match=re.escape("('reach', 'ipopt') is already registered to ReachIpopt")):
            register("reach", "ipopt")(HoldStep)
    finally:
        FORMULATIONS.pop(("hold-test", "none"), None)
    with pytest.raises(TypeError, match=re.escape("@register('x', 'y') expects a StepSolver subclass")):
        register("x", "y")(dict)  # type: ignore[arg-type]


def test_missing_plugin_module_is_skipped_but_broken_ones_raise(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(mpc_module, "_PLUGIN_MODULES", ("milpreach.control.no_such_plugin",))
    monkeypatch.setattr(mpc_module, "_loaded_plugins", set())
    assert ("reach", "ipopt") in available_formulations()
    monkeypatch.setattr(mpc_module, "_PLUGIN_MODULES", ("milpreach.control.no_such_plugin_either_xyz.sub",))
    monkeypatch.setattr(mpc_module, "_loaded_plugins", set())
    with pytest.raises(ModuleNotFoundError):
        available_formulations()


# ====================================================================== known answers
@pytest.mark.parametrize("formulation", ["reach", "reach-linear", "naive"])
@pytest.mark.parametrize("horizon", [1, 3])
def test_unconstrained_step_is_the_least_squares_answer(formulation: str, horizon: int) -> None:
    # An affine model with X and U far away: every formulation is the LQR/least-squares problem.
    rng = np.random.default_rng(horizon)
    M = np.array([[0.0, 1.0, 0.0], [-0.5, -0.2, 1.0]])
    c = np.array([0.1, -0.2])
    dyn = NNDM(affine_relu_pairs(M, c), 2, DT)
    prob = RobustTracking(
        dyn,
        Q=np.diag([1.0, 0.5]),
        R=0.05,
        Qf=np.diag([2.0, 1.0]),
        X=Box.linf(np.zeros(2), 1e3),
        U=Box([-1e3], [1e3]),
        eps=0.01,
        horizon=horizon,
    )
    x = rng.normal(size=2)
    refs = rng.normal(size=(horizon + 1, 2))
    step = MPC(prob, formulation).solve(x, refs)
    expected = lqr_least_squares(prob, M, c, x, refs)
    assert step.status is StepStatus.LOCAL
    np.testing.assert_allclose(step.u_nominal, expected, atol=1e-5)
    np.testing.assert_allclose(step.u, expected[0], atol=1e-5)
    np.testing.assert_allclose(step.x_nominal, dyn.rollout(x, step.u_nominal))
    assert step.cost == pytest.approx(prob.objective(step.x_nominal, step.u_nominal, refs))
    assert step.lower_bound is None and step.upper_bound is None and step.fallback is None


def test_near_bound_answers() -> None:
    # x = (0, 1.9), v+ = v + 0.1 u, r_1 = (0.5, 3), R = 0.01: the cost alone wants u = 5.5.
    # naive: v+ <= 2 gives u <= 1. reach: v+ + 0.1 eps <= 2 gives u <= 0.5 (eps = 0.5).
    prob = near_bound_problem()
    reach_step = MPC(prob, "reach").solve(X_NEAR, REFS_NEAR)
    naive_step = MPC(prob, "naive").solve(X_NEAR, REFS_NEAR)
    linear_step = MPC(prob, "reach-linear").solve(X_NEAR, REFS_NEAR)
    np.testing.assert_allclose(reach_step.u, [0.5], atol=1e-6)
    np.testing.assert_allclose(linear_step.u, [0.5], atol=1e-6)
    np.testing.assert_allclose(naive_step.u, [1.0], atol=1e-6)
    (R1,) = reach_step.sets
    np.testing.assert_allclose(R1.upper, [0.19, 2.0], atol=1e-6)  # the constraint is active
    np.testing.assert_allclose(R1.lower, [0.19, 1.9], atol=1e-6)
    assert reach_step.info["verified"] and reach_step.info["violation"] <= 1e-7
    assert reach_step.info["casadi_numpy_gap"] <= 1e-9 and reach_step.info["casadi_matches_numpy"]
    assert naive_step.sets == ()
    # the HPolytope of the same box gives the same answer; a cut p + v <= 2.05 moves it to u = -0.9
    as_polytope = MPC(near_bound_problem(as_hpolytope(prob.X)), "reach").solve(X_NEAR, REFS_NEAR)
    np.testing.assert_allclose(as_polytope.u, [0.5], atol=1e-6)
    H = np.vstack([np.eye(2), -np.eye(2), [[1.0, 1.0]]])
    cut = near_bound_problem(HPolytope(H, [1, 2, 1, 2, 2.05]))
    step = MPC(cut, "reach").solve(X_NEAR, REFS_NEAR)
    np.testing.assert_allclose(step.u, [-0.9], atol=1e-6)
    (R1,) = step.sets
    assert box_in_polytope_violation(cut.state_polytope(), R1.lower, R1.upper).max() <= 1e-7


def test_reach_solution_is_rechecked_by_numpy_on_a_nonlinear_model() -> None:
    rng = np.random.default_rng(4)
    dyn = random_nndm(rng, 2, 1, [16, 16])
    X = Box([-1.0, -1.0], [1.0, 1.0])
    prob = RobustTracking(
        dyn, Q=np.eye(2), R=0.01, X=X, U=Box([-3], [3]), eps=0.2, horizon=3, Xf=Box([-0.9, -0.9], [0.9, 0.9])
    )
    x = np.array([0.3, -0.2])
    refs = np.tile([1.5, 1.5], (4, 1))  # outside X: the constraints bind
    step = MPC(prob, "reach").solve(x, refs)
    assert step.status in (StepStatus.LOCAL, StepStatus.FEASIBLE)
    assert step.info["verified"] and step.info["casadi_numpy_gap"] <= 1e-9
    boxes = reach(dyn, x, step.u_nominal, prob.eps, method="recursion").boxes
    for got, want in zip(step.sets, boxes, strict=True):
        np.testing.assert_allclose(got.lower, want.lower, atol=1e-12)
        assert X.contains_box(got, tol=1e-7)
    assert Box([-0.9, -0.9], [0.9, 0.9]).contains_box(step.sets[-1], tol=1e-7)
    tight = prob.tightened_controls()
    assert tight is not None
    assert np.all(step.u_nominal >= tight.lower - 1e-9) and np.all(step.u_nominal <= tight.upper + 1e-9)
    # soundness at the solution: sampled perturbed trajectories stay in the boxes, hence in X
    ws = rng.uniform(-0.2, 0.2, size=(500, 3, 1))
    traj = dyn.rollout(x, np.broadcast_to(step.u_nominal, ws.shape), ws)
    assert np.all(np.abs(traj[:, 1:]) <= 1.0 + 1e-9)


@pytest.mark.parametrize("hessian", ["objective", "limited-memory", "exact"])
def test_every_hessian_gives_the_same_answer(hessian: str) -> None:
    prob = near_bound_problem()
    step = MPC(prob, "reach", hessian=hessian).solve(X_NEAR, REFS_NEAR)
    np.testing.assert_allclose(step.u, [0.5], atol=1e-6)
    rng = np.random.default_rng(4)
    dyn = random_nndm(rng, 2, 1, [16, 16])
    prob = RobustTracking(
        dyn, Q=np.eye(2), R=0.01, X=Box([-1.0, -1.0], [1.0, 1.0]), U=Box([-3], [3]), eps=0.2, horizon=2
    )
    refs = np.tile([0.4, -0.3], (3, 1))
    steps = [MPC(prob, "reach", hessian=h).solve([0.3, -0.2], refs) for h in (hessian, "limited-memory")]
    assert all(st.status is StepStatus.LOCAL for st in steps)
    np.testing.assert_allclose(steps[0].u_nominal, steps[1].u_nominal, atol=1e-6)


# ====================================================================== kinks: the polish
def kink_problem() -> RobustTracking:
    """x+ = x + dt |u - 1|: from x = 1 toward r = 0 the best control is u = 1, at the ReLU kink."""
    net = ReLUNetwork(
        [np.array([[0.0, 1.0], [0.0, -1.0]]), np.array([[1.0, 1.0]])], [np.array([-1.0, 1.0]), np.zeros(1)]
    )
    return RobustTracking(NNDM(net, 1, DT), Q=np.eye(1), R=0.01, X=Box([-10], [10]), U=Box([-5], [5]), eps=0.01)


KINK_X, KINK_REFS = np.array([1.0]), np.array([[1.0], [0.0]])


@pytest.mark.parametrize("formulation", ["naive", "reach", "reach-linear"])
def test_polish_finishes_a_step_stuck_at_a_kink(formulation: str) -> None:
    # J(u) = (1 + dt|u - 1|)^2 + 0.01 u^2 + const: the gradient jumps at u = 1, where IPOPT
    # oscillates (measured: 100 iterations); the region QPs land on the kink exactly
    prob = kink_problem()
    step = MPC(prob, formulation).solve(KINK_X, KINK_REFS)
    np.testing.assert_allclose(step.u, [1.0], atol=1e-9)
    assert step.status is StepStatus.LOCAL and step.info["verified"]
    assert step.cost == pytest.approx(prob.objective([[1.0], [1.0]], [[1.0]], KINK_REFS), rel=1e-12)
    if step.info["return_status"] != "Solve_Succeeded":
        assert step.info["polish"]["taken"]
        assert step.info["polish"]["objective_after"] <= step.info["polish"]["objective_before"]


def test_polish_piecewise_walks_to_the_kink_and_stops() -> None:
    prob = kink_problem()
    u, obj, pieces, stationary = polish_piecewise(prob, KINK_X, KINK_REFS, np.array([[0.3]]), prob.U)
    np.testing.assert_allclose(u, [[1.0]], atol=1e-12)
    assert stationary and pieces == 2  # the piece u <= 1 ends on the kink; the piece u >= 1 pushes back
    assert obj == pytest.approx(prob.objective(prob.dyn.rollout(KINK_X, u), u, KINK_REFS), rel=1e-15)
    # from the kink itself nothing improves
    again = polish_piecewise(prob, KINK_X, KINK_REFS, u, prob.U)
    np.testing.assert_allclose(again[0], u, atol=1e-12)
    # a box that keeps u off the kink: its bound binds instead
    box = Box([-5.0], [0.7])
    u_box, _, _, stationary = polish_piecewise(prob, KINK_X, KINK_REFS, np.array([[0.0]]), box)
    np.testing.assert_allclose(u_box, [[0.7]], atol=1e-12)
    assert stationary


def test_polish_on_a_network_without_hidden_layers() -> None:
    # one region, no faces: the polish is the QP itself, and finishes a 1-iteration IPOPT step
    net = ReLUNetwork([DOUBLE_INTEGRATOR], [np.zeros(2)])
    prob = RobustTracking(
        NNDM(net, 2, DT), Q=np.eye(2), R=0.01, X=Box([-1, -2], [1, 2]), U=Box([-5], [5]), eps=0.1, horizon=2
    )
    refs = np.array([[0.0, 0.0], [0.5, 3.0], [0.5, 3.0]])
    assert affine_piece(prob, X_NEAR, np.zeros((2, 1))).A.shape == (0, 2)
    for formulation in ("naive", "tube", "reach-linear"):  # their constraints are affine on a region
        short = MPC(prob, formulation, max_iter=1).solve(X_NEAR, refs)
        full = MPC(prob, formulation).solve(X_NEAR, refs)
        assert short.info["return_status"] == "Maximum_Iterations_Exceeded" and short.info["polish"]["taken"]
        assert short.status is StepStatus.LOCAL
        np.testing.assert_allclose(short.u_nominal, full.u_nominal, atol=1e-7)
    # reach's CROWN boxes are not in the QP: here they bind, the QP's point breaks them and
    # the re-check turns it down, leaving IPOPT's unfinished (but verified) point
    short = MPC(prob, "reach", max_iter=1).solve(X_NEAR, refs)
    assert not short.info["polish"]["taken"] and short.info["polish"]["rejected_violation"] > 0.1
    assert short.status is StepStatus.FEASIBLE and short.info["verified"]


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_affine_piece_is_the_rollout_on_its_region(seed: int) -> None:
    rng = np.random.default_rng(seed)
    dyn = random_nndm(rng, 2, 2, [8, 8])
    prob = RobustTracking(
        dyn, Q=np.eye(2), R=0.1 * np.eye(2), X=Box([-5, -5], [5, 5]), U=Box([-3, -3], [3, 3]), eps=0.1, horizon=3
    )
    x, u = rng.normal(size=2), rng.normal(size=(3, 2))
    piece = affine_piece(prob, x, u)
    assert piece.A.shape == (3 * 16, 6) and piece.active.shape == (48,)
    flat = u.reshape(-1)
    np.testing.assert_allclose(np.einsum("ijk,k->ij", piece.F, flat) + piece.f, dyn.rollout(x, u), atol=1e-12)
    assert np.all(piece.A @ flat <= piece.b + 1e-12)
    # nearby controls in the same region: still exact; leaving the region breaks a row
    inside = 0
    for _ in range(200):
        v = flat + rng.normal(scale=0.05, size=6)
        if np.all(piece.A @ v <= piece.b):
            inside += 1
            want = dyn.rollout(x, v.reshape(3, 2))
            np.testing.assert_allclose(np.einsum("ijk,k->ij", piece.F, v) + piece.f, want, atol=1e-12)
        else:
            assert not np.array_equal(affine_piece(prob, x, v.reshape(3, 2)).active, piece.active)
    assert 0 < inside < 200
    # a forced pattern: neuron 0 flipped, its row now fails at u (u is not on that kink)
    flipped = piece.active.copy()
    flipped[0] = not flipped[0]
    forced = affine_piece(prob, x, u, flipped)
    np.testing.assert_array_equal(forced.active, flipped)
    assert forced.A[0] @ flat > forced.b[0]


# ====================================================================== reach-linear
def test_reach_linear_constraints_are_sound_and_consistent() -> None:
    rng = np.random.default_rng(8)
    dyn = random_nndm(rng, 2, 1, [8, 8])
    prob = RobustTracking(
        dyn,
        Q=np.eye(2),
        R=0.01,
        X=Box([-1.5, -1.5], [1.5, 1.5]),
        U=Box([-2], [2]),
        eps=0.3,
        horizon=3,
        Xf=HPolytope([[1.0, 1.0]], [2.0]),
    )
    x = np.array([0.2, 0.1])
    lin = reach_linear_bounds(prob, x)
    G, g = reach_linear_constraints(prob, x)
    assert G.shape == (4 * 3 + 1, 3) and g.shape == (13,)
    tight = prob.tightened_controls()
    assert tight is not None
    for _ in range(10):
        u = rng.uniform(tight.lower, tight.upper, size=(3, 1))
        lo, hi = lin.boxes(u)
        ws = rng.uniform(-0.3, 0.3, size=(300, 3, 1))
        traj = dyn.rollout(x, np.broadcast_to(u, ws.shape), ws)[:, 1:]
        assert np.all(traj >= lo - 1e-9) and np.all(traj <= hi + 1e-9)
        # G u <= g row by row is the box-in-polytope test of each R_i
        rows = [box_in_polytope_violation(P, lo[i - 1], hi[i - 1]) for P, i in state_constraint_blocks(prob)]
        np.testing.assert_allclose(G @ u.reshape(-1) - g, np.concatenate(rows), atol=1e-12)


def test_reach_linear_equals_reach_when_every_neuron_is_stable() -> None:
    prob = near_bound_problem()
    lin = reach_linear_bounds(prob, X_NEAR)
    u = np.array([[0.3]])
    lo, hi = lin.boxes(u)
    (R1,) = reach(prob.dyn, X_NEAR, u, prob.eps).boxes
    np.testing.assert_allclose(lo[0], R1.lower, atol=1e-12)
    np.testing.assert_allclose(hi[0], R1.upper, atol=1e-12)
    with pytest.raises(TypeError, match=re.escape("`prob` must be a RobustTracking; got NNDM.")):
        reach_linear_bounds(prob.dyn, X_NEAR)  # type: ignore[arg-type]


# ====================================================================== tube
def test_tube_pieces_on_the_linear_model() -> None:
    prob = near_bound_problem(eps=0.2)
    A, B = linearize(prob, X_NEAR, [0.3])
    np.testing.assert_allclose(A, np.eye(2) + DT * DOUBLE_INTEGRATOR[:, :2])
    np.testing.assert_allclose(B, DT * DOUBLE_INTEGRATOR[:, 2:])
    tube = tube_sets_at(prob, X_NEAR, [0.3])
    Acl = A + B @ tube.K
    assert np.abs(np.linalg.eigvals(Acl)).max() < 1.0
    # Z is robust positively invariant: (A + B K) Z ⊕ B W ⊆ Z, checked by support functions
    Z = tube.Z
    D = np.random.default_rng(0).normal(size=(64, 2))
    image = Z.linear_map(Acl).minkowski_sum(Zonotope.from_box(prob.W).linear_map(B))
    assert np.all(image.support(D) <= Z.support(D) + 1e-9)
    # the tightened sets are the Pontryagin differences, by support functions
    ((P, _),) = state_constraint_blocks(prob)
    np.testing.assert_allclose(tube.state_shrink[0], Z.support(P.H))
    KZ = Z.linear_map(tube.K).interval_hull()
    assert tube.controls is not None
    np.testing.assert_allclose(tube.controls.upper, prob.U.upper - KZ.upper - prob.eps)
    np.testing.assert_allclose(tube.controls.lower, prob.U.lower - KZ.lower + prob.eps)
    assert tube.set_time > 0 and tube.info["mrpi_terms"] >= 1


def test_tube_step_solves_problem_2() -> None:
    prob = near_bound_problem(eps=0.2)
    ctl = MPC(prob, "tube")
    step = ctl.solve(X_NEAR, REFS_NEAR)
    tube = tube_sets_at(prob, X_NEAR, [0.0])  # the first step linearizes at u_{-1} = 0
    # v+ = 1.9 + 0.1 u <= 2 - h_Z(e_v), u in U ⊖ K Z ⊖ W, and the cost pushes u up: u* is the smallest bound
    assert tube.controls is not None
    expected = min((2.0 - tube.state_shrink[0][1] - 1.9) / DT, tube.controls.upper[0], 5.5)
    assert step.status is StepStatus.LOCAL
    np.testing.assert_allclose(step.u, [expected], atol=1e-6)
    (Z,) = step.sets
    assert isinstance(Z, Zonotope)
    np.testing.assert_allclose(Z.generators, tube.Z.generators)
    assert step.set_area == pytest.approx(Z.volume())
    np.testing.assert_allclose(step.info["K"], tube.K)
    # the second step linearizes at the control just applied
    x1 = prob.dyn.step(X_NEAR, step.u)
    step2 = ctl.solve(x1, REFS_NEAR)
    assert step2.status in (StepStatus.LOCAL, StepStatus.FEASIBLE)


def test_tube_set_cache_gives_the_same_steps() -> None:
    # the double integrator is linear: every step has the same (A, B), so every step after
    # the first reuses the sets, and the steps are those computed afresh, bit for bit
    prob = near_bound_problem(eps=0.2)
    cached, fresh = MPC(prob, "tube"), MPC(prob, "tube", set_cache=0)
    x = X_NEAR.copy()
    for k in range(4):
        a, b = cached.solve(x, REFS_NEAR), fresh.solve(x, REFS_NEAR)
        assert a.info["sets_cached"] is (k > 0) and b.info["sets_cached"] is False
        np.testing.assert_array_equal(a.u, b.u)
        np.testing.assert_array_equal(a.info["K"], b.info["K"])
        np.testing.assert_array_equal(a.sets[0].generators, b.sets[0].generators)
        x = prob.dyn.step(x, a.u, [0.1])
    with pytest.raises(ValidationError, match=re.escape("`set_cache` must be an integer >= 0; got -1.")):
        MPC(prob, "tube", set_cache=-1)
    msg = "`A` and `B` have shapes (2, 2) and (2, 2); expected (2, 2) and (2, 1)."
    with pytest.raises(ShapeError, match=re.escape(msg)):
        tube_sets_from_linearization(prob, np.eye(2), np.eye(2))


def test_tube_set_cache_tells_linearizations_apart() -> None:
    # a nonlinear model: the cache must hit exactly when (A, B) repeats bytewise
    rng = np.random.default_rng(2)
    prob = RobustTracking(
        random_nndm(rng, 2, 1, [8]), Q=np.eye(2), R=0.1, X=Box([-3, -3], [3, 3]), U=Box([-2], [2]), eps=0.05
    )
    ctl = MPC(prob, "tube")
    x, seen, hits = np.array([0.2, -0.1]), set(), []
    refs = np.array([[0.0, 0.0], [0.5, 0.5]])
    for _ in range(8):
        u_prev = ctl._u_prev.copy()
        A, B = linearize(prob, x, u_prev)
        step = ctl.solve(x, refs)
        key = A.tobytes() + B.tobytes()
        if "K" in step.info:  # the step had sets (no fallback): cached iff seen, equal to fresh ones
            assert step.info["sets_cached"] is (key in seen)
            hits.append(step.info["sets_cached"])
            fresh = tube_sets_at(prob, x, u_prev)
            np.testing.assert_array_equal(step.info["K"], fresh.K)
            np.testing.assert_array_equal(step.sets[0].generators, fresh.Z.generators)
        seen.add(key)
        x = prob.dyn.step(x, step.u)
    assert 0 < sum(hits) < len(hits)  # both kinds of step were seen


def test_tube_with_singular_R_falls_back() -> None:
    args = good_problem_args()
    args["R"] = 0.0  # PSD is a valid problem, but LQR needs R > 0
    prob = RobustTracking(**args, eps=0.2)
    step = MPC(prob, "tube").solve(X_NEAR, REFS_NEAR)
    assert step.status is StepStatus.FALLBACK and step.fallback == "zero"
    assert step.info["reason"].startswith("tube sets: `R` must be positive definite")
    np.testing.assert_array_equal(step.u, [0.0])


# ====================================================================== infeasible steps and fallbacks
def test_fallback_controls_rule() -> None:
    prob = RobustTracking(**{**good_problem_args(), "U": Box([-1], [1])}, eps=0.25, horizon=3)
    name, u = fallback_controls(prob, None)
    assert name == "zero"
    np.testing.assert_array_equal(u, np.zeros((3, 1)))
    name, u = fallback_controls(prob, np.array([[0.9], [0.5], [-2.0]]))
    assert name == "shifted"
    np.testing.assert_array_equal(u, [[0.5], [-0.75], [-0.75]])  # shifted, clipped to U ⊖ W = [-0.75, 0.75]
    np.testing.assert_array_equal(shift_controls(np.array([[1.0], [2.0]])), [[2.0], [2.0]])
    empty = RobustTracking(**{**good_problem_args(), "U": Box([-1], [1])}, eps=2.0)
    _, u = fallback_controls(empty, np.array([[3.0]]))
    np.testing.assert_array_equal(u, [[1.0]])  # U ⊖ W is empty: clipped to U


@pytest.mark.parametrize("formulation", ["reach", "reach-linear", "tube"])
def test_infeasible_step_applies_the_documented_fallback(formulation: str) -> None:
    # v = 2 on the boundary, |u| <= 1, eps = 0.6: no admissible u keeps v+ = 2 + 0.1 (u + w) <= 2
    prob = near_bound_problem(U=Box([-1], [1]), eps=0.6)
    ctl = MPC(prob, formulation)
    x = np.array([0.0, 2.0])
    first = ctl.solve(x, REFS_NEAR)
    assert first.status is StepStatus.INFEASIBLE
    assert first.fallback == "zero" and not first.ok and not first.status.solved
    np.testing.assert_array_equal(first.u, [0.0])
    assert first.info["reason"]
    assert first.info["fallback_violation"] > 0  # the fallback is reported, not claimed robust
    second = ctl.solve(x, REFS_NEAR)
    assert second.fallback == "shifted"
    np.testing.assert_array_equal(second.u, np.clip(first.u_nominal[0], -0.4, 0.4))


def test_empty_tightened_controls_is_infeasible() -> None:
    prob = near_bound_problem(U=Box([-1], [1]), eps=1.5)
    step = MPC(prob, "reach").solve(X_NEAR, REFS_NEAR)
    assert step.status is StepStatus.INFEASIBLE
    assert step.info["reason"] == "the control constraint set is empty"
    np.testing.assert_array_equal(step.u, [0.0])


def test_iteration_limit_is_not_reported_as_converged() -> None:
    prob = near_bound_problem()
    step = MPC(prob, "reach", max_iter=1, polish=False).solve(X_NEAR, REFS_NEAR)
    assert step.info["return_status"] == "Maximum_Iterations_Exceeded"
    assert step.status is (StepStatus.FEASIBLE if step.info["verified"] else StepStatus.FALLBACK)
    assert "polish" not in step.info
    # with the polish (the default) the unfinished step is finished by the region QPs
    polished = MPC(prob, "reach", max_iter=1).solve(X_NEAR, REFS_NEAR)
    assert polished.info["polish"]["pieces"] >= 1
    if polished.status is StepStatus.LOCAL:
        assert polished.info["polish"]["taken"]


# ====================================================================== warm start and state
def test_warm_start_uses_the_shifted_previous_solution() -> None:
    prob = RobustTracking(**good_problem_args(), eps=0.1, horizon=3)
    refs = np.array([[0, 0], [0.2, 0.5], [0.4, 1.0], [0.6, 1.5]])
    ctl = MPC(prob, "reach")
    first = ctl.solve([0.0, 0.0], refs)
    np.testing.assert_array_equal(first.info["initial_guess"], np.zeros((3, 1)))
    second = ctl.solve(first.x_nominal[1], refs)
    np.testing.assert_allclose(second.info["initial_guess"], shift_controls(first.u_nominal))
    ctl.reset()
    np.testing.assert_array_equal(ctl.solve([0.0, 0.0], refs).info["initial_guess"], np.zeros((3, 1)))
    cold = MPC(prob, "reach", warm_start=False)
    cold.solve([0.0, 0.0], refs)
    np.testing.assert_array_equal(cold.solve(first.x_nominal[1], refs).info["initial_guess"], np.zeros((3, 1)))
    # the warm and the cold start find the same optimum
    np.testing.assert_allclose(second.u_nominal, cold.solve(first.x_nominal[1], refs).u_nominal, atol=1e-6)


def test_ipopt_prints_nothing(capfd: pytest.CaptureFixture[str]) -> None:
    for formulation in ("reach", "reach-linear", "naive", "tube"):
        MPC(near_bound_problem(), formulation).solve(X_NEAR, REFS_NEAR)
    out, err = capfd.readouterr()
    assert out == "" and err == ""


def test_results_are_frozen_and_read_only() -> None:
    step = MPC(near_bound_problem(), "reach").solve(X_NEAR, REFS_NEAR)
    with pytest.raises(AttributeError):
        step.u = np.zeros(1)  # type: ignore[misc]
    with pytest.raises(ValueError, match="read-only"):
        step.u_nominal[0, 0] = 1.0
    assert "reach/ipopt" in repr(step) and str(StepStatus.LOCAL) == "local"
    assert set_area(Box([0, 0], [2, 3])) == 6.0
    assert set_area(Box([0], [2])) == 2.0
    with pytest.raises(TypeError, match=re.escape("`S` must be a Box or a Zonotope; got list.")):
        set_area([1, 2])  # type: ignore[arg-type]


def test_controller_pickles_for_process_pools() -> None:
    import pickle

    ctl = MPC(near_bound_problem(), "reach")
    clone = pickle.loads(pickle.dumps(ctl))
    assert (clone.formulation, clone.solver) == ("reach", "ipopt")
    np.testing.assert_allclose(clone.solve(X_NEAR, REFS_NEAR).u, ctl.solve(X_NEAR, REFS_NEAR).u, atol=1e-9)
    # after a step the controller holds CasADi FunctionBuffers (raw pointers): the copy
    # rebuilds its own and continues from the same warm start
    warm = pickle.loads(pickle.dumps(ctl))
    x = np.array([0.1, 1.5])
    ours, theirs = ctl.solve(x, REFS_NEAR), warm.solve(x, REFS_NEAR)
    np.testing.assert_array_equal(theirs.info["initial_guess"], ours.info["initial_guess"])
    np.testing.assert_allclose(theirs.u_nominal, ours.u_nominal, rtol=0, atol=1e-12)
    assert theirs.info["casadi_numpy_gap"] <= 1e-9


# ====================================================================== the NLP's plumbing
def test_rollout_helper_is_nndm_rollout_to_the_bit() -> None:
    rng = np.random.default_rng(9)
    dyn = random_nndm(rng, 3, 2, [7, 5])
    for N in (1, 4):
        x, u = rng.normal(size=3), rng.normal(size=(N, 2))
        np.testing.assert_array_equal(step_module.nominal_rollout(dyn, x, u), dyn.rollout(x, u))


def test_buffered_function_is_a_keyword_call() -> None:
    import casadi as ca

    v, p = ca.SX.sym("v", 2), ca.SX.sym("p", 2)
    nlp = {"x": v, "p": p, "f": ca.sumsqr(v - p), "g": v[0] + v[1]}
    solver = ca.nlpsol("t", "ipopt", nlp, {"print_time": False, "ipopt.print_level": 0, "ipopt.sb": "yes"})
    args = {"x0": [0.0, 0.0], "p": [2.0, 1.0], "lbx": [-5.0, -5.0], "ubx": [5.0, 5.0], "lbg": -np.inf, "ubg": 1.0}
    want = solver(**args)
    call = ipopt_steps._BufferedFunction(solver, ("x", "f", "lam_g"))
    for name, value in args.items():
        call.inputs[name][:] = value
    call()
    for name in ("x", "f", "lam_g"):
        np.testing.assert_allclose(call.outputs[name], np.asarray(want[name]).reshape(-1), rtol=0, atol=1e-12)
    np.testing.assert_allclose(call.outputs["x"], [1.0, 0.0], atol=1e-7)  # the projection onto v0 + v1 <= 1
    assert call.stats()["return_status"] == "Solve_Succeeded"
    call.inputs["lbx"][:] = 6.0  # above ubx: CasADi refuses the problem, as in a keyword call
    with pytest.raises(RuntimeError, match="LBX"):
        call()
    empty = ca.Function("s", [v], [ca.SX(2, 1)])  # an output without structural nonzeros
    with pytest.raises(ValueError, match=re.escape("output 'o0' of s is sparse; a buffer reads dense outputs only.")):
        ipopt_steps._BufferedFunction(empty, ("o0",))


def test_reach_nlp_on_an_sx_graph_takes_the_same_steps() -> None:
    # reach's NLP is an MX graph (matrix operations, for speed); the scalar SX graph of the
    # same formulas must give the same closed loop
    class ReachSX(ipopt_steps.ReachIpopt):
        symbolic = "SX"

    rng = np.random.default_rng(4)
    dyn = random_nndm(rng, 2, 1, [16, 16])
    prob = RobustTracking(
        dyn,
        Q=np.eye(2),
        R=0.01,
        X=Box([-1.0, -1.0], [1.0, 1.0]),
        U=Box([-3], [3]),
        eps=0.2,
        horizon=3,
        Xf=Box([-0.9, -0.9], [0.9, 0.9]),
    )
    refs = np.tile([1.5, 1.5], (4, 1))  # outside X: the constraints bind
    solvers = [ipopt_steps.ReachIpopt(prob, method="ipopt"), ReachSX(prob, method="ipopt")]
    assert [s._nlp.get_function("nlp_g").class_name() for s in solvers] == ["MXFunction", "SXFunction"]
    previous: list[Any] = [None, None]
    x = np.array([0.3, -0.2])
    for k in range(4):
        steps = []
        for j, solver in enumerate(solvers):
            guess = None if previous[j] is None else shift_controls(previous[j])
            steps.append(solver.solve(x, refs, StepContext(k, previous[j], guess, np.zeros(1))))
            previous[j] = steps[-1].u_nominal
        mx, sx = steps
        assert mx.status is sx.status and mx.info["verified"] and sx.info["verified"]
        np.testing.assert_allclose(mx.u_nominal, sx.u_nominal, rtol=0, atol=1e-9)
        assert mx.info["casadi_numpy_gap"] <= 1e-9 and sx.info["casadi_numpy_gap"] <= 1e-9
        x = dyn.step(x, mx.u, rng.uniform(-0.2, 0.2, 1))


# ====================================================================== the shipped pendulum
def test_pendulum_reach_step_is_verified_and_tighter_than_the_tube() -> None:
    systems = pytest.importorskip("milpreach.systems")
    pend = systems.pendulum()
    prob = RobustTracking(pend.dyn, Q=pend.Q, R=pend.R, X=pend.X, U=pend.U, eps=0.1)
    x = np.array([0.5, 0.0])
    refs = pend.reference(0, x, horizon=1)
    reach_step = MPC(prob, "reach").solve(x, refs)
    tube_step = MPC(prob, "tube").solve(x, refs)
    assert reach_step.status is StepStatus.LOCAL and reach_step.info["casadi_numpy_gap"] <= 1e-9
    assert tube_step.status is StepStatus.LOCAL
    # the paper's Fig. 3: the reachable box is far smaller than the tube cross-section
    assert reach_step.set_area < tube_step.set_area


def test_dubins_car_steps_are_verified() -> None:
    systems = pytest.importorskip("milpreach.systems")
    car = systems.dubins_car()
    prob = RobustTracking(car.dyn, Q=car.Q, R=car.R, X=car.X, U=car.U, eps=0.1)
    x = np.array([-0.5, 0.2, 0.0])
    refs = car.planner([0.5, -0.3])(0, x)
    reach_step = MPC(prob, "reach").solve(x, refs)
    assert reach_step.status is StepStatus.LOCAL and reach_step.info["casadi_matches_numpy"]
    assert car.X.contains_box(reach_step.sets[0], tol=1e-7)
    # linearized at rest (v = 0) the car can hardly move sideways: Z_k needs a long mRPI sum
    tube_step = MPC(prob, "tube").solve(x, refs)
    assert tube_step.status is StepStatus.LOCAL, tube_step.info.get("reason")
    assert tube_step.info["mrpi_terms"] > 1000


def test_reach_objective_is_the_global_one_when_its_sets_do_not_bind() -> None:
    # At eps = 0.001, R_1 ⊆ X is far from binding at these states: reach's step is the nominal
    # problem on U ⊖ W, whose global optimum HiGHS certifies. Episodes 1 and 17 start at a
    # ReLU kink, where IPOPT alone stops 6e-7 and 4e-6 (relative) above the optimum; in
    # episode 15 it converges to a region minimum 0.03 from a kink, 6e-6 above (kink_probe).
    systems = pytest.importorskip("milpreach.systems")
    car = systems.dubins_car()
    prob = RobustTracking(car.dyn, Q=car.Q, R=car.R, Qf=car.Qf, X=car.X, U=car.U, eps=0.001)
    tight = prob.tightened_controls()
    assert tight is not None
    nominal = RobustTracking(car.dyn, Q=car.Q, R=car.R, Qf=car.Qf, X=car.X, U=tight, eps=0.0)
    starts, targets = systems.dubins_tasks(18, 0)
    for e in (1, 2, 4, 17, 15):  # 15 last: its optimum is used below
        refs = car.planner(targets[e], horizon=1)(0, starts[e])
        step = MPC(prob, "reach").solve(starts[e], refs)
        best = MPC(nominal, "naive", "highs").solve(starts[e], refs)
        R1 = step.sets[0]
        assert box_in_polytope_violation(prob.state_polytope(), R1.lower, R1.upper).max() < -1e-2
        assert step.status is StepStatus.LOCAL
        assert step.cost == pytest.approx(best.cost, rel=1e-9, abs=1e-12), e
    # episode 15 without the polish: IPOPT's point, and what kink_probe finds next to it
    x, refs = starts[15], car.planner(targets[15], horizon=1)(0, starts[15])
    plain = MPC(prob, "reach", polish=False).solve(x, refs)
    assert plain.cost > best.cost * (1 + 1e-6) and plain.info["return_status"] == "Solve_Succeeded"
    probe = kink_probe(prob, x, refs, plain.u_nominal, tight)
    assert probe is not None and np.abs(probe - plain.u_nominal).max() < 0.5
    assert prob.objective(prob.dyn.rollout(x, probe), probe, refs) < plain.cost
    assert kink_probe(prob, x, refs, plain.u_nominal, tight, reach=0.0) is None


def test_polish_qp_survives_a_highs_qp_that_cycles():
    # HiGHS 1.16's QP solver cycles on this 2-variable, strictly convex QP (met in a closed
    # loop of a random 5-state model): the polish must stop it and answer by Clarabel.
    from pathlib import Path

    import cvxpy as cp

    from milpreach.control.polish import QP_ITERATION_LIMIT, _solve_qp, qp_highs

    data = np.load(Path(__file__).parent / "data" / "highs_qp_cycles.npz")
    H, g, lo, hi, A, b = (data[k] for k in ("H", "g", "lo", "hi", "A", "b"))
    h = qp_highs()
    out = _solve_qp(h, H, g, lo, hi, A, b)
    assert h.getInfo().qp_iteration_count == QP_ITERATION_LIMIT  # HiGHS did cycle
    assert out is not None
    u, lam = out
    ref = cp.Variable(2)
    best = cp.Problem(cp.Minimize(cp.quad_form(ref, H) + g @ ref), [ref >= lo, ref <= hi, A @ ref <= b])
    best.solve(solver=cp.SCS, eps=1e-10)
    assert u @ H @ u + g @ u == pytest.approx(best.value, abs=1e-8)
    assert np.all(A @ u <= b + 1e-8) and np.all(lam >= 0.0)
    # complementary slackness: multipliers only on the rows that are active
    assert np.all(lam[A @ u < b - 1e-6] <= 1e-8)
