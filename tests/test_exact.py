"""Exact reachability by MILP: inside every relaxed box, equal to an independent enumeration,
sound under time limits, every solution re-checked against NNDM.rollout."""

from __future__ import annotations

import re
from dataclasses import replace

import numpy as np
import pytest
from conftest import random_network
from test_encoders import pattern_extremes, tiny_case

import milpreach.analysis.exact as exact_module
from milpreach.analysis.exact import reach_exact
from milpreach.analysis.verify import check_exact_hull, recheck_solution
from milpreach.bounds.reach import REACH_METHODS, ReachResult, control_boxes, reach, reach_boxes
from milpreach.core.errors import SolverError, ValidationError
from milpreach.core.network import ReLUNetwork
from milpreach.core.nndm import NNDM
from milpreach.core.sets import Box
from milpreach.encoders import encode
from milpreach.solvers import SolveStatus, solve_milp


def three_layer_case(seed: int, horizon: int, nx: int = 2, nu: int = 1) -> tuple[NNDM, Box, np.ndarray, float]:
    """A random NNDM with three affine layers (two hidden ReLU layers of 6)."""
    rng = np.random.default_rng(seed)
    net = random_network(rng, [nx + nu, 6, 6, nx], scale=1.3)
    dyn = NNDM(net, nx, dt=0.2)
    x0 = Box.linf(rng.normal(size=nx) * 0.5, rng.uniform(0.05, 0.3, size=nx))
    return dyn, x0, rng.normal(size=(horizon, nu)) * 0.5, 0.3


def hard_case() -> tuple[NNDM, Box, list[Box]]:
    """Two hidden layers of 32 with small biases: all 64 neurons unstable, MILPs take many seconds."""
    rng = np.random.default_rng(1)
    widths = [3, 32, 32, 2]
    W = [rng.normal(size=(widths[i + 1], widths[i])) / np.sqrt(widths[i]) for i in range(3)]
    b = [rng.normal(size=widths[i + 1]) * 0.1 for i in range(3)]
    return NNDM(ReLUNetwork(W, b), 2, 0.1), Box([-0.2, -0.2], [0.2, 0.2]), [Box([-1.0], [1.0])]


# ---------------------------------------------------------------------- invariant 1
@pytest.mark.parametrize(("seed", "horizon"), [(0, 2), (1, 3), (2, 4), (3, 3)])
def test_exact_hull_inside_every_relaxed_box(seed: int, horizon: int) -> None:
    dyn, x0, us, eps = three_layer_case(seed, horizon)
    check = check_exact_hull(dyn, x0, us, eps, samples=2000, seed=seed)
    assert check.passed, check.detail
    ex = check.data["exact"]
    assert ex.sound and ex.info["exact"] and ex.method == "exact" and ex.bounds is None
    for method in ("ibp", "per-step", "recursion", "unrolled"):
        rel = check.data["relaxed"][method]
        for k in range(horizon):
            assert rel.boxes[k].contains_box(ex.boxes[k], tol=1e-6)
    # the exact hull is attained: the re-simulated optimal trajectories span it
    for k in range(horizon):
        inner = ex.info["inner_boxes"][k]
        assert ex.boxes[k].contains_box(inner, tol=1e-9)
        np.testing.assert_allclose(inner.lower, ex.boxes[k].lower, atol=1e-5)
        np.testing.assert_allclose(inner.upper, ex.boxes[k].upper, atol=1e-5)


@pytest.mark.parametrize(("seed", "horizon"), [(10, 2), (11, 3)])
def test_condensed_full_and_highs_mip_give_the_same_hull(seed: int, horizon: int) -> None:
    """The default path (condensed model, ideal rows, own branch and bound) against the full
    encoding solved by HiGHS's MIP with no ideal rows: independent models and solvers."""
    dyn, x0, us, eps = three_layer_case(seed, horizon)
    controls = control_boxes(dyn, us, eps)
    fast = reach_exact(dyn, x0, controls, mip_rel_gap=1e-9, mip_abs_gap=1e-9)
    full = reach_exact(dyn, x0, controls, condensed=False, milp_method="mip", mip_rel_gap=1e-9, mip_abs_gap=1e-9)
    plain = reach_exact(dyn, x0, controls, ideal_inputs=0, mip_rel_gap=1e-9, mip_abs_gap=1e-9)
    assert fast.info["exact"] and full.info["exact"] and plain.info["exact"]
    assert fast.info["condensed"] and not full.info["condensed"]
    assert fast.info["encoding"].n_binaries == full.info["encoding"].n_binaries
    for a, b, c in zip(fast.boxes, full.boxes, plain.boxes, strict=True):
        np.testing.assert_allclose(a.lower, b.lower, atol=1e-6)
        np.testing.assert_allclose(a.upper, b.upper, atol=1e-6)
        np.testing.assert_allclose(a.lower, c.lower, atol=1e-6)
        np.testing.assert_allclose(a.upper, c.upper, atol=1e-6)
    assert fast.info["recheck_error"] <= 1e-6


def test_exact_hull_check_catches_a_box_that_is_too_small(monkeypatch: pytest.MonkeyPatch) -> None:
    def shrunk(dyn: NNDM, x0: Box, controls: list[Box]) -> ReachResult:
        good = REACH_METHODS["recursion"](dyn, x0, controls)
        boxes = tuple(Box(b.center - 0.5 * b.radius, b.center + 0.5 * b.radius) for b in good.boxes)
        return replace(good, boxes=boxes)

    monkeypatch.setitem(REACH_METHODS, "shrunk", shrunk)
    dyn, x0, us, eps = three_layer_case(4, 2)
    check = check_exact_hull(dyn, x0, us, eps, methods=("recursion", "shrunk"), samples=200)
    assert not check.passed
    assert check.detail.startswith("shrunk is smaller than the exact hull by")
    assert check.data["box_excess"]["recursion"] <= check.data["tol"]


@pytest.mark.parametrize(("seed", "hidden", "horizon"), [(20, [2, 1], 2), (21, [3], 2), (22, [2, 2, 2], 1)])
def test_exact_equals_pattern_enumeration(seed: int, hidden: list[int], horizon: int) -> None:
    dyn, x0, controls = tiny_case(seed, hidden, horizon)
    res = reach_boxes(dyn, x0, controls, method="exact")
    lo, hi = pattern_extremes(dyn, x0, controls)
    assert res.info["exact"]
    for k in range(horizon):
        np.testing.assert_allclose(res.boxes[k].lower, lo[k], atol=1e-6)
        np.testing.assert_allclose(res.boxes[k].upper, hi[k], atol=1e-6)


def test_witnesses_reach_the_inner_boxes() -> None:
    dyn, x0, us, eps = three_layer_case(5, 3)
    res = reach(dyn, x0, us, eps, method="exact")
    controls = control_boxes(dyn, us, eps)
    for (k, j, sense), (w_x0, w_u) in res.info["witnesses"].items():
        assert x0.contains(w_x0, tol=1e-9)
        assert all(c.contains(u, tol=1e-9) for c, u in zip(controls, w_u, strict=True))
        reached = dyn.rollout(w_x0, w_u)[k, j]
        inner = res.info["inner_boxes"][k - 1]
        assert reached == pytest.approx(inner.lower[j] if sense == "min" else inner.upper[j], abs=1e-12)
    assert res.info["n_milps"] == 2 * 2 * 3 and res.info["recheck_error"] <= 1e-6
    assert res.info["status"].shape == (3, 2, 2)


def test_warm_start_and_bounds_do_not_change_the_hull() -> None:
    dyn, x0, us, eps = three_layer_case(6, 2)
    controls = control_boxes(dyn, us, eps)
    base = reach_exact(dyn, x0, controls)
    for kw in ({"warm_start": False}, {"bounds": "obbt"}):
        other = reach_exact(dyn, x0, controls, **kw)
        for a, b in zip(base.boxes, other.boxes, strict=True):
            np.testing.assert_allclose(a.lower, b.lower, atol=1e-6)
            np.testing.assert_allclose(a.upper, b.upper, atol=1e-6)


def test_shipped_pendulum_one_step_at_eps_1() -> None:
    from milpreach.systems import pendulum

    pend = pendulum()
    x, us = np.array([0.5, 0.3]), np.array([[0.5]])
    res = reach(pend.dyn, x, us, 1.0, method="exact")
    rec = reach(pend.dyn, x, us, 1.0, method="recursion")
    assert res.info["exact"] and res.sound
    assert rec.boxes[0].contains_box(res.boxes[0], tol=1e-7)
    samples = pend.dyn.step(np.broadcast_to(x, (2001, 2)), np.linspace(-0.5, 1.5, 2001)[:, None])
    assert res.boxes[0].contains(samples, tol=1e-7).all()


# ---------------------------------------------------------------------- limits
def test_time_limit_builds_the_box_from_dual_bounds() -> None:
    dyn, x0, controls = hard_case()
    res = reach_exact(dyn, x0, controls, time_limit=0.05)
    statuses = set(res.info["status"].ravel())
    assert SolveStatus.TIME_LIMIT in statuses
    assert res.info["exact"] is False and res.sound and res.info["basis"] == "dual_bound"
    box = res.boxes[0]
    rec = reach_boxes(dyn, x0, controls, method="recursion").boxes[0]
    per = reach_boxes(dyn, x0, controls, method="per-step").boxes[0]
    assert rec.contains_box(box, tol=1e-9) and per.contains_box(box, tol=1e-9)  # never looser than relaxed
    rng = np.random.default_rng(0)
    X = dyn.step(x0.sample(20_000, rng), controls[0].sample(20_000, rng))
    assert box.contains(X, tol=1e-9).all()  # still sound
    if res.info["inner_boxes"] is not None:
        assert box.contains_box(res.info["inner_boxes"][0], tol=1e-9)


def test_node_limit_is_sound_too() -> None:
    # hidden layers of 12 with small biases: 24 unstable neurons, every MILP needs tens of nodes
    rng = np.random.default_rng(0)
    widths = [3, 12, 12, 2]
    W = [rng.normal(size=(widths[i + 1], widths[i])) / np.sqrt(widths[i]) for i in range(3)]
    b = [rng.normal(size=widths[i + 1]) * 0.1 for i in range(3)]
    dyn = NNDM(ReLUNetwork(W, b), 2, 0.1)
    x0, controls = Box([-0.2, -0.2], [0.2, 0.2]), [Box([-1.0], [1.0])]
    res = reach_exact(dyn, x0, controls, node_limit=1, time_limit=2.0)
    assert not res.info["exact"] and res.sound
    assert SolveStatus.NODE_LIMIT in set(res.info["status"].ravel())
    rng = np.random.default_rng(1)
    X = dyn.step(x0.sample(20_000, rng), controls[0].sample(20_000, rng))
    assert res.boxes[0].contains(X, tol=1e-9).all()


# ---------------------------------------------------------------------- invariant 4: re-checks
@pytest.mark.parametrize("condensed", [True, False])
def test_a_solution_that_does_not_resimulate_raises(monkeypatch: pytest.MonkeyPatch, condensed: bool) -> None:
    dyn, x0, us, eps = three_layer_case(7, 2)
    name = "condense" if condensed else "encode"
    real = getattr(exact_module, name)

    def wrong(d: NNDM, *args: object, **kwargs: object):  # type: ignore[no-untyped-def]
        enc = real(NNDM(d.net, d.state_dim, dt=2 * d.dt), *args, **kwargs)  # type: ignore[arg-type]
        return replace(enc, dyn=d)  # the model now disagrees with the dynamics it claims

    monkeypatch.setattr(exact_module, name, wrong)
    with pytest.raises(SolverError, match=re.escape("the MILP solution does not re-simulate: encoded x_")):
        reach(dyn, x0, us, eps, method="exact", condensed=condensed)
    assert reach(dyn, x0, us, eps, method="exact", recheck=False, condensed=condensed).sound  # nothing checked


def test_a_condensed_solution_off_the_rows_raises() -> None:
    dyn, x0, us, eps = three_layer_case(7, 1)
    ce = exact_module.condense(dyn, 1, x0, control_boxes(dyn, us, eps))
    y = ce.assignment(x0.center, us)
    exact_module.check_condensed_solution(ce, y)  # a forward pass is a feasible point
    bent = np.array(y)
    bent[ce.z_cols[0]] += 0.5  # the ReLU output no longer matches its pre-activation
    with pytest.raises(SolverError, match=re.escape("the MILP solution violates the condensed encoding by")):
        exact_module.check_condensed_solution(ce, bent, simulated=ce.states(bent))


def test_recheck_solution_invariant() -> None:
    dyn, x0, us, eps = three_layer_case(8, 2)
    enc = encode(dyn, 2, x0, control_boxes(dyn, us, eps))
    res = solve_milp(enc.model, objective=enc.state_objective(2, 1), sense="max").require_optimal()
    ok = recheck_solution(enc, res)
    assert ok.passed and ok.data["state_error"] <= 1e-6, ok.detail
    bent = np.array(res.x)
    bent[enc.map.columns("x", 2)[1]] += 1e-3
    bad = recheck_solution(enc, bent)
    assert not bad.passed and bad.data["state_error"] >= 1e-3 / 2
    assert "differ from the encoded ones by" in bad.detail
    col = enc.map.columns("x", 2)[0]
    beyond = np.zeros((1, enc.model.n_cols))
    beyond[0, col] = 1.0  # x_2[0] above its sound upper bound: infeasible
    infeasible = enc.model.with_rows(beyond, [enc.model.col_upper[col] + 1.0], [np.inf])
    nothing = recheck_solution(enc, solve_milp(infeasible))
    assert not nothing.passed and nothing.detail == "the result has no solution to re-check."


# ---------------------------------------------------------------------- arguments
def test_exact_arguments() -> None:
    dyn, x0, us, eps = three_layer_case(9, 1)
    controls = control_boxes(dyn, us, eps)
    msg = "`controls` must be a sequence of Box, one per step; got a single Box. Pass [box] * horizon."
    with pytest.raises(ValidationError, match=re.escape(msg)):
        reach_exact(dyn, x0, controls[0])  # type: ignore[arg-type]
    with pytest.raises(ValidationError, match=re.escape("`time_limit` must be a finite number > 0; got -1.")):
        reach_exact(dyn, x0, controls, time_limit=-1)
    with pytest.raises(ValidationError, match=re.escape("`mip_rel_gap` must be a finite number >= 0; got -0.5.")):
        reach_exact(dyn, x0, controls, mip_rel_gap=-0.5)
    with pytest.raises(TypeError):
        reach(dyn, x0, us, eps, method="exact", time_limt=1.0)
    with pytest.raises(ValidationError, match=re.escape("`options` holds 'bogus', which is not a HiGHS option")):
        reach_exact(dyn, x0, controls, options={"bogus": 1})


@pytest.mark.slow
def test_dubins_three_step_hull_with_unrolled_bounds_is_sound():
    """Regression (benchmarks, 2026-12-12): one of these 18 MILPs ended in HiGHS kSolveError;
    its meaningless dual bound (0) became the box's upper bound and sampled trajectories left it.
    """
    from milpreach.systems import dubins_car

    dyn = dubins_car().dyn
    x0, us, eps = np.array([0.2, -0.3, 0.5]), np.tile([1.0, 0.0], (3, 1)), 1.0
    tight = {"mip_feasibility_tolerance": 1e-9, "primal_feasibility_tolerance": 1e-9}
    r = reach(
        dyn, x0, us, eps, method="exact", bounds="unrolled", time_limit=60,
        mip_rel_gap=1e-9, mip_abs_gap=1e-9, options=tight,
    )  # fmt: skip
    rng = np.random.default_rng(0)
    ws = rng.uniform(-eps, eps, (20_000, 3, 2))
    traj = dyn.rollout(np.tile(x0, (20_000, 1)), np.broadcast_to(us, ws.shape), ws)
    for k, box in enumerate(r.boxes, start=1):
        assert box.contains(traj[:, k], tol=1e-7).all()
