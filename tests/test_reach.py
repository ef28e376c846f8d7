"""Multi-step reach: every method against the reference, soundness, inclusions, bad input."""

from __future__ import annotations

import re

import numpy as np
import pytest
from conftest import ReachCase, random_network, random_reach_case
from hypothesis import given, settings
from hypothesis import strategies as st
from reference_crown import (
    lifted_preactivations_from_graph,
    ref_reach_ibp,
    ref_reach_per_step,
    ref_reach_recursion,
    ref_reach_unrolled,
    ref_stepwise_pre,
)

from milpreach.bounds.linear import LinearBounds
from milpreach.bounds.reach import ReachResult, control_boxes, reach, reach_boxes, recursion_bounds
from milpreach.bounds.unrolled import graph_crown, graph_crown_preactivations, reach_unrolled
from milpreach.core.errors import ShapeError, ValidationError
from milpreach.core.graph import build_graph
from milpreach.core.nndm import NNDM
from milpreach.core.sets import Box

TOL = 1e-9
RELAXED = ("ibp", "per-step", "recursion", "unrolled")


def outside(inner: Box, outer: Box) -> float:
    """How far ``inner`` sticks out of ``outer`` (<= 0 when contained)."""
    return float(max((outer.lower - inner.lower).max(), (inner.upper - outer.upper).max()))


def scale_of(box: Box) -> float:
    return max(1.0, float(np.abs(np.concatenate([box.lower, box.upper])).max()))


def all_reach(case: ReachCase, methods=RELAXED, **options) -> dict[str, ReachResult]:
    return {m: reach(case.dyn, case.x0, case.us, case.eps, method=m) for m in methods}


def sample_trajectories(case: ReachCase, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Initial states and applied controls, shapes (n, n_x) and (n, k, n_u): uniform + corners."""
    k, nu = case.us.shape
    x0 = case.x0.sample(n, rng)
    U = case.us + case.eps * rng.uniform(-1.0, 1.0, size=(n, k, nu))
    m = max(1, n // 4)  # a quarter of the samples at random corners of every box
    verts = case.x0.vertices()
    x0[:m] = verts[rng.integers(0, len(verts), size=m)]
    U[:m] = case.us + case.eps * rng.choice([-1.0, 1.0], size=(m, k, nu))
    return x0, U


def check_sound(case: ReachCase, results: dict[str, ReachResult], n: int, seed: int) -> int:
    """Every sampled x_k in every box and between every method's linear bounds; returns #points."""
    rng = np.random.default_rng(seed)
    x0, U = sample_trajectories(case, n, rng)
    traj = case.dyn.rollout(x0, U)
    k = case.us.shape[0]
    for name, res in results.items():
        for step in range(1, k + 1):
            X = traj[:, step]
            box = res.boxes[step - 1]
            tol = TOL * scale_of(box)
            assert box.contains(X, tol=tol).all(), (name, step, float(np.max(np.maximum(box.lower - X, X - box.upper))))
            Z = np.concatenate([x0, U[:, :step].reshape(n, -1)], axis=1)
            lo, hi = res.bounds[step - 1].evaluate(Z)
            assert np.all(lo <= X + tol), (name, step, float((lo - X).max()))
            assert np.all(hi + tol >= X), (name, step, float((X - hi).max()))
    return n * k


def ref_args(case: ReachCase):
    ctrl = control_boxes(case.dyn, case.us, case.eps)
    net = case.dyn.net
    return (
        net.weights,
        net.biases,
        case.dyn.state_dim,
        case.dyn.dt,
        case.x0.lower,
        case.x0.upper,
        [(U.lower, U.upper) for U in ctrl],
    )


# ---------------------------------------------------------------------- against the reference
REF_CASES = [
    dict(nx=1, nu=1, hidden=[4], horizon=4),
    dict(nx=2, nu=1, hidden=[6, 5], horizon=3),
    dict(nx=2, nu=2, hidden=[5, 4, 3], horizon=3),
    dict(nx=3, nu=1, hidden=[4, 4, 4, 4], horizon=2),
    dict(nx=2, nu=1, hidden=[16], horizon=5),
]


@pytest.mark.parametrize("spec", REF_CASES, ids=lambda s: f"nx{s['nx']}-h{len(s['hidden'])}-N{s['horizon']}")
@pytest.mark.parametrize("seed", [1, 2])
def test_ibp_per_step_recursion_match_reference(spec, seed):
    case = random_reach_case(seed, **spec)
    res = all_reach(case, ("ibp", "per-step", "recursion"))
    args = ref_args(case)
    expected = {
        "ibp": ref_reach_ibp(*args),
        "per-step": ref_reach_per_step(*args),
    }
    rec = ref_reach_recursion(*args)
    expected["recursion"] = rec.boxes
    for name, boxes in expected.items():
        for got, (lo, hi) in zip(res[name].boxes, boxes):
            np.testing.assert_allclose(got.lower, lo, rtol=0, atol=TOL, err_msg=name)
            np.testing.assert_allclose(got.upper, hi, rtol=0, atol=TOL, err_msg=name)
    # Theorem 1's weights themselves, not only their concretization
    for k, lb in enumerate(res["recursion"].bounds):
        np.testing.assert_allclose(lb.lower_A, rec.W_lo[k], rtol=0, atol=TOL)
        np.testing.assert_allclose(lb.upper_A, rec.W_up[k], rtol=0, atol=TOL)
        np.testing.assert_allclose(lb.lower_b, rec.b_lo[k], rtol=0, atol=TOL)
        np.testing.assert_allclose(lb.upper_b, rec.b_up[k], rtol=0, atol=TOL)
    for j, S in enumerate(res["recursion"].step_bounds):
        np.testing.assert_allclose(S.lower_A, rec.steps[j].lower_A, rtol=0, atol=TOL)
        np.testing.assert_allclose(S.upper_b, rec.steps[j].upper_b, rtol=0, atol=TOL)


UNROLLED_REF_CASES = [
    dict(nx=1, nu=1, hidden=[5], horizon=3),
    dict(nx=2, nu=1, hidden=[6, 4], horizon=3),
    dict(nx=2, nu=2, hidden=[4, 4, 3], horizon=2),
]


@pytest.mark.parametrize("spec", UNROLLED_REF_CASES, ids=lambda s: f"nx{s['nx']}-h{len(s['hidden'])}")
@pytest.mark.parametrize("seed", [3, 4])
def test_unrolled_oneshot_matches_lifted_reference(spec, seed):
    # Reference: the whole horizon lowered into one plain ReLU network, bounded by the
    # loop-based reference CROWN.
    case = random_reach_case(seed, **spec)
    res = reach(case.dyn, case.x0, case.us, case.eps, method="unrolled", mode="oneshot")
    ref = ref_reach_unrolled(*ref_args(case))
    for lb, box, r in zip(res.bounds, res.boxes, ref):
        np.testing.assert_allclose(lb.lower_A, r.lower_A, rtol=0, atol=TOL)
        np.testing.assert_allclose(lb.upper_A, r.upper_A, rtol=0, atol=TOL)
        np.testing.assert_allclose(lb.lower_b, r.lower_b, rtol=0, atol=TOL)
        np.testing.assert_allclose(lb.upper_b, r.upper_b, rtol=0, atol=TOL)
        np.testing.assert_allclose(box.lower, r.lower, rtol=0, atol=TOL)
        np.testing.assert_allclose(box.upper, r.upper, rtol=0, atol=TOL)
    # the pre-activation bounds (the MILP's big-M constants): z-rows of the lifted layers
    n_hidden = case.dyn.net.n_layers - 1
    pre = res.info["preactivations"]
    nodes = [(i, layer) for i in range(len(case.us)) for layer in range(n_hidden)]
    for (i, layer), lifted in zip(nodes, ref[-1].pre):
        z = pre["z", i, layer]
        np.testing.assert_allclose(z.lower, lifted[0][: z.dim], rtol=0, atol=TOL)
        np.testing.assert_allclose(z.upper, lifted[1][: z.dim], rtol=0, atol=TOL)


@pytest.mark.parametrize("seed", [129, 646, 5])
def test_unrolled_guarded_matches_reference(seed):
    # Seeds 129 and 646 are cases where the candidates differ (see the counterexample tests).
    case = random_reach_case(seed)
    args = ref_args(case)
    nx, nu = case.dyn.state_dim, case.dyn.control_dim
    n_hidden = case.dyn.net.n_layers - 1
    candidates = [ref_reach_unrolled(*args)]
    for boxes in (ref_reach_recursion(*args).boxes, ref_reach_per_step(*args)):
        pre = ref_stepwise_pre(*args, boxes)
        override = [lifted_preactivations_from_graph(pre, n_hidden, nx, nu, k) for k in range(1, len(case.us) + 1)]
        candidates.append(ref_reach_unrolled(*args, pre_override=override))
    res = reach(case.dyn, case.x0, case.us, case.eps, method="unrolled")
    for k, box in enumerate(res.boxes):
        np.testing.assert_allclose(box.lower, np.max([c[k].lower for c in candidates], axis=0), rtol=0, atol=TOL)
        np.testing.assert_allclose(box.upper, np.min([c[k].upper for c in candidates], axis=0), rtol=0, atol=TOL)


@pytest.mark.parametrize("seed", range(6))
def test_horizon_one_unrolled_equals_recursion_equals_per_step(seed):
    case = random_reach_case(seed, horizon=1)
    res = all_reach(case, ("per-step", "recursion", "unrolled"))
    oneshot = reach(case.dyn, case.x0, case.us, case.eps, method="unrolled", mode="oneshot")
    ref = res["per-step"].step_bounds[0]
    for r in (res["recursion"], res["unrolled"], oneshot):
        np.testing.assert_allclose(r.bounds[0].lower_A, ref.lower_A, rtol=0, atol=1e-12)
        np.testing.assert_allclose(r.bounds[0].upper_A, ref.upper_A, rtol=0, atol=1e-12)
        np.testing.assert_allclose(r.boxes[0].lower, ref.box().lower, rtol=0, atol=1e-12)
        np.testing.assert_allclose(r.boxes[0].upper, ref.box().upper, rtol=0, atol=1e-12)


def test_identity_nndm_by_hand(identity_nndm):
    # x+ = 1.5 x from [-1, 2]: IBP is exact, one-step CROWN is [-2, 3] (see the fixture).
    res = {m: reach(identity_nndm, Box([-1.0], [2.0]), [[0.0]], 0.1, method=m) for m in RELAXED}
    np.testing.assert_allclose([res["ibp"].boxes[0].lower[0], res["ibp"].boxes[0].upper[0]], [-1.5, 3.0], atol=1e-14)
    for m in ("per-step", "recursion", "unrolled"):
        box = res[m].boxes[0]
        np.testing.assert_allclose([box.lower[0], box.upper[0]], [-2.0, 3.0], atol=1e-14)
        # per-step keeps its one-step bound in step_bounds (its `bounds` are the constant box)
        lin = res[m].step_bounds[0] if m == "per-step" else res[m].bounds[0]
        np.testing.assert_allclose(lin.lower_A, [[5 / 3, 0.0]], atol=1e-14)
        np.testing.assert_allclose(lin.lower_b, [-1 / 3], atol=1e-14)
        np.testing.assert_allclose(lin.upper_A, [[4 / 3, 0.0]], atol=1e-14)
        np.testing.assert_allclose(lin.upper_b, [1 / 3], atol=1e-14)
    # so "ibp ⊇ per-step" is not a theorem: here per-step sticks out of the IBP box
    assert outside(res["per-step"].boxes[0], res["ibp"].boxes[0]) > 0.4


# ---------------------------------------------------------------------- inclusions
def test_inclusion_chain_on_random_nndms():
    # Theorems (with the guarded rule): unrolled ⊆ recursion, unrolled ⊆ per-step,
    # unrolled ⊆ pure one-shot. recursion ⊆ per-step is NOT a theorem (CROWN is not
    # monotone in its input box); it is checked empirically: rare, never gross.
    steps, rec_out = 0, []
    for seed in range(150):
        case = random_reach_case(seed)
        res = all_reach(case, ("per-step", "recursion", "unrolled"))
        oneshot_boxes = res["unrolled"].info["oneshot_boxes"]
        for k in range(len(case.us)):
            steps += 1
            u, r, p = (res[m].boxes[k] for m in ("unrolled", "recursion", "per-step"))
            tol = TOL * max(scale_of(p), scale_of(r))
            assert outside(u, r) <= tol, ("unrolled in recursion", seed, k)
            assert outside(u, p) <= tol, ("unrolled in per-step", seed, k)
            assert outside(u, oneshot_boxes[k]) <= tol, ("guarded in oneshot", seed, k)
            if outside(r, p) > tol:
                rec_out.append((seed, k))
    assert len(rec_out) <= 0.02 * steps, rec_out


def test_recursion_over_per_step_bounds_is_inside_per_step():
    # The theorem behind "recursion ⊆ per-step": Theorem 1 applied to per-step's own
    # one-step bounds is never looser than concretizing them step by step.
    for seed in range(100):
        case = random_reach_case(seed)
        ps = reach(case.dyn, case.x0, case.us, case.eps, method="per-step")
        ctrl = control_boxes(case.dyn, case.us, case.eps)
        for k in range(1, len(case.us) + 1):
            W_lo, b_lo, W_up, b_up = recursion_bounds(ps.step_bounds[:k], case.dyn.state_dim)
            lin = LinearBounds(W_lo[0], b_lo[0], W_up[0], b_up[0], Box.product(case.x0, *ctrl[:k]))
            assert outside(lin.box(), ps.boxes[k - 1]) <= TOL * scale_of(ps.boxes[k - 1]), (seed, k)


def test_recursion_is_not_always_inside_per_step():
    # Counterexample (random_reach_case(85), net 4-5-5-5-3, horizon 4): at step 3 the
    # recursion's upper bound of x_3[0] is 44.4, per-step's 18.9; the recursion's tighter
    # box R_2 flips the adaptive lower slope of neuron 4 of the last hidden layer.
    case = random_reach_case(85)
    res = all_reach(case, ("per-step", "recursion", "unrolled"))
    assert res["recursion"].boxes[2].upper[0] > res["per-step"].boxes[2].upper[0] + 20.0
    assert outside(res["unrolled"].boxes[2], res["per-step"].boxes[2]) <= 0.0


@pytest.mark.parametrize("method", ["recursion", "per-step"])
def test_oneshot_with_stepwise_relaxations_is_never_looser_than_that_method(method):
    # The claim the guarded mode rests on: with a method's relaxations, one
    # back-substitution through the graph is never looser than that method.
    for seed in range(100):
        case = random_reach_case(seed)
        res = reach(case.dyn, case.x0, case.us, case.eps, method="unrolled")
        other = reach(case.dyn, case.x0, case.us, case.eps, method=method)
        graph = res.info["graph"]
        inputs = graph.input_boxes(case.x0, control_boxes(case.dyn, case.us, case.eps))
        for k in range(1, len(case.us) + 1):
            gb = graph_crown(graph, inputs, graph.state(k), res.info[f"{method}_preactivations"])
            box = gb.box(inputs)
            assert outside(box, other.boxes[k - 1]) <= TOL * scale_of(other.boxes[k - 1]), (seed, k)


def test_oneshot_looser_than_recursion_through_an_adaptive_slope_flip():
    # Counterexample (random_reach_case(129), net 3-3-2, horizon 4): every one-shot
    # pre-activation bound is inside the recursion's, yet neuron 2 of ("z", 3, 0) has
    # [-8.35, 9.92] in the recursion (lower slope 1) and [-5.42, 5.12] in the one-shot
    # pass (lower slope 0); the pure one-shot upper bound of x_4[1] is then about 0.52
    # looser than the recursion's. The guarded default is not.
    case = random_reach_case(129)
    guarded = reach(case.dyn, case.x0, case.us, case.eps, method="unrolled")
    oneshot = reach(case.dyn, case.x0, case.us, case.eps, method="unrolled", mode="oneshot")
    rec = reach(case.dyn, case.x0, case.us, case.eps, method="recursion")
    pre, rec_pre = oneshot.info["preactivations"], guarded.info["recursion_preactivations"]
    assert all(outside(pre[z], rec_pre[z]) <= 1e-12 for z in pre)
    z_one, z_rec = pre["z", 3, 0], rec_pre["z", 3, 0]
    assert z_rec.upper[2] > -z_rec.lower[2] and z_one.upper[2] < -z_one.lower[2]
    assert oneshot.boxes[3].upper[1] > rec.boxes[3].upper[1] + 0.5
    assert outside(guarded.boxes[3], rec.boxes[3]) <= 0.0
    assert guarded.info["rows_from"][3]["recursion"] == (0, 1)
    assert guarded.info["rows_from"][0] == {"recursion": (0, 0), "per-step": (0, 0)}
    assert oneshot.info["intersected"] is False and guarded.info["intersected"] is True
    assert "rows_from" not in oneshot.info


def test_strict_inclusions_exist():
    # unrolled ⊊ recursion ⊊ per-step, with margins far above rounding
    case = random_reach_case(4)
    assert case.us.shape[0] >= 3
    res = all_reach(case, ("per-step", "recursion", "unrolled"))
    vol = {m: res[m].boxes[-1].volume() for m in res}
    assert vol["unrolled"] < 0.95 * vol["recursion"] < 0.95**2 * vol["per-step"]
    assert outside(res["unrolled"].boxes[-1], res["recursion"].boxes[-1]) < -1e-6
    assert outside(res["recursion"].boxes[-1], res["per-step"].boxes[-1]) < -1e-6


# ---------------------------------------------------------------------- soundness by sampling
@pytest.mark.parametrize("seed", range(24))
def test_every_method_sound_by_sampling(seed):
    case = random_reach_case(500 + seed)
    results = all_reach(case)
    results["unrolled-oneshot"] = reach(case.dyn, case.x0, case.us, case.eps, method="unrolled", mode="oneshot")
    points = check_sound(case, results, 12_000, seed)
    assert points >= 12_000


@settings(max_examples=40, derandomize=True, deadline=None, database=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    nx=st.integers(1, 3),
    nu=st.integers(1, 2),
    hidden=st.lists(st.integers(1, 6), min_size=1, max_size=3),
    horizon=st.integers(1, 4),
    eps=st.floats(0.0, 1.0),
    radius=st.floats(0.0, 1.0),
    dt=st.floats(0.01, 1.0),
)
def test_property_sound_and_ordered(seed, nx, nu, hidden, horizon, eps, radius, dt):
    rng = np.random.default_rng(seed)
    dyn = NNDM(random_network(rng, [nx + nu, *hidden, nx], scale=1.5), nx, dt=dt)
    case = ReachCase(dyn, Box.linf(rng.normal(size=nx), radius), rng.normal(size=(horizon, nu)), eps)
    results = all_reach(case)
    check_sound(case, results, 400, seed % 1000)
    for k in range(horizon):
        u, r, p = (results[m].boxes[k] for m in ("unrolled", "recursion", "per-step"))
        assert outside(u, r) <= TOL * scale_of(r)
        assert outside(u, p) <= TOL * scale_of(p)


def test_graph_preactivations_sound_by_sampling():
    case = random_reach_case(7, nx=2, nu=1, hidden=[8, 8], horizon=4)
    ctrl = control_boxes(case.dyn, case.us, case.eps)
    graph = build_graph(case.dyn, len(ctrl))
    inputs = graph.input_boxes(case.x0, ctrl)
    pre = graph_crown_preactivations(graph, inputs)
    assert set(pre) == {graph.relu_input(a) for a in graph.relu_nodes}
    rng = np.random.default_rng(7)
    values = {p: box.sample(20_000, rng) for p, box in inputs.items()}
    out = graph.evaluate(values)
    ibp = graph.interval_bounds(inputs)
    for z, box in pre.items():
        assert box.contains(out[z], tol=TOL * scale_of(box)).all(), z
        # CROWN bounds are finite and never wider than IBP at the first layer of step 0
    np.testing.assert_allclose(pre["z", 0, 0].lower, ibp["z", 0, 0].lower, rtol=0, atol=1e-12)
    np.testing.assert_allclose(pre["z", 0, 0].upper, ibp["z", 0, 0].upper, rtol=0, atol=1e-12)


def test_graph_crown_of_any_node_is_sound():
    case = random_reach_case(8, nx=2, nu=2, hidden=[6, 6], horizon=3)
    ctrl = control_boxes(case.dyn, case.us, case.eps)
    graph = build_graph(case.dyn, len(ctrl))
    inputs = graph.input_boxes(case.x0, ctrl, eps=0.05)  # w_i genuinely ranging here
    rng = np.random.default_rng(8)
    values = {p: box.sample(5_000, rng) for p, box in inputs.items()}
    out = graph.evaluate(values)
    for node in (("a", 1, 1), ("z", 2, 0), graph.state(3), ("u", 1)):
        gb = graph_crown(graph, inputs, node)
        lo = gb.lower_b + sum(values[p] @ gb.lower_A[p].T for p in graph.inputs)
        hi = gb.upper_b + sum(values[p] @ gb.upper_A[p].T for p in graph.inputs)
        tol = TOL * max(1.0, float(np.abs(out[node]).max()))
        assert np.all(lo <= out[node] + tol) and np.all(out[node] <= hi + tol), node
        assert gb.box(inputs).contains(out[node], tol=tol).all(), node
    A_lo, _, A_up, _ = graph_crown(graph, inputs, ("u", 1))  # unpacks as a tuple
    np.testing.assert_array_equal(A_lo["u", 1], np.eye(2))
    np.testing.assert_array_equal(A_up["x", 0], np.zeros((2, 2)))


def test_unrolled_boxes_equal_graph_crown_boxes():
    case = random_reach_case(9, horizon=3)
    res = reach(case.dyn, case.x0, case.us, case.eps, method="unrolled", mode="oneshot")
    graph = res.info["graph"]
    inputs = graph.input_boxes(case.x0, control_boxes(case.dyn, case.us, case.eps))
    for k in range(1, 4):
        box = graph_crown(graph, inputs, graph.state(k)).box(inputs)
        np.testing.assert_allclose(box.lower, res.boxes[k - 1].lower, rtol=0, atol=1e-12)
        np.testing.assert_allclose(box.upper, res.boxes[k - 1].upper, rtol=0, atol=1e-12)


# ---------------------------------------------------------------------- batches
@pytest.mark.parametrize("method", [*RELAXED, "unrolled-oneshot"])
def test_batched_x0_equals_loop_of_single_calls(method):
    case = random_reach_case(10, nx=2, nu=1, hidden=[8, 8], horizon=3)
    rng = np.random.default_rng(10)
    batch = Box.linf(rng.normal(size=(6, 2)), rng.uniform(0.01, 0.4, size=(6, 2)))
    name, options = (method, {}) if method != "unrolled-oneshot" else ("unrolled", {"mode": "oneshot"})
    res = reach(case.dyn, batch, case.us, case.eps, method=name, **options)
    for i in range(6):
        single = reach(case.dyn, batch[i], case.us, case.eps, method=name, **options)
        for k in range(3):
            np.testing.assert_allclose(res.boxes[k].lower[i], single.boxes[k].lower, rtol=0, atol=1e-12)
            np.testing.assert_allclose(res.boxes[k].upper[i], single.boxes[k].upper, rtol=0, atol=1e-12)
            np.testing.assert_allclose(res.bounds[k].lower_A[i], single.bounds[k].lower_A, rtol=0, atol=1e-12)


def test_unrolled_result_shapes_and_info():
    case = random_reach_case(11, nx=2, nu=2, hidden=[5], horizon=3)
    res = reach(case.dyn, case.x0, case.us, case.eps, method="unrolled")
    assert res.method == "unrolled" and res.sound and res.horizon == 3
    for k, lb in enumerate(res.bounds, start=1):
        assert lb.lower_A.shape == (2, 2 + 2 * k) and lb.upper_b.shape == (2,)
        assert lb.domain.dim == 2 + 2 * k
        assert not lb.lower_A.flags.writeable
    assert res.info["mode"] == "guarded"
    assert len(res.info["rows_from"]) == 3
    assert set(res.info["preactivations"]) == {("z", i, 0) for i in range(3)}


# ---------------------------------------------------------------------- bad input
@pytest.fixture
def small_dyn(make_net):
    return NNDM(make_net(0, [3, 4, 2]), state_dim=2, dt=0.1)


def test_reach_bad_inputs(small_dyn):
    x0, us = Box([0.0, 0.0], [0.1, 0.1]), np.zeros((3, 1))
    cases = [
        (ValidationError, dict(eps=-0.1), "`eps` must be a finite number >= 0; got -0.1."),
        (ValidationError, dict(eps=np.nan), "`eps` must be a finite number >= 0; got nan."),
        (ShapeError, dict(eps=np.zeros(2)), "`eps` has shape (2,); expected a scalar, (1,) or (3, 1)."),
        (ShapeError, dict(x0=Box([0.0], [1.0])), "`x0` has dimension 1; expected 2 (the NNDM's state_dim)."),
        (ShapeError, dict(x0=[0.0, 0.0, 0.0]), "`x0` has dimension 3; expected 2 (the NNDM's state_dim)."),
        (ValidationError, dict(us=np.zeros((0, 1))), "`us` is empty; expected at least one step of controls."),
        (
            ShapeError,
            dict(us=np.zeros((3, 2))),
            "`us` has shape (3, 2); expected (k, 1), one row of 1 controls per step.",
        ),
        (ValidationError, dict(us=[[np.inf]]), "`us` must be finite; `us[0, 0]` is inf."),
        (ValidationError, dict(method="crown"), "`method` must be one of"),
    ]
    for error, change, msg in cases:
        kwargs = dict(x0=x0, us=us, eps=0.1, method="recursion") | change
        with pytest.raises(error, match=re.escape(msg)):
            reach(small_dyn, kwargs["x0"], kwargs["us"], kwargs["eps"], method=kwargs["method"])


def test_reach_options_are_checked(small_dyn):
    x0, us = Box([0.0, 0.0], [0.1, 0.1]), np.zeros((2, 1))
    with pytest.raises(TypeError, match=re.escape("reach(method='recursion') takes no options; got mode.")):
        reach(small_dyn, x0, us, 0.1, method="recursion", mode="oneshot")
    with pytest.raises(TypeError, match=re.escape("unexpected keyword argument 'alpha'")):
        reach(small_dyn, x0, us, 0.1, method="unrolled", alpha=1.0)
    with pytest.raises(ValidationError, match=re.escape("`mode` must be one of ['guarded', 'oneshot']; got 'fast'.")):
        reach(small_dyn, x0, us, 0.1, method="unrolled", mode="fast")


def test_reach_boxes_bad_controls(small_dyn):
    x0 = Box([0.0, 0.0], [0.1, 0.1])
    with pytest.raises(ValidationError, match=re.escape("`controls` is empty; expected at least one control box.")):
        reach_boxes(small_dyn, x0, [], method="unrolled")
    with pytest.raises(ShapeError, match=re.escape("`controls[1]` must be a Box of dimension 1; got")):
        reach_boxes(small_dyn, x0, [Box([0.0], [1.0]), Box([0.0, 0.0], [1.0, 1.0])], method="unrolled")
    with pytest.raises(TypeError, match=re.escape("`dyn` must be an NNDM; got ReLUNetwork.")):
        control_boxes(small_dyn.net, [[0.0]], 0.1)


def test_reach_rejects_a_network_in_place_of_an_nndm(small_dyn):
    with pytest.raises(TypeError, match=re.escape("`dyn` must be an NNDM; got ReLUNetwork.")):
        reach(small_dyn.net, Box([0.0, 0.0], [0.1, 0.1]), [[0.0]], 0.1)


def test_unrolled_direct_call_matches_reach(small_dyn):
    x0, ctrl = Box([0.0, 0.0], [0.1, 0.1]), control_boxes(small_dyn, np.zeros((2, 1)), 0.2)
    direct = reach_unrolled(small_dyn, x0, ctrl)
    via = reach_boxes(small_dyn, x0, ctrl, method="unrolled")
    for a, b in zip(direct.boxes, via.boxes):
        np.testing.assert_array_equal(a.lower, b.lower)
        np.testing.assert_array_equal(a.upper, b.upper)


def test_graph_crown_bad_inputs(small_dyn):
    graph = build_graph(small_dyn, 2)
    x0 = Box([0.0, 0.0], [0.1, 0.1])
    ctrl = [Box([0.0], [1.0])] * 2
    inputs = graph.input_boxes(x0, ctrl)
    msg = "`graph` must be a HorizonGraph (see milpreach.core.graph.build_graph)"
    with pytest.raises(TypeError, match=re.escape(msg)):
        graph_crown(small_dyn, inputs, ("x", 1))
    with pytest.raises(TypeError, match=re.escape("`input_boxes` must be a mapping from input node to Box")):
        graph_crown(graph, [x0], ("x", 1))
    missing = {p: b for p, b in inputs.items() if p != ("u", 1)}
    with pytest.raises(ValidationError, match=re.escape("`input_boxes` has no box for input node ('u', 1)")):
        graph_crown_preactivations(graph, missing)
    wrong = dict(inputs) | {("x", 0): Box([0.0], [1.0])}
    with pytest.raises(ShapeError, match=re.escape("`input_boxes[('x', 0)]` has dimension 1; expected 2.")):
        graph_crown(graph, wrong, ("x", 1))
    with pytest.raises(TypeError, match=re.escape("`input_boxes[('x', 0)]` must be a milpreach Box; got list.")):
        graph_crown(graph, dict(inputs) | {("x", 0): [0.0, 0.0]}, ("x", 1))
    batched = dict(inputs) | {
        ("x", 0): Box(np.zeros((2, 2)), np.ones((2, 2))),
        ("u", 0): Box(np.zeros((3, 1)), np.ones((3, 1))),
    }
    msg = "batched `input_boxes` must share one batch size; got sizes [2, 3]."
    with pytest.raises(ShapeError, match=re.escape(msg)):
        graph_crown(graph, batched, ("x", 1))
    with pytest.raises(ValidationError, match=re.escape("`target` ('x', 5) is not a node of the graph (horizon 2).")):
        graph_crown(graph, inputs, ("x", 5))
    pre = graph_crown_preactivations(graph, inputs)
    msg = "`preactivations` has no box for pre-activation node ('z', 1, 0); expected one per ReLU."
    with pytest.raises(ValidationError, match=re.escape(msg)):
        graph_crown(graph, inputs, ("x", 2), {("z", 0, 0): pre["z", 0, 0]})
    with pytest.raises(ShapeError, match=re.escape("`preactivations[('z', 0, 0)]` must be a Box of dimension 4; got")):
        graph_crown(graph, inputs, ("x", 2), pre | {("z", 0, 0): Box([0.0], [1.0])})
    with pytest.raises(TypeError, match=re.escape("`preactivations` must be a mapping from node to Box; got list.")):
        graph_crown(graph, inputs, ("x", 2), [pre["z", 0, 0]])
    batch_pre = pre | {("z", 0, 0): Box(np.zeros((3, 4)), np.ones((3, 4)))}
    msg = "`preactivations[('z', 0, 0)]` has batch size 3; expected 1 like the input boxes."
    with pytest.raises(ShapeError, match=re.escape(msg)):
        graph_crown(graph, inputs, ("x", 2), batch_pre)
