"""Closed-loop simulation: robustness of `reach`, violations of `naive`, metrics, plants and references."""

from __future__ import annotations

import re

import numpy as np
import pytest

from milpreach.control.mpc import MPC
from milpreach.control.problem import RobustTracking
from milpreach.control.results import StepStatus, Trajectory
from milpreach.control.simulate import reference_window, simulate, violation_tolerance
from milpreach.core.errors import ShapeError, ValidationError
from milpreach.core.network import ReLUNetwork
from milpreach.core.nndm import NNDM
from milpreach.core.sets import Box

DT = 0.1


def integrator() -> NNDM:
    """x+ = x + dt (u + w): f(x, u) = u written as relu(u) - relu(-u).

    (x, u) --[[0, 1], [0, -1]]--> relu --[1, -1]--> f
    """
    net = ReLUNetwork([np.array([[0.0, 1.0], [0.0, -1.0]]), np.array([[1.0, -1.0]])], [np.zeros(2), np.zeros(1)])
    return NNDM(net, 1, DT)


def near_constraint_task(eps: float = 1.0) -> RobustTracking:
    # X = [-1, 1]; the reference 1.2 lies outside it, so tracking presses against x = 1
    return RobustTracking(integrator(), Q=[[1.0]], R=0.01, X=Box([-1.0], [1.0]), U=Box([-2.0], [2.0]), eps=eps)


REF_OUTSIDE = np.array([1.2])


def nonlinear_model(seed: int = 0) -> NNDM:
    """f(x, u) = -0.5 x + u + 0.3 V relu(W [x; u] + b), as one ReLU network.

    The affine part rides on relu pairs (relu(a) - relu(-a) = a) beside six random neurons.
    """
    rng = np.random.default_rng(seed)
    A = np.hstack([-0.5 * np.eye(2), np.eye(2)])
    W = rng.normal(size=(6, 4))
    b = rng.normal(size=6)
    V = rng.normal(size=(2, 6)) / 3
    W0 = np.vstack([A, -A, W])
    b0 = np.concatenate([np.zeros(4), b])
    W1 = np.hstack([np.eye(2), -np.eye(2), 0.3 * V])
    return NNDM(ReLUNetwork([W0, W1], [b0, np.zeros(2)]), 2, DT)


def nonlinear_task(horizon: int = 1) -> RobustTracking:
    return RobustTracking(
        nonlinear_model(),
        Q=np.eye(2),
        R=0.01 * np.eye(2),
        X=Box.linf(np.zeros(2), 1.0),
        U=Box.linf(np.zeros(2), 2.0),
        eps=0.3,
        horizon=horizon,
    )


# ====================================================================== robustness
@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_reach_keeps_every_trajectory_in_X_and_naive_does_not(seed: int) -> None:
    prob = near_constraint_task()
    reach_traj = simulate(MPC(prob, "reach"), [0.0], REF_OUTSIDE, steps=30, seed=seed)
    naive_traj = simulate(MPC(prob, "naive"), [0.0], REF_OUTSIDE, steps=30, seed=seed)
    assert reach_traj.violations == 0 and reach_traj.fallback_steps == 0
    assert np.all(np.abs(reach_traj.states) <= 1.0 + 1e-9)
    # naive steers its nominal state onto x = 1, so about every other perturbation pushes it out
    assert naive_traj.violations >= 3
    assert naive_traj.fallback_steps == 0  # the violations are the formulation's, not failures
    np.testing.assert_array_equal(reach_traj.perturbations, naive_traj.perturbations)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_reach_is_robust_on_a_nonlinear_model(seed: int) -> None:
    prob = nonlinear_task()
    traj = simulate(MPC(prob, "reach"), [0.5, -0.5], np.array([1.3, -1.3]), steps=25, seed=seed)
    assert traj.violations == 0 and traj.fallback_steps == 0
    assert all(s.info["verified"] for s in traj.steps)
    # every state lies in the reachable box its step predicted
    for k, step in enumerate(traj.steps):
        assert step.sets[0].contains(traj.states[k + 1], tol=1e-9)


def test_every_formulation_runs_in_closed_loop() -> None:
    prob = nonlinear_task(horizon=2)
    for formulation in ("reach", "reach-linear", "naive", "tube"):
        traj = simulate(MPC(prob, formulation), [0.2, 0.1], np.array([0.5, -0.5]), steps=4, seed=0)
        assert traj.states.shape == (5, 2) and traj.nominal_controls.shape == (4, 2, 2)
        assert len(traj.steps) == 4 and traj.references.shape == (4, 3, 2)


# ====================================================================== metrics
def test_metrics_follow_their_definitions() -> None:
    prob = near_constraint_task(eps=0.5)
    traj = simulate(MPC(prob, "reach"), [0.3], REF_OUTSIDE, steps=12, seed=4)
    assert isinstance(traj, Trajectory) and traj.n_steps == 12
    x_next, u = traj.states[1:, 0], traj.controls[:, 0]
    np.testing.assert_allclose(traj.stage_costs, (x_next - 1.2) ** 2 + 0.01 * u**2)
    assert traj.cost == pytest.approx(np.mean((x_next - 1.2) ** 2 + 0.01 * u**2))
    assert traj.error == pytest.approx(np.mean(np.abs(x_next - 1.2)))
    # the plant is the NNDM with the sampled perturbation
    np.testing.assert_allclose(traj.states[1:], traj.states[:-1] + DT * (traj.controls + traj.perturbations))
    assert np.all(np.abs(traj.perturbations) <= 0.5)
    np.testing.assert_allclose(traj.set_areas, [s.sets[0].upper[0] - s.sets[0].lower[0] for s in traj.steps])
    np.testing.assert_array_equal(traj.controls, [s.u for s in traj.steps])
    assert traj.statuses == tuple(s.status for s in traj.steps)
    summary = traj.summary()
    assert summary["violations"] == 0 and summary["steps"] == 12 and summary["cost"] == traj.cost
    assert np.all(traj.solve_times > 0) and np.all(traj.set_times > 0)
    with pytest.raises(ValueError, match="read-only"):
        traj.states[0, 0] = 1.0


def test_violation_flags_mark_states_outside_X() -> None:
    traj = simulate(MPC(near_constraint_task(), "naive"), [0.0], REF_OUTSIDE, steps=30, seed=0)
    np.testing.assert_array_equal(traj.violation_flags, traj.states[1:, 0] > 1.0 + 2e-9)
    assert traj.violations == int(traj.violation_flags.sum())


def test_violation_tolerance_scales_with_X() -> None:
    assert violation_tolerance(near_constraint_task()) == pytest.approx(2e-9)
    assert violation_tolerance(nonlinear_task()) == pytest.approx(2e-9)


def test_same_seed_same_perturbations() -> None:
    prob = near_constraint_task()
    a = simulate(MPC(prob, "naive"), [0.0], REF_OUTSIDE, steps=5, seed=7)
    b = simulate(MPC(prob, "naive"), [0.0], REF_OUTSIDE, steps=5, seed=np.random.default_rng(7))
    c = simulate(MPC(prob, "naive"), [0.0], REF_OUTSIDE, steps=5, seed=8)
    np.testing.assert_array_equal(a.perturbations, b.perturbations)
    np.testing.assert_array_equal(a.states, b.states)
    assert not np.array_equal(a.perturbations, c.perturbations)


def test_infeasible_steps_are_counted() -> None:
    # eps = 2.5 > the half-width of U: U ⊖ W is empty at every step
    prob = RobustTracking(integrator(), Q=[[1.0]], R=0.01, X=Box([-1.0], [1.0]), U=Box([-2.0], [2.0]), eps=2.5)
    traj = simulate(MPC(prob, "reach"), [0.0], [0.5], steps=4, seed=0)
    assert traj.infeasible_steps == 4 and traj.fallback_steps == 4
    assert set(traj.statuses) == {StepStatus.INFEASIBLE}
    assert [s.fallback for s in traj.steps] == ["zero", "shifted", "shifted", "shifted"]


# ====================================================================== plants and references
def test_a_plant_callable_replaces_the_nndm() -> None:
    def half_gain(x: np.ndarray, u: np.ndarray) -> np.ndarray:
        return x + 0.5 * DT * u  # model mismatch: the actuator is half as strong

    traj = simulate(MPC(near_constraint_task(), "reach"), [0.0], REF_OUTSIDE, steps=6, seed=1, plant=half_gain)
    np.testing.assert_allclose(traj.states[1:], traj.states[:-1] + 0.5 * DT * (traj.controls + traj.perturbations))


def test_reference_array_is_windowed_and_padded() -> None:
    refs = np.array([[0.1], [0.2], [0.3]])
    np.testing.assert_array_equal(reference_window(refs, 1, 2), [[0.2], [0.3], [0.3]])
    prob = RobustTracking(
        integrator(), Q=[[1.0]], R=0.01, X=Box([-1.0], [1.0]), U=Box([-2.0], [2.0]), eps=0.1, horizon=2
    )
    traj = simulate(MPC(prob, "naive"), [0.0], refs, steps=4, seed=0)
    np.testing.assert_array_equal(
        traj.references[:, :, 0], [[0.1, 0.2, 0.3], [0.2, 0.3, 0.3], [0.3, 0.3, 0.3], [0.3, 0.3, 0.3]]
    )


def test_reference_callable_sees_the_current_state() -> None:
    seen: list[tuple[int, float]] = []

    def planner(k: int, x: np.ndarray) -> np.ndarray:
        seen.append((k, float(x[0])))
        return np.array([[x[0]], [x[0] + 0.05]])  # move 0.05 per step

    traj = simulate(MPC(near_constraint_task(eps=0.1), "reach"), [0.0], planner, steps=5, seed=2)
    assert [k for k, _ in seen] == [0, 1, 2, 3, 4]
    np.testing.assert_allclose([x for _, x in seen], traj.states[:-1, 0])
    np.testing.assert_allclose(traj.references[:, 1, 0], traj.states[:-1, 0] + 0.05)


def test_progress_bar_runs() -> None:
    traj = simulate(MPC(near_constraint_task(), "naive"), [0.0], REF_OUTSIDE, steps=2, seed=0, progress=True)
    assert traj.n_steps == 2


def test_pendulum_closed_loop_with_its_planner() -> None:
    systems = pytest.importorskip("milpreach.systems")
    pend = systems.pendulum()
    prob = RobustTracking(pend.dyn, Q=pend.Q, R=pend.R, X=pend.X, U=pend.U, eps=0.1)
    traj = simulate(MPC(prob, "reach"), [0.5, 0.0], pend.planner(), steps=10, seed=0)
    assert traj.violations == 0 and traj.fallback_steps == 0
    assert all(s.info["casadi_numpy_gap"] <= 1e-9 for s in traj.steps)


# ====================================================================== bad input
def test_simulate_rejects_bad_input() -> None:
    ctl = MPC(near_constraint_task(), "naive")
    with pytest.raises(TypeError, match=re.escape("`ctl` must be an MPC controller; got str.")):
        simulate("reach", [0.0], REF_OUTSIDE)  # type: ignore[arg-type]
    with pytest.raises(ShapeError, match=re.escape("`x0` has length 2; expected 1.")):
        simulate(ctl, [0.0, 1.0], REF_OUTSIDE)
    with pytest.raises(ValidationError, match=re.escape("`steps` must be an integer >= 1; got 0.")):
        simulate(ctl, [0.0], REF_OUTSIDE, steps=0)
    with pytest.raises(
        ShapeError,
        match=re.escape(
            "`refs` has shape (3, 2); expected (T, 1) with T >= 1 (row k is r_k), a single (1,) reference, "
            "or a callable (k, x_k) -> (N + 1, 1) array."
        ),
    ):
        simulate(ctl, [0.0], np.zeros((3, 2)))
    with pytest.raises(ShapeError, match=re.escape("`refs` has shape (0, 1)")):
        simulate(ctl, [0.0], np.zeros((0, 1)))
    with pytest.raises(
        ShapeError,
        match=re.escape(
            "`refs(0, x)` has shape (1,); expected (2, 1): the reference states r_k..r_(k+N) for horizon N = 1."
        ),
    ):
        simulate(ctl, [0.0], lambda k, x: x, steps=2)
    with pytest.raises(TypeError, match=re.escape("`plant` must be a callable (x, u) -> x_next; got int.")):
        simulate(ctl, [0.0], REF_OUTSIDE, plant=3)  # type: ignore[arg-type]
    msg = "`plant` returned shape (2,) at step 0; expected (1,), the next state."
    with pytest.raises(ShapeError, match=re.escape(msg)):
        simulate(ctl, [0.0], REF_OUTSIDE, plant=lambda x, u: np.zeros(2))
    with pytest.raises(ValidationError, match=re.escape("the plant returned a non-finite state at step 0: [nan].")):
        simulate(ctl, [0.0], REF_OUTSIDE, plant=lambda x, u: np.full(1, np.nan))
