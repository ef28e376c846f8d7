"""The big-M encoding of an unrolled NNDM: exactness against net.forward and against an
enumeration of activation patterns, soundness of its bounds, its map, emitters and errors."""

from __future__ import annotations

import itertools
import re
import sys

import cvxpy as cp
import numpy as np
import pytest
from conftest import random_network, random_reach_case
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import linprog, milp

from milpreach.core.errors import BigMError, ShapeError, ValidationError
from milpreach.core.network import ReLUNetwork
from milpreach.core.nndm import NNDM
from milpreach.core.sets import Box
from milpreach.encoders import BOUND_METHODS, Encoding, EncodingMap, MILPModel, encode
from milpreach.encoders.bigm import split_neurons
from milpreach.solvers import SolveStatus, solve_milp


# ---------------------------------------------------------------------- an independent reference
def pattern_extremes(dyn: NNDM, x0: Box, controls: list[Box]) -> tuple[np.ndarray, np.ndarray]:
    """Min and max of every ``x_k[j]`` by enumerating every activation pattern of the horizon.

    With the pattern fixed, every state is affine in ``v = (x0, u_0, ..., u_{N-1})`` on the
    polyhedron where the pre-activations have the pattern's signs: one LP (scipy linprog)
    per pattern and objective. No big-M, no bounds: an independent answer.
    """
    net, nx, nu, N, dt = dyn.net, dyn.state_dim, dyn.control_dim, len(controls), dyn.dt
    nv = nx + N * nu
    box = [
        (lo, hi)
        for lo, hi in zip(
            np.concatenate([x0.lower, *[c.lower for c in controls]]),
            np.concatenate([x0.upper, *[c.upper for c in controls]]),
            strict=True,
        )
    ]
    H = sum(net.widths[1:-1])
    lo, hi = np.full((N, nx), np.inf), np.full((N, nx), -np.inf)
    for bits in itertools.product((0.0, 1.0), repeat=N * H):
        s_all = np.array(bits)
        Sx, cx = np.hstack([np.eye(nx), np.zeros((nx, N * nu))]), np.zeros(nx)
        A_ub, b_ub, states = [], [], []
        pos = 0
        for i in range(N):
            Su = np.zeros((nu, nv))
            Su[:, nx + i * nu : nx + (i + 1) * nu] = np.eye(nu)
            A_in, c_in = np.vstack([Sx, Su]), np.concatenate([cx, np.zeros(nu)])
            for W, b in zip(net.weights[:-1], net.biases[:-1], strict=True):
                Az, cz = W @ A_in, W @ c_in + b
                s = s_all[pos : pos + W.shape[0]]
                pos += W.shape[0]
                # active (s = 1): z >= 0, i.e. -Az v <= cz; inactive: Az v <= -cz
                A_ub.append(np.where(s[:, None] > 0, -Az, Az))
                b_ub.append(np.where(s > 0, cz, -cz))
                A_in, c_in = s[:, None] * Az, s * cz
            Sx = Sx + dt * (net.weights[-1] @ A_in)
            cx = cx + dt * (net.weights[-1] @ c_in + net.biases[-1])
            states.append((Sx, cx))
        A, bb = (np.vstack(A_ub), np.concatenate(b_ub)) if A_ub else (None, None)  # no ReLU: no region
        if linprog(np.zeros(nv), A_ub=A, b_ub=bb, bounds=box).status != 0:
            continue  # this pattern occurs nowhere in the box
        for k, (S, c) in enumerate(states):
            for j in range(nx):
                rmin = linprog(S[j], A_ub=A, b_ub=bb, bounds=box)
                rmax = linprog(-S[j], A_ub=A, b_ub=bb, bounds=box)
                lo[k, j] = min(lo[k, j], rmin.fun + c[j])
                hi[k, j] = max(hi[k, j], -rmax.fun + c[j])
    return lo, hi


def milp_extremes(enc: Encoding, relax: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Min and max of every encoded ``x_k[j]``, k = 1..N, on one HiGHS model."""
    solver = enc.to_highs()
    N, nx = enc.horizon, enc.dyn.state_dim
    lo, hi = np.empty((N, nx)), np.empty((N, nx))
    for k in range(1, N + 1):
        for j in range(nx):
            c = enc.state_objective(k, j)
            rmin = solver.solve(c, sense="min", mip_rel_gap=1e-9, mip_abs_gap=1e-9, relax=relax).require_optimal()
            rmax = solver.solve(c, sense="max", mip_rel_gap=1e-9, mip_abs_gap=1e-9, relax=relax).require_optimal()
            lo[k - 1, j], hi[k - 1, j] = rmin.objective, rmax.objective
    return lo, hi


def tiny_case(seed: int, hidden: list[int], horizon: int, nx: int = 2, nu: int = 1) -> tuple[NNDM, Box, list[Box]]:
    rng = np.random.default_rng(seed)
    net = random_network(rng, [nx + nu, *hidden, nx], scale=1.5)
    dyn = NNDM(net, nx, dt=0.3)
    x0 = Box.linf(rng.normal(size=nx) * 0.3, 0.4)
    controls = [Box.linf(rng.normal(size=nu) * 0.3, 0.6) for _ in range(horizon)]
    return dyn, x0, controls


# ---------------------------------------------------------------------- hand-checked networks
@pytest.fixture
def nndm_221(net_221: ReLUNetwork) -> NNDM:
    r"""x+ = x + f(x, u), f = relu(x + u) + relu(x - u) (dt = 1), x, u in [-1, 1].

    Both pre-activations range over [-2, 2] (2 binaries). Exactly, f = max(0, x + |u|, 2x),
    so x+ is at most 3 (at x = 1, where f = 2 for every u) and at least -1 (at x = -1,
    where f = 0). The LP (triangle) relaxation allows a <= (z + 2) / 2 for both
    neurons, so x+ <= x + (x + 2) = 2 x + 2, i.e. 4 at x = 1.
    """
    return NNDM(net_221, state_dim=1, dt=1.0)


def test_hand_checked_exact_and_relaxed(nndm_221: NNDM) -> None:
    enc = encode(nndm_221, 1, Box([-1.0], [1.0]), Box([-1.0], [1.0]))
    assert enc.n_binaries == 2 and enc.stats.n_unstable == 2
    # x0, u0, 2 pre, 2 post, 2 delta, x1 columns; 2 + 1 equality rows and 3 big-M rows per neuron
    assert enc.model.n_cols == 9 and enc.model.n_rows == 9
    np.testing.assert_allclose(enc.preactivation_bounds(0, 0).lower, [-2, -2])
    np.testing.assert_allclose(enc.preactivation_bounds(0, 0).upper, [2, 2])
    lo, hi = milp_extremes(enc)
    assert lo[0, 0] == pytest.approx(-1.0) and hi[0, 0] == pytest.approx(3.0)
    rlo, rhi = milp_extremes(enc.relaxed())
    assert rhi[0, 0] == pytest.approx(4.0) and rlo[0, 0] == pytest.approx(-1.0)
    assert milp_extremes(enc, relax=True)[1][0, 0] == pytest.approx(4.0)  # the same relaxation on one model


def test_stable_neurons_get_no_binary(identity_nndm: NNDM) -> None:
    """x+ = x + 0.5 (relu(x) - relu(-x)) on x0 in [0.5, 2]: neuron 0 active, neuron 1 inactive."""
    enc = encode(identity_nndm, 1, Box([0.5], [2.0]), Box([0.0], [0.0]))
    assert enc.n_binaries == 0 and enc.stats.layers == ((0, 0, 1, 1, 0),)
    pre, post = enc.map.columns("pre", 0, 0), enc.map.columns("post", 0, 0)
    assert post[0] == pre[0]  # an active neuron's output is its pre-activation column
    assert post[1] == -1  # an inactive neuron's output is the constant 0, no column
    assert (enc.map.columns("delta", 0, 0) == -1).all()
    assert enc.model.n_cols == 5  # x0, u0, 2 pre, x1
    lo, hi = milp_extremes(enc)
    assert (lo[0, 0], hi[0, 0]) == pytest.approx((0.75, 3.0))  # x+ = 1.5 x


# ---------------------------------------------------------------------- exactness
@pytest.mark.parametrize(
    ("seed", "hidden", "horizon", "bounds"),
    [
        (0, [4], 1, "crown"),
        (1, [3, 3], 1, "ibp"),
        (2, [3], 2, "crown"),
        (3, [2, 2], 2, "obbt"),
        (4, [3], 2, "unrolled"),
        (5, [2, 1], 2, "ibp"),
    ],
)
def test_milp_range_equals_pattern_enumeration(seed: int, hidden: list[int], horizon: int, bounds: str) -> None:
    dyn, x0, controls = tiny_case(seed, hidden, horizon)
    enc = encode(dyn, horizon, x0, controls, bounds=bounds)
    lo, hi = milp_extremes(enc)
    want_lo, want_hi = pattern_extremes(dyn, x0, controls)
    np.testing.assert_allclose(lo, want_lo, atol=1e-6)
    np.testing.assert_allclose(hi, want_hi, atol=1e-6)
    # and a dense sample of real trajectories never leaves the MILP range, and nearly fills it
    rng = np.random.default_rng(seed)
    X0 = x0.sample(4000, rng)
    U = np.stack([c.sample(4000, rng) for c in controls], axis=1)
    traj = dyn.rollout(X0, U)[:, 1:]
    assert (traj >= lo - 1e-9).all() and (traj <= hi + 1e-9).all()


@settings(derandomize=True, deadline=None, max_examples=25)
@given(st.integers(0, 10_000), st.booleans())
def test_fixed_inputs_reproduce_forward(seed: int, with_eps: bool) -> None:
    case = random_reach_case(seed, horizon=int(np.random.default_rng(seed).integers(1, 4)))
    dyn, N = case.dyn, case.us.shape[0]
    controls = [Box.linf(u, 0.5) for u in case.us]
    eps = 0.2 if with_eps else None
    enc = encode(dyn, N, case.x0, controls, eps=eps)
    rng = np.random.default_rng(seed + 1)
    x0 = case.x0.sample(1, rng)[0]
    us = np.stack([c.sample(1, rng)[0] for c in controls])
    ws = rng.uniform(-0.2, 0.2, size=us.shape) if with_eps else None
    want = dyn.rollout(x0, us, ws)
    # the forward assignment is feasible ...
    point = enc.assignment(x0, us, ws)
    assert max(enc.model.violation(point).values()) <= 1e-9
    np.testing.assert_allclose(enc.states(point), want, atol=1e-12)
    # ... and with the inputs pinned, the MILP's only solution is the forward pass
    res = solve_milp(enc.fix_inputs(x0, us, ws)).require_optimal()
    np.testing.assert_allclose(enc.states(res.x), want, atol=1e-6)
    for i in range(N):
        z = np.concatenate([want[i], us[i] + (0 if ws is None else ws[i])])
        for layer, pre in enumerate(dyn.net.pre_activations(z)):
            np.testing.assert_allclose(enc.map.value(res.x, "pre", i, layer), pre[0], atol=1e-6)
            np.testing.assert_allclose(enc.map.value(res.x, "post", i, layer), np.maximum(pre[0], 0), atol=1e-6)
    assert enc.state_error(res.x) <= 1e-6


def test_a_network_without_hidden_layers_is_an_lp() -> None:
    rng = np.random.default_rng(3)
    dyn = NNDM(ReLUNetwork([rng.normal(size=(2, 3))], [rng.normal(size=2)]), 2, dt=0.5)
    x0, controls = Box([-1.0, 0.0], [0.0, 1.0]), [Box([-1.0], [1.0])] * 3
    enc = encode(dyn, 3, x0, controls)
    assert enc.n_binaries == 0 and enc.stats.n_relu == 0
    lo, hi = milp_extremes(enc)
    want_lo, want_hi = pattern_extremes(dyn, x0, controls)
    np.testing.assert_allclose(lo, want_lo, atol=1e-7)
    np.testing.assert_allclose(hi, want_hi, atol=1e-7)


def test_eps_columns_range_over_the_minkowski_sum() -> None:
    """u in U and w in [-eps, eps] as separate columns reach what u + w in U ⊕ W reaches."""
    dyn, x0, controls = tiny_case(7, [4, 4], 2)
    split = encode(dyn, 2, x0, controls, eps=0.25)
    merged = encode(dyn, 2, x0, [Box(c.lower - 0.25, c.upper + 0.25) for c in controls])
    assert split.map.of_role("w").size == 2 and merged.map.of_role("w").size == 0
    np.testing.assert_allclose(split.model.col_lower[split.map.columns("w", 1)], [-0.25])
    a, b = milp_extremes(split), milp_extremes(merged)
    np.testing.assert_allclose(a[0], b[0], atol=1e-7)
    np.testing.assert_allclose(a[1], b[1], atol=1e-7)


# ---------------------------------------------------------------------- bounds
@pytest.mark.parametrize("bounds", BOUND_METHODS)
def test_bounds_are_sound_by_sampling(bounds: str) -> None:
    case = random_reach_case(11, nx=2, nu=1, hidden=[6, 6], horizon=3)
    controls = [Box.linf(u, 0.5) for u in case.us]
    enc = encode(case.dyn, 3, case.x0, controls, eps=0.1, bounds=bounds)
    rng = np.random.default_rng(0)
    m = 5000
    values = {("x", 0): case.x0.sample(m, rng)}
    for i, c in enumerate(controls):
        values[("u", i)] = c.sample(m, rng)
        values[("w", i)] = rng.uniform(-0.1, 0.1, size=(m, 1))
    out = enc.graph.evaluate(values)
    for node, box in enc.node_bounds.items():
        tol = 1e-9 * max(1.0, float(np.abs(box.upper).max()), float(np.abs(box.lower).max()))
        assert (out[node] >= box.lower - tol).all() and (out[node] <= box.upper + tol).all(), node


def test_tighter_bounds_need_fewer_binaries() -> None:
    case = random_reach_case(12, nx=2, nu=1, hidden=[8, 8], horizon=2)
    controls = [Box.linf(u, 0.4) for u in case.us]
    n = {b: encode(case.dyn, 2, case.x0, controls, bounds=b).n_binaries for b in BOUND_METHODS}
    assert n["ibp"] >= n["crown"] >= n["unrolled"]
    assert n["crown"] >= n["obbt"]
    assert n["ibp"] > n["obbt"]  # OBBT settles some neuron IBP leaves unstable


def test_custom_bounds_are_used_and_intersected() -> None:
    dyn, x0, controls = tiny_case(8, [4], 2)
    ref = encode(dyn, 2, x0, controls, bounds="crown")
    given_bounds = {n: b for n, b in ref.node_bounds.items() if n[0] == "z"}
    enc = encode(dyn, 2, x0, controls, bounds=given_bounds)
    assert enc.stats.bounds == "custom" and enc.n_binaries == ref.n_binaries
    wide = {("z", 0, 0): (np.full(4, -1e9), np.full(4, 1e9))}  # looser than IBP: IBP wins
    enc2 = encode(dyn, 2, x0, controls, bounds=wide)
    ibp = encode(dyn, 2, x0, controls, bounds="ibp")
    np.testing.assert_allclose(enc2.preactivation_bounds(0, 0).upper, ibp.preactivation_bounds(0, 0).upper)


# ---------------------------------------------------------------------- the map
def test_encoding_map_roles_and_counts() -> None:
    dyn, x0, controls = tiny_case(9, [5, 4], 3)
    enc = encode(dyn, 3, x0, controls, eps=0.1)
    emap = enc.map
    assert isinstance(emap, EncodingMap) and len(emap) == enc.model.n_cols
    counts = {r: emap.of_role(r).size for r in ("x", "u", "w", "pre", "post", "delta")}
    assert counts["x"] == 2 * 4 and counts["u"] == 3 and counts["w"] == 3
    assert counts["pre"] == 3 * (5 + 4)
    assert counts["post"] == counts["delta"] == enc.stats.n_unstable == enc.model.n_integer
    for col in emap.columns("delta", 1, 1):
        if col >= 0:
            info = emap.describe(int(col))
            assert (info.step, info.layer, info.role) == (1, 1, "delta")
            assert enc.model.integrality[col] == 1 and enc.model.col_upper[col] == 1.0
    info = emap.describe(int(emap.columns("x", 2)[1]))
    assert info == (2, -1, 1, "x")
    np.testing.assert_array_equal(enc.state_columns(0), emap.columns("x", 0))


def test_map_and_objective_errors() -> None:
    dyn, x0, controls = tiny_case(9, [3], 2)
    enc = encode(dyn, 2, x0, controls)
    with pytest.raises(
        ValidationError, match=re.escape("`role` must be one of ['x', 'u', 'w', 'pre', 'post', 'delta']; got 'z'.")
    ):
        enc.map.columns("z", 0, 0)
    with pytest.raises(ValidationError, match=re.escape("the encoding has no 'pre' node at step 5, layer 0.")):
        enc.map.columns("pre", 5, 0)
    with pytest.raises(ValidationError, match=re.escape("`k` must be an integer in [0, 2]; got 3.")):
        enc.state_objective(3, 0)
    with pytest.raises(ValidationError, match=re.escape("`j` must be an integer in [0, 2); got 2.")):
        enc.state_objective(1, 2)
    with pytest.raises(ValidationError, match=re.escape("`col` must lie in [0, ")):
        enc.map.describe(10_000)
    msg = "`ws` must be zero: this encoding has no perturbation (it was built with eps=None)."
    with pytest.raises(ValidationError, match=re.escape(msg)):
        enc.assignment(x0.center, np.zeros((2, 1)), np.ones((2, 1)))
    with pytest.raises(ShapeError, match=re.escape("`us` has shape (3, 1); expected (2, 1).")):
        enc.fix_inputs(x0.center, np.zeros((3, 1)))


# ---------------------------------------------------------------------- emitters
def test_highs_model_is_built_once_and_resolved() -> None:
    dyn, x0, controls = tiny_case(10, [4, 4], 2)
    enc = encode(dyn, 2, x0, controls)
    solver = enc.to_highs()
    h, rows = solver.highs, solver.n_rows
    got = []
    for k, j, sense in [(1, 0, "max"), (2, 1, "min"), (2, 0, "max")]:
        res = solver.solve(enc.state_objective(k, j), sense=sense).require_optimal()
        fresh = solve_milp(enc.model, objective=enc.state_objective(k, j), sense=sense).require_optimal()
        assert res.objective == pytest.approx(fresh.objective, abs=1e-6)
        got.append(res.objective)
    # pin the inputs on the live model: the re-solve is the forward pass
    cols, vals = enc.input_values(x0.center, np.stack([c.center for c in controls]))
    solver.set_col_bounds(cols, vals, vals)
    pinned = solver.solve(enc.state_objective(2, 0), sense="max").require_optimal()
    want = dyn.rollout(x0.center, np.stack([c.center for c in controls]))
    assert enc.states(pinned.x)[2, 0] == pytest.approx(want[2, 0], abs=1e-7)
    assert solver.highs is h and solver.n_rows == rows


def test_scipy_emitter_agrees() -> None:
    dyn, x0, controls = tiny_case(13, [4], 2)
    enc = encode(dyn, 2, x0, controls)
    c = enc.state_objective(2, 1)
    res = milp(**enc.model.with_objective(-c).to_scipy())
    assert res.status == 0
    ref = enc.to_highs().solve(c, sense="max", mip_rel_gap=1e-9).require_optimal()
    assert -res.fun == pytest.approx(ref.objective, abs=1e-6)
    assert sorted(enc.to_scipy()) == ["bounds", "c", "constraints", "integrality"]


def test_cvxpy_emitter_composes_with_user_constraints() -> None:
    dyn, x0, controls = tiny_case(14, [4], 2)
    enc = encode(dyn, 2, x0, controls)
    v, cons = enc.to_cvxpy()
    assert len(v["x"]) == 3 and len(v["u"]) == 2 and v["w"] == []
    limit = float(controls[0].center[0])
    prob = cp.Problem(cp.Maximize(v["x"][2][0]), [*cons, v["u"][0] <= limit])
    prob.solve(solver="HIGHS")
    assert prob.status == "optimal"
    solver = enc.to_highs()
    ucol = enc.map.columns("u", 0)
    solver.set_col_bounds(ucol, enc.model.col_lower[ucol], [limit])
    ref = solver.solve(enc.state_objective(2, 0), sense="max", mip_rel_gap=1e-9).require_optimal()
    # cvxpy runs HiGHS at its default gaps (mip_abs_gap = 1e-6): it may stop that far off
    assert prob.value == pytest.approx(ref.objective, abs=2e-6)
    # the cvxpy solution is an encoded trajectory: it re-simulates
    assert enc.state_error(np.asarray(v["columns"].value)) <= 1e-6


def test_model_round_trip_and_relaxation_bound() -> None:
    dyn, x0, controls = tiny_case(15, [5], 1)
    enc = encode(dyn, 1, x0, controls)
    assert isinstance(enc.model, MILPModel)
    relaxed = enc.relaxed()
    assert relaxed.model.n_integer == 0 and relaxed.map is enc.map
    lo, hi = milp_extremes(enc)
    rlo, rhi = milp_extremes(relaxed)
    assert (rlo <= lo + 1e-9).all() and (rhi >= hi - 1e-9).all()
    assert "Encoding(horizon=1" in repr(enc)


# ---------------------------------------------------------------------- bad input
def test_unbounded_inputs_are_refused() -> None:
    dyn, _, controls = tiny_case(16, [3], 1)
    msg = "`x0` must be bounded (finite); got [inf, 0.0]. The big-M encoding needs finite boxes."
    with pytest.raises(ValidationError, match=re.escape(msg)):
        encode(dyn, 1, np.array([np.inf, 0.0]), controls)
    inf_box = Box._trusted(np.array([-np.inf]), np.array([1.0]))  # bypasses Box's own check
    with pytest.raises(
        ValidationError, match=re.escape("`controls[0]` must be bounded (finite); got [[-inf], [1.0]].")
    ):
        encode(dyn, 1, Box.point([0.0, 0.0]), [inf_box])


def test_huge_big_m_is_refused_with_a_fix() -> None:
    net = ReLUNetwork([[[1e4, 0.0], [-1e4, 0.0]], [[1.0, -1.0]]], [[0.0, 0.0], [0.0]])
    dyn = NNDM(net, state_dim=1, dt=0.1)
    msg = (
        "big-M encoding of step 0, layer 0, neuron 0 needs a big-M constant of 2e+06, above `big_m_limit` = 1e+06 "
        "(pre-activation bounds [-2e+06, 2e+06]). Shrink the `x0`/`controls` boxes, use tighter bounds "
        '(bounds="crown" or "obbt"), or raise `big_m_limit`.'
    )
    with pytest.raises(BigMError, match=re.escape(msg)):
        encode(dyn, 1, Box([-200.0], [200.0]), Box([0.0], [0.0]))
    enc = encode(dyn, 1, Box([-200.0], [200.0]), Box([0.0], [0.0]), big_m_limit=1e7)
    assert enc.n_binaries == 2


def test_bigm_bounds_must_be_finite_and_ordered() -> None:
    msg = (
        "big-M encoding of step 0, layer 1, neuron 0 needs finite pre-activation bounds; got [-inf, 3.1]. "
        "Pass a bounded `x0`/`controls` box or compute bounds first."
    )
    with pytest.raises(BigMError, match=re.escape(msg)):
        split_neurons(np.array([-np.inf, 0.0]), np.array([3.1, 1.0]), where="step 0, layer 1")
    with pytest.raises(BigMError, match=re.escape("neuron 1 got pre-activation bounds [2, 1] with lower > upper")):
        split_neurons(np.array([0.0, 2.0]), np.array([1.0, 1.0]))
    s = split_neurons(np.array([-1.0, 0.0, -2.0, 1.0]), np.array([1.0, 2.0, 0.0, 3.0]))
    assert s.unstable.tolist() == [0] and s.active.tolist() == [1, 3] and s.inactive.tolist() == [2]


def test_encode_argument_messages() -> None:
    dyn, x0, controls = tiny_case(17, [3], 2)
    with pytest.raises(
        ShapeError, match=re.escape("`controls` has 1 boxes; expected 2 (one per step) or a single Box.")
    ):
        encode(dyn, 2, x0, controls[:1])
    with pytest.raises(ShapeError, match=re.escape("`controls[0]` has dimension 2; expected 1.")):
        encode(dyn, 2, x0, [Box([0, 0], [1, 1]), controls[1]])
    with pytest.raises(ValidationError, match=re.escape("`eps` must be a finite number >= 0; got -0.1.")):
        encode(dyn, 2, x0, controls, eps=-0.1)
    msg = "`bounds` must be one of ['ibp', 'crown', 'unrolled', 'obbt'] or a mapping; got 'alpha'."
    with pytest.raises(ValidationError, match=re.escape(msg)):
        encode(dyn, 2, x0, controls, bounds="alpha")
    msg = (
        "`bounds` has an entry for ('a', 0, 0); expected pre-activation nodes ('z', step, layer) or "
        "state nodes ('x', step >= 1)."
    )
    with pytest.raises(ValidationError, match=re.escape(msg)):
        encode(dyn, 2, x0, controls, bounds={("a", 0, 0): Box([0, 0, 0], [1, 1, 1])})
    with pytest.raises(ValidationError, match=re.escape("`horizon` must be an integer >= 1; got 0.")):
        encode(dyn, 0, x0, controls)
    with pytest.raises(ShapeError, match=re.escape("`x0` has dimension 3; expected 2.")):
        encode(dyn, 2, Box.point([0, 0, 0]), controls)
    with pytest.raises(TypeError, match=re.escape("`dyn` must be an NNDM; got ReLUNetwork.")):
        encode(dyn.net, 2, x0, controls)  # type: ignore[arg-type]
    with pytest.raises(ValidationError, match=re.escape("`big_m_limit` must be a finite number > 0; got 0.")):
        encode(dyn, 2, x0, controls, big_m_limit=0)
    with pytest.raises(TypeError):
        encode(dyn, 2, x0, controls, bound="crown")  # type: ignore[call-arg]


def test_unrolled_bounds_need_their_module(monkeypatch: pytest.MonkeyPatch) -> None:
    dyn, x0, controls = tiny_case(18, [3], 1)
    monkeypatch.setitem(sys.modules, "milpreach.bounds.unrolled", None)  # import now fails
    msg = (
        'bounds="unrolled" needs milpreach.bounds.unrolled.graph_crown_preactivations, which this '
        'installation does not have; use bounds="crown".'
    )
    with pytest.raises(ValidationError, match=re.escape(msg)):
        encode(dyn, 1, x0, controls, bounds="unrolled")


def test_solve_status_of_a_pinned_infeasible_input() -> None:
    """Pinning an input outside its box is infeasible, reported as such (not a number)."""
    dyn, x0, controls = tiny_case(19, [3], 1)
    enc = encode(dyn, 1, x0, controls)
    lo = np.array(enc.model.col_lower)
    hi = np.array(enc.model.col_upper)
    col = enc.map.columns("x", 1)[0]
    lo[col] = hi[col] = enc.model.col_upper[col] + 1.0  # a state beyond its sound bound
    res = solve_milp(enc.model.with_col_bounds(lo, hi))
    assert res.status is SolveStatus.INFEASIBLE and res.x is None
