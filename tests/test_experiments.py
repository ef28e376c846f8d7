"""Tests of milpreach.experiments: configs, jobs, executors, aggregation, reports, claim checks, feedback.

Pure parts run on synthetic episodes (``fake_episode``); the real controllers run on tiny
configurations (one or two episodes of two or three steps).
"""

from __future__ import annotations

import csv
import json
import re
from concurrent.futures import ProcessPoolExecutor, ThreadPoolExecutor
from dataclasses import replace
from multiprocessing import get_context
from pathlib import Path

import numpy as np
import pytest

from milpreach.bounds.reach import reach
from milpreach.core.errors import ShapeError, ValidationError
from milpreach.core.network import ReLUNetwork
from milpreach.core.nndm import NNDM
from milpreach.core.sets import Box
from milpreach.experiments.config import (
    EXACT,
    NAIVE,
    REACH,
    TUBE,
    FeedbackConfig,
    Method,
    ReproductionConfig,
    SweepConfig,
    episode_seed,
    full_config,
    quick_config,
)
from milpreach.experiments.feedback import (
    closed_loop_reach,
    closed_loop_step,
    common_lyapunov_gain,
    feedback_experiment,
    lqr_gain,
    sample_closed_loop,
)
from milpreach.experiments.metrics import Row, aggregate, area_curves
from milpreach.experiments.report import (
    BASE_COLUMNS,
    check_qualitative,
    growth_acceleration,
    load_paper_tables,
    summary_table,
    table_rows,
    write_runs_json,
    write_table,
)
from milpreach.experiments.runner import (
    EpisodeResult,
    Job,
    SerialExecutor,
    boundary_margin,
    episode_tasks,
    make_jobs,
    run_episode,
    run_jobs,
)
from milpreach.systems.base import dubins_near_constraint_tasks, dubins_tasks, pendulum_initial_states

PAPER_CSV = Path("/work/shared/paper_tables.csv")


# ---------------------------------------------------------------------- synthetic episodes
def fake_episode(job: Job) -> EpisodeResult:
    """A deterministic stand-in for run_episode: numbers from the job's seed, eps and method."""
    rng = np.random.default_rng([job.seed, job.horizon, int(job.eps * 1000)])
    scale = {"tube": 2.0, "reach": 1.0, "exact": 0.9, "naive": 0.8}[job.formulation]
    T, nx = job.steps, len(job.x0)
    cost = scale * (job.eps + rng.uniform(0.0, 0.1, T))
    area = scale * job.eps**2 * (1.0 + np.arange(T))
    states = np.vstack([job.x0, rng.normal(size=(T, nx))])
    return EpisodeResult(
        job=job,
        states=states,
        controls=rng.normal(size=(T, 1)),
        references=np.zeros((T, nx)),
        stage_cost=cost,
        stage_error=np.sqrt(cost),
        violations=int(job.formulation == "naive"),
        infeasible_steps=0,
        fallback_steps=0,
        set_time=np.full(T, 0.001 * scale),
        solve_time=np.full(T, 0.01 * scale),
        set_area=area if job.formulation != "naive" else np.full(T, np.nan),
        set_lower=np.zeros((T, nx)),
        set_upper=np.ones((T, nx)),
        status=("local",) * T,
        fallback_reason=(None,) * T,
        error=None,
        wall_time=0.0,
    )


def tiny_sweep(**kw) -> SweepConfig:
    base = dict(name="table1-pendulum", env="pendulum", episodes=2, steps=3, eps=(0.1,), methods=(TUBE, REACH), seed=7)
    base.update(kw)
    return SweepConfig(**base)


TASKS = [((0.1 * i, 0.0), None) for i in range(5)]


def synthetic_row(**kw) -> Row:
    base = dict(
        sweep="table1-pendulum",
        env="pendulum",
        eps=0.1,
        method="reach",
        solver="ipopt",
        horizon=1,
        plant="nndm",
        episodes=2,
        failed_episodes=0,
        steps=10,
        cost=0.1,
        cost_std=0.0,
        error=0.2,
        error_std=0.0,
        violations=0,
        violating_episodes=0,
        infeasible_steps=0,
        fallback_steps=0,
        set_time=0.001,
        set_time_std=0.0,
        solve_time=0.01,
        solve_time_std=0.0,
        set_area=0.01,
    )
    base.update(kw)
    return Row(**base)


# ---------------------------------------------------------------------- configs
def test_full_config_is_the_papers_protocol():
    cfg = full_config()
    pend, dub, t3 = cfg.sweep("table1-pendulum"), cfg.sweep("table1-dubins"), cfg.sweep("table3")
    assert (pend.episodes, pend.steps, pend.eps) == (50, 50, (1.0, 0.1, 0.01))
    assert (dub.episodes, dub.steps, dub.eps) == (20, 20, (0.1, 0.01, 0.001))
    assert (t3.episodes, t3.steps, t3.eps, t3.tasks) == (20, 20, (1.0, 0.1, 0.01), "near-constraint")
    assert NAIVE in t3.methods and REACH in t3.methods and TUBE not in t3.methods
    assert cfg.sweep("horizon-pendulum").horizons == (1, 3, 5)
    assert cfg.sweep("mismatch-dubins").plants == ("nndm", "true")
    assert (cfg.feedback.steps, cfg.feedback.eps) == (35, 0.01)
    assert cfg.timing_eps == 0.1


def test_edge_sweep_is_table3_with_targets_on_the_boundary():
    cfg = full_config()
    t3, edge = cfg.sweep("table3"), cfg.sweep("table3-edge")
    assert edge.tasks == "near-constraint-edge"
    assert (edge.episodes, edge.steps, edge.eps, edge.methods, edge.seed) == (
        t3.episodes,
        t3.steps,
        t3.eps,
        t3.methods,
        t3.seed,
    )
    # paired with table3: the same starts, target p_x and perturbation seeds
    (s3, g3), (se, ge) = (
        zip(*[(np.array(x0), np.array(t)) for x0, t in episode_tasks(sweep)], strict=True) for sweep in (t3, edge)
    )
    np.testing.assert_array_equal(np.array(s3), np.array(se))
    np.testing.assert_array_equal(np.array(g3)[:, 0], np.array(ge)[:, 0])
    assert np.all(np.array(ge)[:, 1] == 1.0) and np.all(np.array(g3)[:, 1] <= 0.95)
    with pytest.raises(ValidationError, match=re.escape("`tasks` 'near-constraint-edge' exists for env 'dubins' only")):
        tiny_sweep(tasks="near-constraint-edge")


def test_quick_runs_the_first_tasks_of_the_full_run():
    full, quick = full_config(), quick_config()
    for q, f in zip(quick.sweeps, full.sweeps, strict=True):
        assert episode_tasks(q) == episode_tasks(f)[: q.episodes], q.name


def test_task_generators_are_prefix_stable():
    for n in (1, 3, 7):
        for draw in (dubins_tasks, dubins_near_constraint_tasks):
            small, large = draw(n, seed=5), draw(20, seed=5)
            np.testing.assert_array_equal(small[0], large[0][:n])
            np.testing.assert_array_equal(small[1], large[1][:n])
        np.testing.assert_array_equal(pendulum_initial_states(n, seed=5), pendulum_initial_states(20, seed=5)[:n])
    starts, targets = dubins_near_constraint_tasks(20, seed=5, target_on_boundary=True)
    base_starts, base_targets = dubins_near_constraint_tasks(20, seed=5)
    np.testing.assert_array_equal(starts, base_starts)
    np.testing.assert_array_equal(targets[:, [0, 2]], base_targets[:, [0, 2]])
    assert np.all(targets[:, 1] == 1.0)
    with pytest.raises(ValidationError, match=re.escape("`target_on_boundary` must be True or False; got 1.")):
        dubins_near_constraint_tasks(2, target_on_boundary=1)  # type: ignore[arg-type]


def test_planner_heading_readings():
    from milpreach.systems.references import DubinsPlanner

    ahead, behind = [0.5, 0.3], [-0.5, 0.3]
    x = np.array([0.0, 0.0, 0.0])
    for target in (ahead, [0.5, -0.4]):
        np.testing.assert_allclose(DubinsPlanner(target, heading="arctan").refs(0, x), DubinsPlanner(target).refs(0, x))
    lit, a2 = DubinsPlanner(behind, heading="arctan").refs(0, x, 2), DubinsPlanner(behind).refs(0, x, 2)
    np.testing.assert_allclose(lit[:, :2], a2[:, :2])  # the same planned points
    assert a2[1, 2] == pytest.approx(np.arctan2(0.3, -0.5))
    assert lit[1, 2] == pytest.approx(np.arctan(0.3 / -0.5)) and lit[1, 2] == pytest.approx(a2[1, 2] - np.pi)
    up = DubinsPlanner([0.0, -0.5], heading="arctan").refs(0, x)
    assert up[1, 2] == pytest.approx(-np.pi / 2)
    assert "heading='arctan'" in repr(DubinsPlanner(behind, heading="arctan"))
    with pytest.raises(ValidationError, match=re.escape("`heading` must be 'atan2' or 'arctan'; got 'atan'.")):
        DubinsPlanner(behind, heading="atan")
    with pytest.raises(ValidationError, match=re.escape("`heading` must be one of 'atan2', 'arctan'; got 'x'.")):
        tiny_sweep(heading="x")


def test_episodes_use_the_sweeps_heading_reading():
    sweep = SweepConfig("t", "dubins", episodes=1, steps=2, eps=(0.01,), methods=(NAIVE,), heading="arctan", seed=0)
    (job,) = make_jobs(sweep, [((0.2, 0.0, 0.0), (-0.6, 0.4, 0.0))])
    assert job.heading == "arctan"
    result = run_episode(job)
    assert result.ok
    # arctan of the slope to a target behind: about -0.46 rad, where atan2 would give about 2.7
    assert np.all(np.abs(result.references[:, 2]) < np.pi / 2)


def test_quick_config_runs_the_same_sweeps_on_fewer_episodes():
    full, quick = full_config(), quick_config()
    assert [s.name for s in quick.sweeps] == [s.name for s in full.sweeps]
    for q, f in zip(quick.sweeps, full.sweeps, strict=True):
        assert q.episodes < f.episodes
        assert (q.steps, q.eps, q.methods, q.horizons, q.seed) == (f.steps, f.eps, f.methods, f.horizons, f.seed)
        assert q.episodes_for(EXACT) <= q.episodes


def test_sweep_validation_messages():
    with pytest.raises(ValidationError, match=re.escape("`env` must be one of 'pendulum', 'dubins'; got 'car'.")):
        tiny_sweep(env="car")
    with pytest.raises(ValidationError, match=re.escape("`episodes` must be an integer >= 1; got 0.")):
        tiny_sweep(episodes=0)
    with pytest.raises(ValidationError, match=re.escape("`eps[1]` must be a finite number >= 0; got -0.1.")):
        tiny_sweep(eps=(0.1, -0.1))
    with pytest.raises(ValidationError, match=re.escape("`eps` must hold at least one value; got an empty sequence.")):
        tiny_sweep(eps=())
    with pytest.raises(ValidationError, match=re.escape("`plants[0]` must be one of 'nndm', 'true'; got 'real'.")):
        tiny_sweep(plants=("real",))
    with pytest.raises(ValidationError, match=re.escape("`methods` must be a non-empty sequence of Method; got ().")):
        tiny_sweep(methods=())
    msg = "`tasks` 'near-constraint' exists for env 'dubins' only; got env 'pendulum'."
    with pytest.raises(ValidationError, match=re.escape(msg)):
        tiny_sweep(tasks="near-constraint")
    with pytest.raises(ValidationError, match=re.escape("`seed` must be an integer >= 0; got -1.")):
        tiny_sweep(seed=-1)
    with pytest.raises(ValidationError, match=re.escape("`formulation` must be a non-empty string; got ''.")):
        Method("", "ipopt")
    with pytest.raises(ValidationError, match=re.escape("sweep names must be unique; got ['a', 'a'].")):
        ReproductionConfig("x", (tiny_sweep(name="a"), tiny_sweep(name="a")))
    with pytest.raises(ValidationError, match=re.escape("`x0` must be 3 finite numbers [px, py, alpha]; got (0.0,).")):
        FeedbackConfig(x0=(0.0,))


def test_without_drops_a_method_and_empty_sweeps():
    cfg = ReproductionConfig("x", (tiny_sweep(name="a"), tiny_sweep(name="b", methods=(EXACT,))))
    out = cfg.without(EXACT)
    assert [s.name for s in out.sweeps] == ["a"]
    assert out.sweeps[0].methods == (TUBE, REACH)


# ---------------------------------------------------------------------- jobs and seeds
def test_jobs_share_seeds_across_methods_and_eps_and_respect_caps():
    sweep = tiny_sweep(episodes=3, eps=(1.0, 0.1), methods=(TUBE, REACH, EXACT), method_episodes=(("exact/highs", 1),))
    jobs = make_jobs(sweep, TASKS)
    assert len(jobs) == 2 * (3 + 3 + 1)
    seeds = {(j.episode, j.seed) for j in jobs}
    assert len(seeds) == 3  # one seed per episode, whatever the method or eps
    assert {j.episode for j in jobs if j.formulation == "exact"} == {0}
    assert [j.x0 for j in jobs[:3]] == [t[0] for t in TASKS[:3]]
    assert episode_seed(7, 0) == jobs[0].seed and episode_seed(7, 0) != episode_seed(8, 0)


def test_method_horizons_replace_the_sweep_horizons():
    sweep = tiny_sweep(methods=(REACH, EXACT), horizons=(1, 3, 5), method_horizons=(("exact/highs", (1, 3)),))
    jobs = make_jobs(sweep, TASKS)
    assert sorted({(j.formulation, j.horizon) for j in jobs}) == [
        ("exact", 1),
        ("exact", 3),
        ("reach", 1),
        ("reach", 3),
        ("reach", 5),
    ]
    assert full_config().sweep("horizon-dubins").horizons_for(EXACT) == (1, 3)
    with pytest.raises(ValidationError, match=re.escape("`method_horizons['exact/highs'][0]` must be an integer >= 1")):
        tiny_sweep(method_horizons=(("exact/highs", (0,)),))


def test_make_jobs_needs_enough_tasks():
    with pytest.raises(ValidationError, match=re.escape("`tasks` has 1 entries; sweep 'table1-pendulum' needs 2.")):
        make_jobs(tiny_sweep(), TASKS[:1])


def test_jobs_pickle_roundtrip():
    import pickle

    job = make_jobs(tiny_sweep(), TASKS)[0]
    assert pickle.loads(pickle.dumps(job)) == job


# ---------------------------------------------------------------------- executors
def _numbers(results):
    return [(r.job, r.stage_cost.tolist(), r.set_area.tolist(), r.states.tolist()) for r in results]


def test_same_results_serial_threads_processes():
    jobs = make_jobs(tiny_sweep(episodes=3, eps=(1.0, 0.1)), TASKS)
    serial = run_jobs(jobs, SerialExecutor(), progress=False, fn=fake_episode)
    with ThreadPoolExecutor(3) as pool:
        threads = run_jobs(jobs, pool, progress=False, fn=fake_episode)
    with ProcessPoolExecutor(2, mp_context=get_context("spawn")) as pool:
        procs = run_jobs(jobs, pool, progress=False, fn=fake_episode)
    assert [r.job for r in serial] == jobs
    assert _numbers(serial) == _numbers(threads) == _numbers(procs)


def test_run_jobs_default_executor_serial():
    jobs = make_jobs(tiny_sweep(), TASKS)
    assert _numbers(run_jobs(jobs, workers=1, progress=False, fn=fake_episode)) == _numbers(
        [fake_episode(j) for j in jobs]
    )


def test_run_jobs_validation():
    with pytest.raises(TypeError, match=re.escape("`executor` must be a concurrent.futures.Executor; got str.")):
        run_jobs([], "pool", progress=False)
    msg = "`workers` must be an integer >= 1 or None (all cores); got 0."
    with pytest.raises(ValidationError, match=re.escape(msg)):
        run_jobs([], workers=0, progress=False)


def test_serial_executor_refuses_after_shutdown():
    ex = SerialExecutor()
    assert ex.submit(pow, 2, 3).result() == 8
    ex.shutdown()
    with pytest.raises(RuntimeError, match=re.escape("cannot submit to a SerialExecutor after shutdown.")):
        ex.submit(pow, 2, 3)


# ---------------------------------------------------------------------- aggregation
def test_aggregate_by_hand():
    jobs = make_jobs(tiny_sweep(episodes=2), TASKS)
    results = [fake_episode(j) for j in jobs]
    broken = replace(results[1], error="SolverError: boom", stage_cost=np.zeros(0), violations=0)
    rows = aggregate([*results[:1], broken, *results[2:]])
    assert [(r.method, r.episodes, r.failed_episodes) for r in rows] == [("tube", 2, 1), ("reach", 2, 0)]
    tube, reach_row = rows
    assert tube.cost == pytest.approx(results[0].stage_cost.mean())
    per_episode = [results[2].stage_cost.mean(), results[3].stage_cost.mean()]
    assert reach_row.cost == pytest.approx(np.mean(per_episode))
    assert reach_row.cost_std == pytest.approx(np.std(per_episode))
    times = np.concatenate([results[2].solve_time, results[3].solve_time])
    assert reach_row.solve_time == pytest.approx(times.mean())
    assert reach_row.steps == 6


def test_boundary_margin():
    X = Box([-1.0, -2.0], [1.0, 2.0])
    assert boundary_margin(X, np.array([[0.0, 0.0], [0.5, 1.9]])) == pytest.approx(0.1)
    assert boundary_margin(X, np.array([[1.0, 0.0]])) == 0.0
    assert boundary_margin(X, np.array([[0.0, 0.0], [0.0, -2.25]])) == pytest.approx(-0.25)
    assert np.isnan(boundary_margin(X, np.zeros((0, 2))))
    assert np.isnan(boundary_margin(None, np.zeros((1, 2))))


def test_aggregate_margin_median_and_iteration_limits():
    jobs = make_jobs(tiny_sweep(episodes=2), TASKS)
    results = [
        replace(
            fake_episode(j),
            boundary_margin=0.3 - 0.1 * i,
            iteration_limit_steps=i % 2,
            solve_time=np.array([0.01, 0.02, 1.0]),
            solver_iterations=np.array([3.0, 4.0, np.nan]),
        )
        for i, j in enumerate(jobs)
    ]
    tube, reach_row = aggregate(results)
    assert tube.boundary_margin == pytest.approx(0.2) and reach_row.boundary_margin == pytest.approx(0.0)
    assert (tube.iteration_limit_steps, reach_row.iteration_limit_steps) == (1, 1)
    assert tube.solve_time_median == pytest.approx(0.02) and tube.solve_time == pytest.approx(1.03 / 3)
    assert tube.iterations == pytest.approx(3.5)  # the step without a count is left out
    missing = aggregate([replace(r, boundary_margin=float("nan")) for r in results[:2]])[0]
    assert np.isnan(missing.boundary_margin)


def test_area_curves_mean_and_std_per_step():
    jobs = make_jobs(tiny_sweep(episodes=2, eps=(0.5,)), TASKS)
    results = [fake_episode(j) for j in jobs]
    short = replace(results[3], set_area=results[3].set_area[:2])
    curves = {c.key[3]: c for c in area_curves([*results[:3], short])}
    reach_curve = curves["reach"]
    np.testing.assert_allclose(reach_curve.mean[:2], (results[2].set_area[:2] + short.set_area) / 2)
    assert reach_curve.mean[2] == pytest.approx(results[2].set_area[2])  # only one episode reached step 3
    assert reach_curve.std[2] == 0.0


# ---------------------------------------------------------------------- tables
def test_paper_tables_copy_matches_the_shared_file():
    ours = load_paper_tables()
    assert ours[(1, "pendulum", 1.0, "tube", "cost")] == 0.59
    assert ours[(2, "dubins", 0.1, "reach", "solve_time_mean")] == 2.762
    assert ours[(3, "dubins", 1.0, "naive", "cost")] == 1.023
    if PAPER_CSV.exists():
        assert ours == load_paper_tables(PAPER_CSV)


def test_write_tables_columns_and_paper_numbers(tmp_path):
    paper = load_paper_tables()
    rows = [synthetic_row(), synthetic_row(method="tube", cost=0.2), synthetic_row(horizon=3)]
    recs = table_rows("table1", rows, paper)
    csv_path, md_path = write_table(tmp_path, "table1", recs)
    with csv_path.open() as fh:
        reader = csv.DictReader(fh)
        got = list(reader)
        header = reader.fieldnames
    assert header[: len(BASE_COLUMNS)] == list(BASE_COLUMNS)
    assert {"paper_cost", "paper_error", "episodes", "failed_episodes"} <= set(header)
    assert float(got[0]["paper_cost"]) == 0.13 and float(got[1]["paper_cost"]) == 0.15
    assert got[2]["paper_cost"] == ""  # N = 3 is not in the paper
    md = md_path.read_text()
    assert md.startswith("# Table 1") and "| pendulum | 0.100 | reach |" in md
    t2 = table_rows("table2", rows[:2], paper)
    assert t2[0]["paper_solve_time_mean"] == 0.018 and t2[1]["paper_set_time_std"] == 0.004
    assert t2[0]["step_time"] == pytest.approx(rows[0].set_time + rows[0].solve_time)


def test_csv_floats_keep_six_significant_digits(tmp_path):
    # Two closed loops that differ by IPOPT noise (1e-10 relative) print the same number;
    # a difference of 1e-4 relative stays visible.
    recs = [
        {"env": "pendulum", "method": "tube", "cost": 0.8437134710379226, "error": float("nan")},
        {"env": "pendulum", "method": "reach", "cost": 0.8437134712461696, "error": 0.2149},
        {"env": "dubins", "method": "reach", "cost": 0.2310, "error": 0.2148785},
    ]
    csv_path, _ = write_table(tmp_path, "table1", recs)
    with csv_path.open() as fh:
        got = list(csv.DictReader(fh))
    assert got[0]["cost"] == got[1]["cost"] == "0.843713"
    assert got[0]["error"] == ""
    assert got[2]["cost"] == "0.231" and got[2]["error"] == "0.214879"


def test_runs_json_is_strict_json(tmp_path):
    path = write_runs_json(tmp_path / "runs.json", {"a": np.array([1.0, np.nan]), "b": {"c": np.int64(3)}})
    assert json.loads(path.read_text()) == {"a": [1.0, None], "b": {"c": 3}}


# ---------------------------------------------------------------------- claim checks
def _claims(rows, feedback=None):
    return {c.name: c for c in check_qualitative(rows, feedback)}


def test_check_qualitative_passes_and_fails_on_synthetic_rows():
    good = [
        synthetic_row(method="tube", cost=0.3, error=0.5, set_area=0.1, set_time=0.01, solve_time=0.1),
        synthetic_row(method="reach", cost=0.2, error=0.4, set_area=0.01),
        synthetic_row(sweep="table3", env="dubins", eps=1.0, method="naive", violations=4),
        synthetic_row(sweep="table3", env="dubins", eps=1.0, method="reach", violations=0),
    ]
    claims = _claims(good)
    assert claims["table1/pendulum/eps=0.1: reach cost <= tube cost"].passed
    assert claims["table1/pendulum/eps=0.1: reach set area <= tube set area"].passed
    assert claims["table2/pendulum/eps=0.1: reach solve time <= tube solve time"].passed
    assert claims["table3/eps=1: reach has no violation"].passed
    assert claims["table3/eps=1: naive violates the constraint"].passed
    assert claims["table3/eps=1: reach cost <= naive cost"].passed
    assert not claims["feedback: reachable set bounded with G_k, growing without"].passed

    bad = [replace(good[1], error=0.6), good[0], replace(good[2], violations=0), replace(good[3], violations=2)]
    claims = _claims(bad)
    assert claims["table1/pendulum/eps=0.1: reach cost <= tube cost"].passed
    err = claims["table1/pendulum/eps=0.1: reach error <= tube error"]
    assert not err.passed and err.detail == "reach 0.6 vs tube 0.5"
    assert not claims["table3/eps=1: reach has no violation"].passed
    assert not claims["table3/eps=1: naive violates the constraint"].passed
    assert not any(name.startswith("table3-edge") for name in claims)  # not run: no check


def test_table3_claims_are_checked_per_task_set():
    rows = [
        synthetic_row(sweep="table3", env="dubins", eps=0.1, method="naive", violations=0, boundary_margin=0.04),
        synthetic_row(sweep="table3", env="dubins", eps=0.1, method="reach", violations=0),
        synthetic_row(sweep="table3-edge", env="dubins", eps=0.1, method="naive", violations=3, boundary_margin=-0.01),
        synthetic_row(sweep="table3-edge", env="dubins", eps=0.1, method="reach", violations=0, cost=0.3),
    ]
    claims = _claims(rows)
    plain = claims["table3/eps=0.1: naive violates the constraint"]
    assert not plain.passed
    assert plain.detail == "0 violations in 2 episodes; closest approach to the boundary of X 0.04"
    assert claims["table3-edge/eps=0.1: naive violates the constraint"].passed
    assert claims["table3-edge/eps=0.1: reach has no violation"].passed
    assert not claims["table3-edge/eps=0.1: reach cost <= naive cost"].passed


def test_check_qualitative_reports_missing_results_as_failed():
    claims = _claims([synthetic_row(method="reach"), synthetic_row(method="tube", failed_episodes=2)])
    check = claims["table1/pendulum/eps=0.1: reach cost <= tube cost"]
    assert not check.passed and check.detail.startswith("missing result")
    text = summary_table([synthetic_row()], tuple(claims.values()))
    assert "[FAIL] table1/pendulum/eps=0.1: reach cost <= tube cost" in text


def test_growth_acceleration():
    k = np.arange(30.0)
    assert growth_acceleration(k) == pytest.approx(1.0)
    assert growth_acceleration(k**2) > 1.0
    assert growth_acceleration(1 - np.exp(-k / 10)) < 1.0
    assert np.isnan(growth_acceleration(k[:5]))


# ---------------------------------------------------------------------- feedback reachability
@pytest.fixture
def car_like():
    rng = np.random.default_rng(0)
    widths = (5, 12, 12, 3)
    ws = [rng.normal(size=(widths[i + 1], widths[i])) / np.sqrt(widths[i]) for i in range(3)]
    bs = [rng.normal(size=widths[i + 1]) * 0.1 for i in range(3)]
    return NNDM(ReLUNetwork(ws, bs), state_dim=3, dt=0.1)


def test_closed_loop_step_is_the_feedback_law(car_like):
    rng = np.random.default_rng(1)
    xh, uh, G = rng.normal(size=3), rng.normal(size=2), rng.normal(size=(2, 3))
    cl = closed_loop_step(car_like, xh, uh, G)
    X, Wn = rng.normal(size=(20, 3)), rng.normal(size=(20, 2))
    want = car_like.step(X, uh + (X - xh) @ G.T + Wn)
    np.testing.assert_allclose(cl.step(X, Wn), want, atol=1e-12)


def test_no_feedback_equals_the_recursion(car_like):
    x0, us, eps = np.array([0.1, -0.2, 0.0]), np.tile([0.4, 0.1], (6, 1)), 0.05
    mine = closed_loop_reach(car_like, x0, us, eps, feedback=False)
    ref = reach(car_like, x0, us, eps, method="recursion")
    np.testing.assert_allclose(mine.lower, [b.lower for b in ref.boxes], atol=1e-12)
    np.testing.assert_allclose(mine.upper, [b.upper for b in ref.boxes], atol=1e-12)
    assert not mine.feedback and np.all(np.isnan(mine.spectral_radius_upper))


def test_feedback_reach_is_sound_by_sampling(car_like):
    x0, us = np.array([0.1, -0.2, 0.0]), np.tile([0.4, 0.1], (8, 1))
    fb = closed_loop_reach(car_like, x0, us, 0.05, feedback=True, lqr_q=1.0, lqr_r=0.1)
    assert fb.feedback
    S = sample_closed_loop(fb, car_like, 3000, seed=2)
    scale = max(1.0, float(np.abs(fb.upper).max()))
    tol = 1e-9 * scale
    assert np.all(fb.lower - tol <= S)
    assert np.all(fb.upper + tol >= S)
    assert np.all(fb.spectral_radius_upper < 1.0) and np.all(fb.spectral_radius_lower < 1.0)


def test_lqr_gain_stabilises_a_double_integrator():
    A, B = np.array([[1.0, 0.1], [0.0, 1.0]]), np.array([[0.0], [0.1]])
    G = lqr_gain(A, B, 1.0, 0.1)
    assert G.shape == (1, 2)
    assert np.max(np.abs(np.linalg.eigvals(A + B @ G))) < 1.0
    with pytest.raises(ShapeError, match=re.escape("`A` has shape (2, 3); expected a square matrix.")):
        lqr_gain(np.ones((2, 3)), B)


def test_closed_loop_validation(car_like):
    with pytest.raises(ShapeError, match=re.escape("`gain` has shape (3, 2); expected (2, 3).")):
        closed_loop_step(car_like, np.zeros(3), np.zeros(2), np.zeros((3, 2)))
    with pytest.raises(ValidationError, match=re.escape("`eps` must be a finite number >= 0; got -1.")):
        closed_loop_reach(car_like, np.zeros(3), np.zeros((2, 2)), -1, feedback=False)
    with pytest.raises(TypeError, match=re.escape("`dyn` must be an NNDM; got str.")):
        closed_loop_reach("car", np.zeros(3), np.zeros((2, 2)), 0.1, feedback=False)


def test_feedback_bounds_the_set_on_the_shipped_car():
    from milpreach import systems

    cfg = FeedbackConfig()
    fb, no = feedback_experiment(
        systems.dubins_car().dyn, cfg.x0, cfg.nominal_control, cfg.steps, cfg.eps, cfg.lqr_q, cfg.lqr_r
    )
    claims = {c.name: c for c in check_qualitative([], (fb, no))}
    assert no.areas()[-1] > fb.areas()[-1]
    assert set(claims) == {
        "feedback: reachable set bounded with G_k over 35 steps",
        "feedback: reachable set grows without G_k over 35 steps",
    }


def test_common_lyapunov_gain_stabilises_two_systems():
    A1 = np.array([[1.05, 0.1], [0.0, 1.0]])
    A2 = np.array([[1.0, 0.12], [0.02, 1.03]])
    B1, B2 = np.array([[0.0], [0.1]]), np.array([[0.01], [0.09]])
    G = common_lyapunov_gain([(A1, B1), (A2, B2)])
    assert G is not None and G.shape == (1, 2)
    assert max(np.abs(np.linalg.eigvals(A + B @ G)).max() for A, B in ((A1, B1), (A2, B2))) < 1.0
    # (A, 0) with an unstable A cannot be stabilised by any gain
    assert common_lyapunov_gain([(A1, np.zeros((2, 1)))]) is None


# ---------------------------------------------------------------------- the real controllers, tiny
def tiny_config() -> ReproductionConfig:
    return ReproductionConfig(
        "tiny",
        (
            SweepConfig("table1-pendulum", "pendulum", episodes=1, steps=2, eps=(0.1,), methods=(TUBE, REACH), seed=1),
            SweepConfig(
                "table3",
                "dubins",
                episodes=1,
                steps=2,
                eps=(0.1,),
                methods=(NAIVE, REACH),
                tasks="near-constraint",
                seed=3,
            ),
            SweepConfig(
                "table3-edge",
                "dubins",
                episodes=1,
                steps=2,
                eps=(0.1,),
                methods=(NAIVE,),
                tasks="near-constraint-edge",
                seed=3,
            ),
            SweepConfig(
                "mismatch-dubins",
                "dubins",
                episodes=1,
                steps=2,
                eps=(0.1,),
                methods=(REACH,),
                plants=("nndm", "true"),
                seed=2,
            ),
        ),
        feedback=FeedbackConfig(steps=6),
    )


def _episode_numbers(result):
    return [(e.job, e.states.tolist(), e.controls.tolist(), e.stage_cost.tolist(), e.status) for e in result.episodes]


def _assert_same_up_to_solver_tolerance(got, want):
    """Threads in one process share HiGHS's task scheduler, so concurrent MILPs may stop at
    another point within their gap tolerance: same jobs and statuses, numbers to 1e-6."""
    assert [e.job for e in got.episodes] == [e.job for e in want.episodes]
    for a, b in zip(got.episodes, want.episodes, strict=True):
        assert a.status == b.status
        for name in ("states", "controls", "stage_cost"):
            np.testing.assert_allclose(getattr(a, name), getattr(b, name), rtol=1e-6, atol=1e-8)


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    from milpreach.experiments import run_all

    out = tmp_path_factory.mktemp("repro")
    return run_all(out, workers=1, progress=False, config=tiny_config())


def test_run_all_writes_every_file_with_the_right_columns(tiny_run):
    out = tiny_run.out_dir
    for name in ("table1", "table2", "table3", "horizon", "mismatch"):
        with (out / f"{name}.csv").open() as fh:
            header = next(csv.reader(fh))
        assert header[: len(BASE_COLUMNS)] == list(BASE_COLUMNS), name
        assert (out / f"{name}.md").read_text().startswith("# ")
    with (out / "table1.csv").open() as fh:
        t1 = list(csv.DictReader(fh))
    assert [(r["method"], r["eps"]) for r in t1] == [("tube", "0.1"), ("reach", "0.1")]
    assert float(t1[1]["paper_cost"]) == 0.13
    runs = json.loads((out / "runs.json").read_text())
    assert {"config", "machine", "episodes", "rows", "checks", "feedback"} <= set(runs)
    assert {"milpreach", "numpy", "casadi", "highspy", "torch"} <= set(runs["machine"]["versions"])
    ep = runs["episodes"][0]
    assert len(ep["per_step"]["stage_cost"]) == 2 and len(ep["per_step"]["states"]) == 3
    assert (out / "feedback_reach.png").stat().st_size > 0
    assert (out / "set_areas.png").stat().st_size > 0
    assert all(p.exists() for p in tiny_run.files)
    assert tiny_run.failed_episodes == 0
    plants = {(r.sweep, r.plant) for r in tiny_run.rows}
    assert ("mismatch-dubins", "true") in plants and ("mismatch-dubins", "nndm") in plants
    with (out / "table3.csv").open() as fh:
        t3 = list(csv.DictReader(fh))
    cells = [(r["sweep"], r["method"]) for r in t3]
    assert cells == [("table3", "naive"), ("table3", "reach"), ("table3-edge", "naive")]
    assert (out / "trajectories_near_constraint_edge.png").stat().st_size > 0


def test_episodes_record_the_boundary_margin_and_solver_iterations(tiny_run):
    from milpreach import systems

    X = systems.dubins_car().X
    for e in tiny_run.episodes:
        assert e.solver_iterations.shape == (e.job.steps,)
        assert np.all(e.solver_iterations >= 1)  # every step here is an IPOPT solve
        if e.job.env == "dubins" and e.job.plant == "nndm":
            lower, upper = np.asarray(X.lower), np.asarray(X.upper)
            want = float(np.min(np.minimum(e.states[1:] - lower, upper - e.states[1:])))
            assert e.boundary_margin == pytest.approx(want)
            assert (e.boundary_margin < 0) == (e.violations > 0)


def test_run_all_summary_lists_cells_and_claims(tiny_run):
    text = tiny_run.summary()
    assert "table1-pendulum" in text and "paper's qualitative claims" in text
    assert len(tiny_run.checks) >= 4


def test_same_numbers_with_a_thread_pool(tiny_run, tmp_path):
    from milpreach.experiments import run_all

    with ThreadPoolExecutor(2) as pool:
        threads = run_all(tmp_path / "threads", executor=pool, progress=False, config=tiny_config())
    _assert_same_up_to_solver_tolerance(threads, tiny_run)


@pytest.mark.slow
def test_same_numbers_with_the_default_process_pool(tiny_run, tmp_path):
    from milpreach.experiments import run_all

    procs = run_all(tmp_path / "procs", workers=2, progress=False, config=tiny_config())
    assert _episode_numbers(procs) == _episode_numbers(tiny_run)


@pytest.mark.slow
def test_same_numbers_with_a_dask_client(tiny_run, tmp_path):
    distributed = pytest.importorskip("distributed")
    from milpreach.experiments import run_all

    cluster = distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=False, dashboard_address=None)
    with cluster, distributed.Client(cluster) as client:
        got = run_all(tmp_path / "dask", executor=client.get_executor(), progress=False, config=tiny_config())
    _assert_same_up_to_solver_tolerance(got, tiny_run)


def test_ties_pass_and_missing_sets_fail_with_the_reason():
    rows = [
        synthetic_row(method="tube", cost=0.5, error=0.4, set_area=float("nan"), fallback_steps=10),
        synthetic_row(method="reach", cost=0.5 * (1 + 1e-9), error=0.4, set_area=0.01),
    ]
    claims = _claims(rows)
    cost = claims["table1/pendulum/eps=0.1: reach cost <= tube cost"]
    assert cost.passed and cost.detail.endswith("(tie: relative difference +1.0e-09)")
    area = claims["table1/pendulum/eps=0.1: reach set area <= tube set area"]
    assert not area.passed
    assert area.detail == "reach 0.01 vs tube nan (10/10 steps fell back) (no value to compare)"
