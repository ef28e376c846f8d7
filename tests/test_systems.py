"""Benchmark systems: shipped models, true dynamics, references/planner, tasks, training."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from milpreach.core.errors import ShapeError, ValidationError
from milpreach.core.network import ReLUNetwork
from milpreach.core.sets import Box
from milpreach.systems import (
    SYSTEMS,
    DubinsPlanner,
    PendulumReference,
    Planner,
    System,
    TrainRecipe,
    dubins_car,
    dubins_near_constraint_tasks,
    dubins_tasks,
    get_spec,
    pendulum,
    pendulum_initial_states,
    rk4_step,
    train_and_save,
    train_system,
)
from milpreach.systems._training import _fold_normalization
from milpreach.systems.base import decode_metadata, encode_metadata
from milpreach.systems.train import main as train_main

PROP = settings(derandomize=True, deadline=None, max_examples=60)


@pytest.fixture(scope="module")
def pend() -> System:
    return pendulum()


@pytest.fixture(scope="module")
def car() -> System:
    return dubins_car()


# ---------------------------------------------------------------------- shipped models
@pytest.mark.parametrize(("loader", "widths"), [(pendulum, (3, 32, 32, 2)), (dubins_car, (5, 32, 32, 3))])
def test_shipped_models_load_with_metadata(loader, widths):
    system = loader()
    assert system.dyn.net.widths == widths
    assert system.dyn.dt == 0.1
    assert system.dyn.state_dim == widths[-1]
    meta = system.metadata
    for key in ("seed", "recipe", "heldout_rel_mse", "torch_version", "date", "system"):
        assert key in meta, key
    assert meta["system"] == system.name
    assert isinstance(meta["recipe"], dict) and tuple(meta["recipe"]["hidden"]) == (32, 32)
    assert 0.0 < meta["heldout_rel_mse"] <= 1e-2


@pytest.mark.parametrize("name", ["pendulum", "dubins"])
@pytest.mark.parametrize("region", ["operating", "train"])
def test_shipped_model_fits_true_rk4_step_on_fresh_sample(name, region):
    system = pendulum() if name == "pendulum" else dubins_car()
    domain = Box.product(system.X, system.U) if region == "operating" else system.train_domain
    Z = domain.sample(20_000, rng=987_654)
    nx = system.state_dim
    x, u = Z[:, :nx], Z[:, nx:]
    true_inc = system.true_step(x, u) - x
    nn_inc = system.dyn.step(x, u) - x
    per_output = ((nn_inc - true_inc) ** 2).mean(axis=0) / (true_inc**2).mean(axis=0)
    overall = ((nn_inc - true_inc) ** 2).sum() / (true_inc**2).sum()
    assert overall <= 1e-2
    assert np.all(per_output <= 1e-2), per_output


def test_system_sets_and_costs_follow_the_paper(pend, car):
    assert np.allclose(pend.X.lower, [-np.pi, -10]) and np.allclose(pend.X.upper, [np.pi, 10])
    assert np.allclose(pend.U.lower, [-10]) and np.allclose(pend.U.upper, [10])
    assert np.array_equal(pend.Q, np.eye(2)) and np.array_equal(pend.R, [[0.01]])
    assert np.allclose(car.X.upper, [1, 1, np.pi]) and np.allclose(car.X.lower, [-1, -1, -np.pi])
    assert np.allclose(car.U.upper, [5, 5]) and np.allclose(car.U.lower, [-5, -5])
    assert np.array_equal(car.Q, np.eye(3)) and np.array_equal(car.R, 0.01 * np.eye(2))
    for system in (pend, car):
        assert np.array_equal(system.Qf, system.Q)
        assert system.train_domain.contains_box(Box.product(system.X, system.U))
        for M in (system.Q, system.R, system.Qf):
            assert M.dtype == np.float64 and not M.flags.writeable
            with pytest.raises(ValueError):
                M[0, 0] = 5.0
    unicycles = {"unicycle-2x32", "unicycle-2x64", "unicycle-3x128", "unicycle-4x256"}
    assert set(SYSTEMS) == {"pendulum", "dubins", *unicycles}
    assert get_spec("dubins_car") is SYSTEMS["dubins"]


# ---------------------------------------------------------------------- true dynamics
def test_pendulum_true_dynamics_formula(pend):
    # θ̈ = 4τ − 19.62 sin θ − 0.4 θ̇ at θ = π/2, θ̇ = 1, τ = 2: 8 − 19.62 − 0.4
    assert np.allclose(pend.true_dynamics([np.pi / 2, 1.0], [2.0]), [1.0, 8.0 - 19.62 - 0.4])
    # θ = 0 hangs down: no torque, no motion.
    assert np.allclose(pend.true_dynamics([0.0, 0.0], [0.0]), [0.0, 0.0])
    rng = np.random.default_rng(3)
    x, u = rng.normal(size=(7, 2)), rng.normal(size=(7, 1))
    expected = np.stack([x[:, 1], 4 * u[:, 0] - 19.62 * np.sin(x[:, 0]) - 0.4 * x[:, 1]], axis=1)
    assert np.allclose(pend.true_dynamics(x, u), expected)
    # a scalar control is a control of one entry; a batch of one state broadcasts.
    assert np.allclose(pend.true_dynamics([0.3, 0.0], 1.0), pend.true_dynamics([0.3, 0.0], [1.0]))
    assert pend.true_dynamics(x[0], u).shape == (7, 2)


def test_dubins_true_dynamics_formula(car):
    assert np.allclose(car.true_dynamics([0.3, -0.2, np.pi / 3], [2.0, -1.0]), [1.0, np.sqrt(3.0), -1.0])
    rng = np.random.default_rng(4)
    x, u = rng.normal(size=(5, 3)), rng.normal(size=(5, 2))
    expected = np.stack([u[:, 0] * np.cos(x[:, 2]), u[:, 0] * np.sin(x[:, 2]), u[:, 1]], axis=1)
    assert np.allclose(car.true_dynamics(x, u), expected)


def test_rk4_matches_the_dubins_closed_form(car):
    # With constant (v, φ), α(t) = α0 + φt and p_x(t) = p_x0 + v/φ (sin α(t) − sin α0).
    x0, (v, phi), dt = np.array([0.1, -0.4, 0.7]), (1.5, 2.0), 0.1
    a1 = x0[2] + phi * dt
    exact = np.array(
        [x0[0] + v / phi * (np.sin(a1) - np.sin(x0[2])), x0[1] - v / phi * (np.cos(a1) - np.cos(x0[2])), a1]
    )
    step = car.true_step(x0, [v, phi])
    assert np.abs(step - exact).max() < 1e-7
    assert np.abs(step - exact).max() > 0  # RK4 is not exact here, it is fifth-order accurate


def test_rk4_global_error_is_fourth_order(pend):
    ode = pend.spec.ode
    x0, u = np.array([[1.0, 2.0]]), np.array([[3.0]])

    def integrate(n):
        x = x0
        for _ in range(n):
            x = rk4_step(ode, x, u, 1.0 / n)
        return x

    ref = integrate(2048)
    errs = [np.abs(integrate(n) - ref).max() for n in (10, 20, 40)]
    ratios = [errs[0] / errs[1], errs[1] / errs[2]]
    assert all(12.0 < r < 20.0 for r in ratios), ratios  # 2**4 = 16


def test_true_step_batches_like_single_calls(car):
    rng = np.random.default_rng(5)
    x, u = rng.uniform(-1, 1, size=(4, 3)), rng.uniform(-5, 5, size=(4, 2))
    batched = car.true_step(x, u)
    assert batched.shape == (4, 3)
    for i in range(4):
        assert np.allclose(car.true_step(x[i], u[i]), batched[i])


# ---------------------------------------------------------------------- references
def test_pendulum_reference_is_a_consistent_ramp(pend):
    refs = pend.reference(5, [0.0, 0.0], horizon=3)
    assert refs.shape == (4, 2)
    assert np.allclose(refs[:, 0], 0.12 * 0.1 * np.arange(5, 9))
    assert np.allclose(refs[:, 1], 0.12)
    # θ̇_r is the time derivative of θ_r: t is time in seconds, t = k dt.
    assert np.allclose(np.diff(refs[:, 0]) / pend.dt, refs[:-1, 1])
    assert np.array_equal(pend.planner(horizon=3)(5, [1.0, 2.0]), refs)
    # After the paper's 50 steps the reference is still well inside X.
    assert pend.X.contains(pend.reference(50, [0.0, 0.0])).all()


def test_dubins_planner_rows(car):
    target = np.array([0.5, -0.3])
    plan = car.planner(target, horizon=12)
    x = np.array([-0.2, 0.1, 1.0])
    refs = plan(0, x)
    assert refs.shape == (13, 3)
    assert np.array_equal(refs[0, :2], x[:2])
    heading = np.arctan2(-0.3 - 0.1, 0.5 + 0.2)
    dist = np.hypot(0.7, 0.4)
    n_move = int(np.ceil(dist / 0.08))  # steps until the target is reached
    assert np.allclose(refs[: n_move + 1, 2], heading)
    steps = np.linalg.norm(np.diff(refs[:, :2], axis=0), axis=1)
    assert np.allclose(steps[: n_move - 1], 0.08)
    assert np.all(steps <= 0.08 + 1e-12)
    assert np.allclose(refs[n_move, :2], target)
    # on the target the plan stays there with the target heading α_r = 0.
    assert np.allclose(refs[n_move + 1 :], [0.5, -0.3, 0.0])
    # the first planned point is the paper's planning state x_p^k.
    assert np.allclose(refs[1, :2], x[:2] + 0.08 * np.array([0.7, -0.4]) / dist)


def test_dubins_planner_at_and_near_target():
    planner = DubinsPlanner([0.2, 0.3, 0.5])
    assert np.allclose(planner.refs(0, [0.2, 0.3, 1.0], 2), [[0.2, 0.3, 0.5]] * 3)
    near = planner.refs(0, [0.15, 0.3, 0.0], 2)
    assert np.allclose(near[1], [0.2, 0.3, 0.0])  # heading towards the target: +x
    assert np.allclose(near[2], [0.2, 0.3, 0.5])  # then the target's own heading
    assert np.array_equal(DubinsPlanner([0.2, 0.3]).target, [0.2, 0.3, 0.0])


@PROP
@given(
    st.tuples(*[st.floats(-1, 1)] * 2, st.floats(-np.pi, np.pi)),
    st.tuples(*[st.floats(-1, 1)] * 2),
    st.integers(1, 6),
)
def test_dubins_planner_properties(x, target, horizon):
    refs = DubinsPlanner(target).refs(0, x, horizon)
    assert refs.shape == (horizon + 1, 3)
    p, t = np.array(x[:2]), np.array(target)
    d = np.linalg.norm(t - refs[:, :2], axis=1)
    steps = np.linalg.norm(np.diff(refs[:, :2], axis=0), axis=1)
    assert np.all(steps <= 0.08 + 1e-12)
    # every step moves by min(0.08, remaining distance) straight at the target
    assert np.allclose(d[1:], np.maximum(d[:-1] - 0.08, 0.0), atol=1e-12)
    d0 = np.linalg.norm(t - p)
    if d0 > 1e-9:
        assert np.isclose(refs[1, 2], np.arctan2(t[1] - p[1], t[0] - p[0]))
        assert np.isclose(refs[0, 2], refs[1, 2])
        cross = (refs[:, 0] - p[0]) * (t[1] - p[1]) - (refs[:, 1] - p[1]) * (t[0] - p[0])
        assert np.allclose(cross, 0.0, atol=1e-12)


def test_with_target_and_dubins_car_target(car):
    a = car.with_target([0.4, 0.4]).reference(3, [0.0, 0.0, 0.0])
    b = dubins_car(target=[0.4, 0.4]).reference(3, [0.0, 0.0, 0.0])
    assert np.array_equal(a, b) and a.shape == (2, 3)
    assert car.task is None  # with_target returns a new system


def test_planner_is_a_frozen_callable():
    plan = Planner(PendulumReference(), horizon=2)
    assert plan.state_dim == 2 and plan(0, [0.0, 0.0]).shape == (3, 2)
    with pytest.raises(
        TypeError, match=re.escape("`task` must provide `state_dim` and `refs(k, x, horizon)`; got int.")
    ):
        Planner(3)  # type: ignore[arg-type]


# ---------------------------------------------------------------------- experiment tasks
def test_pendulum_initial_states():
    x0 = pendulum_initial_states(50, seed=1)
    assert x0.shape == (50, 2)
    assert np.all(np.abs(x0[:, 0]) <= np.pi / 2) and np.all(x0[:, 1] == 0)
    assert np.array_equal(x0, pendulum_initial_states(50, seed=1))
    assert not np.array_equal(x0, pendulum_initial_states(50, seed=2))


def test_dubins_tasks_inside_X(car):
    starts, targets = dubins_tasks(20, seed=0)
    assert starts.shape == targets.shape == (20, 3)
    assert car.X.contains(starts).all() and car.X.contains(targets).all()
    assert np.all(starts[:, 2] == 0) and np.all(targets[:, 2] == 0)
    assert not np.array_equal(starts, targets)
    s2, _ = dubins_tasks(20, seed=0)
    assert np.array_equal(starts, s2)


def test_dubins_near_constraint_tasks(car):
    starts, targets = dubins_near_constraint_tasks(10, seed=3)
    assert car.X.contains(starts).all() and car.X.contains(targets).all()
    assert np.all((starts[:, 0] >= -0.9) & (starts[:, 0] <= -0.5))
    assert np.all((targets[:, 0] >= 0.5) & (targets[:, 0] <= 0.9))
    for arr in (starts, targets):
        assert np.all((arr[:, 1] >= 0.85) & (arr[:, 1] <= 0.95)) and np.all(arr[:, 2] == 0)


# ---------------------------------------------------------------------- bad inputs
def test_bad_inputs_give_clear_errors(pend, car):
    cases = [
        (ShapeError, "`x` has shape (3,); expected (2,) or (batch, 2).", lambda: pend.true_dynamics([0, 0, 0], [1])),
        (
            ShapeError,
            "`u` has shape (2, 2); expected (1,) or (batch, 1).",
            lambda: pend.true_step([0, 0], np.ones((2, 2))),
        ),
        (
            ShapeError,
            "batch sizes of `x` (3) and `u` (4) do not broadcast; expected equal sizes or one of them 1.",
            lambda: car.true_dynamics(np.zeros((3, 3)), np.zeros((4, 2))),
        ),
        (ValidationError, "`x` must be finite; `x[1]` is nan.", lambda: pend.true_step([0, np.nan], [1])),
        (ShapeError, "`x` has length 2; expected 3.", lambda: DubinsPlanner([0, 0]).refs(0, [0, 0])),
        (
            ValidationError,
            "`k` must be an integer >= 0 (the time-step index); got -1.",
            lambda: pend.reference(-1, [0, 0]),
        ),
        (
            ValidationError,
            "`k` must be an integer >= 0 (the time-step index); got 1.5.",
            lambda: pend.reference(1.5, [0, 0]),
        ),
        (ValidationError, "`horizon` must be an integer >= 1; got 0.", lambda: pend.reference(0, [0, 0], horizon=0)),
        (
            ValidationError,
            "`target` has length 4; expected 2 ([px, py]) or 3 ([px, py, alpha]).",
            lambda: car.with_target([0, 0, 0, 0]),
        ),
        (ValidationError, "`max_step` must be a finite number > 0; got -0.1.", lambda: DubinsPlanner([0, 0], -0.1)),
        (
            ValidationError,
            "system 'dubins' has no task yet: its references need a target. "
            "Use `dubins.with_target(target)` or `planner(target)`.",
            lambda: car.reference(0, [0, 0, 0]),
        ),
        (
            ValidationError,
            "system 'pendulum' tracks a fixed reference and takes no target; use `reference(k, x)`.",
            lambda: pend.planner([0.1, 0.2]),
        ),
        (ValidationError, "`seed` must be an integer >= 0; got -1.", lambda: dubins_tasks(3, seed=-1)),
        (ValidationError, "`n` must be an integer >= 1; got 0.", lambda: pendulum_initial_states(0)),
        (
            ValidationError,
            "`name` must be one of ['dubins', 'pendulum', 'unicycle-2x32', 'unicycle-2x64', 'unicycle-3x128', "
            "'unicycle-4x256']; got 'cartpole'.",
            lambda: get_spec("cartpole"),
        ),
        (
            ValidationError,
            "`dtype` must be one of ['float32', 'float64']; got 'float16'.",
            lambda: TrainRecipe(dtype="float16"),
        ),
        (
            ValidationError,
            "`hidden` must be a non-empty sequence of integers >= 1; got (32, 0).",
            lambda: TrainRecipe(hidden=(32, 0)),
        ),
        (ValidationError, "`epochs` must be an integer >= 1; got 0.", lambda: train_system("pendulum", epochs=0)),
        (ValidationError, "`seed` must be an integer >= 0; got 'a'.", lambda: train_system("pendulum", seed="a")),
        (
            TypeError,
            "train_and_save() got unexpected keyword argument(s): epoch.",
            lambda: train_and_save("dubins", epoch=3),
        ),
        (TypeError, "`net` must be a ReLUNetwork; got str.", lambda: SYSTEMS["pendulum"].build("net")),  # type: ignore[arg-type]
    ]
    for exc, msg, call in cases:
        with pytest.raises(exc, match=re.escape(msg)):
            call()


def test_loading_a_mismatched_model_file(tmp_path):
    net = pendulum().dyn.net
    path = tmp_path / "pend.npz"
    net.save(path, **encode_metadata({"system": "pendulum", "dt": 0.1}))
    with pytest.raises(
        ValidationError,
        match=re.escape(f"model file {str(path)!r} was trained for system 'pendulum'; expected 'dubins'."),
    ):
        dubins_car(model=path)
    bare = tmp_path / "bare.npz"
    net.save(bare)
    msg = (
        f"model file {str(bare)!r}: `net` maps 3 inputs to 2 outputs; the dubins NNDM needs "
        "5 inputs ([x; u]) and 3 outputs (dx/dt)."
    )
    with pytest.raises(ShapeError, match=re.escape(msg)):
        dubins_car(model=bare)
    slow = tmp_path / "slow.npz"
    net.save(slow, **encode_metadata({"system": "pendulum", "dt": 0.05}))
    with pytest.raises(ValidationError, match=re.escape("was trained with dt = 0.05; expected dt = 0.1.")):
        pendulum(model=slow)
    assert pendulum(model=bare).metadata == {}


def test_metadata_round_trip():
    meta = {"seed": 3, "recipe": {"hidden": [32, 32]}, "date": "2026-01-01", "x": 1e-5}
    assert decode_metadata(encode_metadata(meta)) == meta
    assert decode_metadata({"plain": "not json"}) == {"plain": "not json"}


# ---------------------------------------------------------------------- training
TINY = {"hidden": (8, 8), "epochs": 3, "n_samples": 512, "n_heldout": 512, "batch_size": 128}


def test_tiny_training_is_deterministic_given_the_seed():
    a = train_system("dubins", seed=7, **TINY)
    b = train_system("dubins", seed=7, **TINY)
    c = train_system("dubins", seed=8, **TINY)
    assert a.net.widths == (5, 8, 8, 3)
    for Wa, Wb in zip(a.net.weights + a.net.biases, b.net.weights + b.net.biases):
        assert np.array_equal(Wa, Wb)
    assert not np.array_equal(a.net.weights[0], c.net.weights[0])
    assert np.array_equal(a.loss_history, b.loss_history) and a.loss_history.shape == (3,)
    assert a.heldout_rel_mse == b.heldout_rel_mse
    assert a.heldout_rel_mse_per_output.shape == (3,)
    json.dumps(a.metrics())  # JSON-ready


def test_training_learns_and_reports_the_fit_of_the_raw_network():
    res = train_system("pendulum", seed=0, hidden=(16, 16), epochs=20, n_samples=2000, n_heldout=2000, batch_size=200)
    spec = SYSTEMS["pendulum"]
    Z = spec.domain.sample(4000, rng=11)
    x, u = Z[:, :2], Z[:, 2:]
    target = (rk4_step(spec.ode, x, u, 0.1) - x) / 0.1
    rel = ((res.net.forward(Z) - target) ** 2).sum() / (target**2).sum()
    # a fit much better than the best constant, measured on raw inputs and outputs
    assert rel < 0.2
    assert np.isclose(rel, res.heldout_rel_mse, rtol=0.5)
    assert res.loss_history[-1] < res.loss_history[0]


def test_fold_normalization_is_exact():
    rng = np.random.default_rng(0)
    ws = [rng.normal(size=(6, 3)), rng.normal(size=(6, 6)), rng.normal(size=(2, 6))]
    bs = [rng.normal(size=6), rng.normal(size=6), rng.normal(size=2)]
    c, s, m, sig = rng.normal(size=3), rng.uniform(0.5, 2, 3), rng.normal(size=2), rng.uniform(0.5, 2, 2)
    Z = rng.normal(size=(10, 3))
    normalized = ReLUNetwork(ws, bs).forward((Z - c) / s) * sig + m
    assert np.allclose(_fold_normalization(ws, bs, c, s, m, sig).forward(Z), normalized, atol=1e-12)


def test_train_and_save_and_cli_round_trip(tmp_path, capsys):
    path, metrics = train_and_save("pendulum", out=tmp_path / "p.npz", seed=1, progress=False, **TINY)
    assert path == tmp_path / "p.npz" and path.exists()
    loaded = pendulum(model=path)
    assert loaded.metadata["seed"] == 1 and loaded.metadata["recipe"]["epochs"] == 3
    assert loaded.metadata["heldout_rel_mse"] == metrics["heldout_rel_mse"]
    again = train_system("pendulum", seed=1, **TINY)
    assert all(np.array_equal(a, b) for a, b in zip(loaded.dyn.net.weights, again.net.weights))

    out = tmp_path / "d.npz"
    argv = [
        "dubins",
        "--seed",
        "2",
        "--out",
        str(out),
        "--epochs",
        "1",
        "--n-samples",
        "256",
        "--hidden",
        "4",
        "4",
        "--no-progress",
    ]
    assert train_main(argv) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["path"] == str(out) and report["system"] == "dubins" and report["seed"] == 2
    assert dubins_car(model=out).dyn.net.widths == (5, 4, 4, 3)
    with pytest.raises(FileNotFoundError, match=re.escape("does not exist.")):
        train_and_save("dubins", out=tmp_path / "missing" / "d.npz", progress=False, **TINY)
