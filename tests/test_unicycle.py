"""The unicycle family: four shipped network sizes, true dynamics, tasks, retraining."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest

from milpreach.cli import main as cli_main
from milpreach.core.errors import ShapeError, ValidationError
from milpreach.core.sets import Box
from milpreach.systems import (
    SYSTEMS,
    UNICYCLE_SIZES,
    System,
    UnicycleFigureEight,
    UnicyclePlanner,
    get_spec,
    train_system,
    unicycle,
    unicycle_near_constraint_tasks,
    unicycle_tasks,
)
from milpreach.systems._training import system_recipe
from milpreach.systems.train import main as train_main

HIDDEN = {"2x32": (32, 32), "2x64": (64, 64), "3x128": (128,) * 3, "4x256": (256,) * 4}


@pytest.fixture(scope="module")
def uni() -> System:
    return unicycle()


# ---------------------------------------------------------------------- shipped models
def test_the_four_sizes_are_registry_entries():
    assert tuple(HIDDEN) == UNICYCLE_SIZES
    for size, hidden in HIDDEN.items():
        spec = get_spec(f"unicycle-{size}")
        assert spec is SYSTEMS[f"unicycle-{size}"] is get_spec("unicycle", size) is get_spec(f"UNICYCLE_{size}")
        assert system_recipe(spec).hidden == hidden
    assert get_spec("unicycle") is SYSTEMS["unicycle-2x32"]
    assert {"pendulum", "dubins"} < set(SYSTEMS)


@pytest.mark.parametrize("size", UNICYCLE_SIZES)
def test_each_size_loads_with_its_metadata(size):
    system = unicycle(size=size)
    assert system.name == f"unicycle-{size}"
    assert system.dyn.net.widths == (6, *HIDDEN[size], 4)
    assert system.dyn.dt == 0.1 and system.dyn.state_dim == 4 and system.dyn.control_dim == 2
    assert system.dyn.step(np.zeros(4), np.zeros(2)).shape == (4,)
    assert system.dyn.step(np.zeros((7, 4)), np.zeros((7, 2))).shape == (7, 4)
    meta = system.metadata
    for key in ("seed", "recipe", "heldout_rel_mse", "heldout_rel_mse_per_output", "operating_rel_mse", "date"):
        assert key in meta, key
    assert meta["system"] == system.name and meta["dt"] == 0.1
    assert tuple(meta["recipe"]["hidden"]) == HIDDEN[size]
    # trained by the size's own recipe, so `milpreach train unicycle --size S` remakes it
    assert meta["recipe"] == json.loads(system_recipe(system.spec).to_json())
    assert 0.0 < meta["heldout_rel_mse"] <= 1e-3
    assert len(meta["heldout_rel_mse_per_output"]) == 4


@pytest.mark.parametrize("size", UNICYCLE_SIZES)
def test_nndm_step_is_close_to_one_rk4_step(size):
    system = unicycle(size=size)
    Z = Box.product(system.X, system.U).sample(5000, rng=2024)
    x, u = Z[:, :4], Z[:, 4:]
    true_inc = system.true_step(x, u) - x
    nn_inc = system.dyn.step(x, u) - x
    rel = float(((nn_inc - true_inc) ** 2).sum() / (true_inc**2).sum())
    per_output = ((nn_inc - true_inc) ** 2).sum(axis=0) / (true_inc**2).sum(axis=0)
    # the same ratio as the metadata's on X × U (the increment is dt f), from a fresh sample
    reported = system.metadata["operating_rel_mse"]
    assert reported / 2 < rel < 2 * reported, (rel, reported)
    assert rel <= 1e-3 and np.all(per_output <= 1e-2), per_output


def test_bigger_networks_fit_better():
    mse = [unicycle(size=size).metadata["heldout_rel_mse"] for size in ("2x32", "2x64", "4x256")]
    assert mse[0] > mse[1] > mse[2]


def test_sets_and_costs(uni):
    assert np.allclose(uni.X.lower, [-2, -2, -2, -np.pi]) and np.allclose(uni.X.upper, [2, 2, 2, np.pi])
    assert np.allclose(uni.U.lower, [-4, -np.pi]) and np.allclose(uni.U.upper, [4, np.pi])
    assert np.array_equal(uni.Q, np.eye(4)) and np.array_equal(uni.R, 0.01 * np.eye(2))
    assert np.array_equal(uni.Qf, uni.Q)
    assert uni.train_domain.contains_box(Box.product(uni.X, uni.U))
    assert uni.spec.state_names == ("px", "py", "v", "theta") and uni.spec.control_names == ("a", "omega")
    for size in UNICYCLE_SIZES:  # one system, several networks
        spec = get_spec("unicycle", size)
        for box, ref in ((spec.X, uni.X), (spec.U, uni.U)):
            assert np.array_equal(box.lower, ref.lower) and np.array_equal(box.upper, ref.upper)
        assert spec.ode is uni.spec.ode and np.array_equal(spec.Q, uni.Q) and np.array_equal(spec.R, uni.R)


# ---------------------------------------------------------------------- true dynamics
def test_true_dynamics_formula(uni):
    assert np.allclose(uni.true_dynamics([0.3, -0.2, 2.0, np.pi / 3], [1.5, -0.5]), [1.0, np.sqrt(3.0), 1.5, -0.5])
    rng = np.random.default_rng(4)
    x, u = rng.normal(size=(5, 4)), rng.normal(size=(5, 2))
    expected = np.stack([x[:, 2] * np.cos(x[:, 3]), x[:, 2] * np.sin(x[:, 3]), u[:, 0], u[:, 1]], axis=1)
    assert np.allclose(uni.true_dynamics(x, u), expected)


def test_rk4_step_against_the_closed_form(uni):
    # v and θ are linear in t (RK4 is exact there); with a = 0, p follows the car's arc.
    x0, (a, w), dt = np.array([0.1, -0.4, 1.5, 0.7]), (2.0, 2.0), 0.1
    step = uni.true_step(x0, [a, w])
    assert np.allclose(step[2:], [x0[2] + a * dt, x0[3] + w * dt], atol=1e-15)
    th1 = x0[3] + w * dt
    coast = uni.true_step(x0, [0.0, w])
    v = x0[2]
    exact = [x0[0] + v / w * (np.sin(th1) - np.sin(x0[3])), x0[1] - v / w * (np.cos(th1) - np.cos(x0[3]))]
    assert np.abs(coast[:2] - exact).max() < 1e-7


# ---------------------------------------------------------------------- tracking task
def test_figure_eight_is_the_default_task_and_stays_inside_X(uni):
    assert isinstance(uni.task, UnicycleFigureEight)
    refs = uni.reference(0, np.zeros(4), horizon=5)
    assert refs.shape == (6, 4) and not refs.flags.writeable
    assert np.allclose(refs[0], [0.0, 0.0, 1.5 * 2 * np.pi / 10 * np.sqrt(2), 3 * np.pi / 4])
    assert np.array_equal(uni.planner(horizon=5)(0, np.zeros(4)), refs)
    lap = uni.reference(0, np.zeros(4), horizon=400)  # four laps
    assert uni.X.contains(lap).all()
    assert np.abs(lap[:, 3]).max() <= 3 * np.pi / 4 + 1e-12
    assert np.allclose(lap[100], lap[0], atol=1e-12)  # one lap is T / dt = 100 steps
    # a reference the unicycle can follow: heading and speed are those of the path, and
    # the changes of v and θ per step need |a| <= 4 and |ω| <= π.
    dp = np.diff(lap[:, :2], axis=0) / 0.1
    mid = 0.5 * (lap[1:, 2:] + lap[:-1, 2:])
    assert np.allclose(np.linalg.norm(dp, axis=1), mid[:, 0], rtol=0.01)
    assert np.allclose(np.arctan2(dp[:, 1], dp[:, 0]), mid[:, 1], atol=0.01)
    rates = np.abs(np.diff(lap[:, 2:], axis=0)) / 0.1
    assert np.all(rates[:, 0] <= 4.0) and np.all(rates[:, 1] <= np.pi)


def test_figure_eight_windows_are_consistent():
    task = UnicycleFigureEight()
    long = task.refs(0, np.zeros(4), 30)
    assert np.allclose(task.refs(7, np.ones(4), 3), long[7:11])


# ---------------------------------------------------------------------- planner and tasks
def test_planner_steps_straight_to_the_target(uni):
    plan = uni.with_target([0.25, 0.0]).reference(0, [0.0, 0.0, 1.0, 1.0], horizon=4)
    assert np.allclose(plan, [[0, 0, 1.0, 0], [0.1, 0, 1.0, 0], [0.2, 0, 1.0, 0], [0.25, 0, 0.5, 0], [0.25, 0, 0, 0]])
    full = UnicyclePlanner([1.0, 1.0, 0.3, 0.2]).refs(0, [0.0, 0.0, 0.0, 0.0], 30)
    assert np.allclose(full[-1], [1.0, 1.0, 0.3, 0.2])
    steps = np.linalg.norm(np.diff(full[:, :2], axis=0), axis=1)
    moving = steps > 0
    assert np.all(steps <= 0.1 + 1e-12) and np.allclose(full[1:][moving, 2], steps[moving] / 0.1)
    assert np.allclose(full[1:][moving, 3], np.pi / 4)
    assert isinstance(uni.task, UnicycleFigureEight)  # with_target returned a new system
    assert np.array_equal(unicycle(target=[0.5, 0.5]).task.target, [0.5, 0.5, 0.0, 0.0])


def test_unicycle_tasks_and_their_plans_inside_X(uni):
    starts, targets = unicycle_tasks(20, seed=0)
    assert starts.shape == targets.shape == (20, 4)
    assert np.all(np.abs(starts[:, :2]) <= 1.5) and np.all(np.abs(targets[:, :2]) <= 1.5)
    assert np.all(starts[:, 2:] == 0) and np.all(targets[:, 2:] == 0)
    assert np.array_equal(unicycle_tasks(5, seed=0)[0], starts[:5])  # task j depends on seed and j only
    for start, target in zip(starts, targets):
        refs = uni.planner(target, horizon=40)(0, start)
        assert refs.shape == (41, 4) and uni.X.contains(refs).all()


@pytest.mark.parametrize("on_boundary", [False, True])
def test_near_constraint_tasks_run_along_the_top_edge(uni, on_boundary):
    starts, targets = unicycle_near_constraint_tasks(10, seed=3, target_on_boundary=on_boundary)
    assert starts.shape == targets.shape == (10, 4)
    assert uni.X.contains(starts).all() and uni.X.contains(targets).all()
    assert np.all((starts[:, 0] >= -1.8) & (starts[:, 0] <= -1.0))
    assert np.all((targets[:, 0] >= 1.0) & (targets[:, 0] <= 1.8))
    assert np.all((starts[:, 1] >= 1.7) & (starts[:, 1] <= 1.9))
    assert np.all(targets[:, 1] == 2.0) if on_boundary else np.all((targets[:, 1] >= 1.7) & (targets[:, 1] <= 1.9))
    for start, target in zip(starts, targets):
        refs = uni.planner(target, horizon=40)(0, start)
        assert refs.shape == (41, 4) and uni.X.contains(refs).all()
        assert np.all(2.0 - refs[:, 1] <= 0.3 + 1e-12)  # within 0.3 m of p_y = 2 all the way


# ---------------------------------------------------------------------- bad inputs
def test_bad_inputs_give_clear_errors(uni):
    sizes = "['2x32', '2x64', '3x128', '4x256']"
    cases = [
        (ValidationError, f"`size` must be one of {sizes}; got '5x5'.", lambda: unicycle(size="5x5")),
        (ValidationError, f"`size` must be one of {sizes}; got 32.", lambda: unicycle(size=32)),  # type: ignore[arg-type]
        (ValidationError, f"`size` must be one of {sizes}; got '1x1'.", lambda: get_spec("unicycle", "1x1")),
        (
            ValidationError,
            "`size` goes with name 'unicycle' only; got name 'pendulum' and size '2x32'.",
            lambda: get_spec("pendulum", "2x32"),
        ),
        (
            ValidationError,
            "`target` has length 3; expected 2 ([px, py]) or 4 ([px, py, v, theta]).",
            lambda: uni.with_target([0, 0, 0]),
        ),
        (ShapeError, "`x` has length 3; expected 4.", lambda: uni.reference(0, [0, 0, 0])),
        (ValidationError, "`period` must be a finite number > 0; got 0.", lambda: UnicycleFigureEight(period=0)),
        (ValidationError, "`max_step` must be a finite number > 0; got -1.", lambda: UnicyclePlanner([0, 0], -1)),
        (ValidationError, "`n` must be an integer >= 1; got 0.", lambda: unicycle_tasks(0)),
        (
            ValidationError,
            "`target_on_boundary` must be True or False; got 1.",
            lambda: unicycle_near_constraint_tasks(2, target_on_boundary=1),  # type: ignore[arg-type]
        ),
        (
            ValidationError,
            "model file",
            lambda: unicycle("4x256", model=get_spec("unicycle", "2x32").model_path()),
        ),
    ]
    for exc, msg, call in cases:
        with pytest.raises(exc, match=re.escape(msg)):
            call()


# ---------------------------------------------------------------------- retraining
def test_tiny_training_run_of_a_unicycle_spec():
    res = train_system("unicycle-2x32", seed=3, hidden=(8, 8), epochs=3, n_samples=512, n_heldout=512, batch_size=128)
    assert res.system == "unicycle-2x32" and res.net.widths == (6, 8, 8, 4)
    assert res.heldout_rel_mse_per_output.shape == (4,) and np.isfinite(res.heldout_rel_mse)
    assert res.metadata["target"].endswith("unicycle_ode")
    get_spec("unicycle-2x32").build(res.net, res.metadata)  # loadable as the unicycle's NNDM


def test_cli_train_unicycle_size(tmp_path, capsys):
    out = tmp_path / "u.npz"
    argv = ["train", "unicycle", "--size", "2x32", "--epochs", "1", "--samples", "200", "--out", str(out)]
    assert cli_main([*argv, "--no-progress"]) == 0
    assert f"wrote {out}" in capsys.readouterr().out
    loaded = unicycle("2x32", model=out)
    assert loaded.dyn.net.widths == (6, 32, 32, 4)
    assert loaded.metadata["recipe"]["epochs"] == 1 and loaded.metadata["recipe"]["n_samples"] == 200
    with pytest.raises(SystemExit, match=re.escape("`size` goes with name 'unicycle' only; got name 'pendulum'")):
        cli_main(["train", "pendulum", "--size", "2x32", "--epochs", "1"])


def test_module_train_uses_the_recipe_of_the_size(tmp_path, capsys):
    out = tmp_path / "big.npz"
    argv = ["unicycle", "--size", "4x256", "--epochs", "1", "--n-samples", "256", "--out", str(out), "--no-progress"]
    assert train_main(argv) == 0
    capsys.readouterr()
    assert unicycle("4x256", model=out).dyn.net.widths == (6, 256, 256, 256, 256, 4)
