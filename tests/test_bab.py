"""Branch and bound on ReLU splits (milpreach.analysis.bab): exactness, soundness, limits, messages."""

from __future__ import annotations

import itertools
import re
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest
from scipy.optimize import linprog

import milpreach.analysis.bab as bab
from milpreach.analysis.bab import BabResult, maximize, minimize
from milpreach.core.errors import ShapeError, ValidationError
from milpreach.core.network import ReLUNetwork
from milpreach.core.sets import Box
from milpreach.encoders.network import encode_network
from milpreach.milp.status import SolveStatus
from milpreach.solvers.highs import solve_milp
from tests.conftest import random_network

TOL = 1e-6


def _enumerated_max(net: ReLUNetwork, box: Box, c: np.ndarray) -> float:
    """Max of c . net(x) over the box: one LP per activation pattern of the single hidden layer."""
    W0, b0 = net.weights[0], net.biases[0]
    W1, b1 = net.weights[1], net.biases[1]
    best = -np.inf
    for bits in itertools.product((0.0, 1.0), repeat=W0.shape[0]):
        D = np.array(bits)
        sign = 2 * D - 1
        cost = (c @ W1 * D) @ W0
        const = (c @ W1 * D) @ b0 + c @ b1
        # sign * (W0 x + b0) >= 0  <=>  -sign * W0 x <= sign * b0
        res = linprog(-cost, A_ub=-sign[:, None] * W0, b_ub=sign * b0, bounds=list(zip(box.lower, box.upper)))
        if res.status == 0:
            best = max(best, -res.fun + const)
    return float(best)


def _milp_max(net: ReLUNetwork, box: Box, c: np.ndarray) -> float:
    enc = encode_network(net, box)
    res = solve_milp(
        enc.model.with_objective(enc.output_objective(-c)),
        mip_rel_gap=1e-10,
        mip_abs_gap=1e-10,
        options={"mip_feasibility_tolerance": 1e-9},
    ).require_optimal()
    assert res.objective is not None
    return -res.objective


def _check_result(r: BabResult, truth: float) -> None:
    assert r.status is SolveStatus.OPTIMAL
    tol = TOL * max(1.0, abs(truth)) + 1e-9
    assert r.lower_bound - tol <= truth <= r.upper_bound + tol
    assert r.upper_bound - r.lower_bound <= tol


@pytest.mark.parametrize("seed", range(4))
def test_matches_pattern_enumeration_on_a_tiny_network(seed: int) -> None:
    # 2 inputs -> 8 ReLUs -> 1 output: 256 patterns, each an LP over the box
    rng = np.random.default_rng(seed)
    net = random_network(rng, [2, 8, 1], scale=1.5)
    box = Box.linf(rng.normal(size=2) * 0.3, 1.0)
    c = np.array([1.0])
    truth = _enumerated_max(net, box, c)
    for split in ("input", "relu"):
        r = maximize(net, box, c, split=split)
        _check_result(r, truth)
        assert r.value == pytest.approx(float(c @ net.forward(r.x)), abs=1e-12)
        assert np.all(r.x >= box.lower) and np.all(r.x <= box.upper)


@pytest.mark.parametrize(
    ("seed", "widths"),
    [(0, [3, 12, 2]), (1, [3, 10, 10, 2]), (2, [4, 8, 8, 8, 1]), (3, [2, 6, 6, 6, 6, 2]), (4, [5, 10, 10, 1])],
)
def test_matches_the_highs_milp_optimum(seed: int, widths: list[int]) -> None:
    rng = np.random.default_rng(seed)
    net = random_network(rng, widths, scale=1.4)
    box = Box.linf(rng.normal(size=widths[0]) * 0.3, 0.8)
    c = rng.normal(size=widths[-1])
    truth = _milp_max(net, box, c)
    _check_result(maximize(net, box, c), truth)
    lo = minimize(net, box, c, d=0.5)
    assert lo.sense == "min" and lo.bound == lo.lower_bound
    _check_result(lo, -_milp_max(net, box, -c) + 0.5)


def test_relu_splitting_matches_the_milp_on_a_deeper_network() -> None:
    rng = np.random.default_rng(11)
    net = random_network(rng, [3, 8, 8, 1], scale=1.3)
    box = Box.linf(np.zeros(3), 0.7)
    truth = _milp_max(net, box, np.ones(1))
    for branching in bab.BRANCHING_RULES:
        _check_result(maximize(net, box, np.ones(1), split="relu", branching=branching), truth)


@pytest.mark.parametrize("seed", range(3))
def test_node_bounds_are_sound_by_sampling(seed: int) -> None:
    """Random split sets and sub-boxes: no sampled point of a node's domain exceeds its bound."""
    rng = np.random.default_rng(100 + seed)
    net = random_network(rng, [3, 10, 10, 10, 1], scale=1.4)
    box = Box.linf(rng.normal(size=3) * 0.2, 0.6)
    prep = bab._Prep(net, np.ones(1), 0.3)
    N = prep.N
    B = 16
    lo_x = np.tile(box.lower, (B, 1))
    hi_x = np.tile(box.upper, (B, 1))
    # sub-boxes: halve random dimensions
    for b in range(B):
        for dim in rng.integers(0, 3, size=2):
            mid = (lo_x[b, dim] + hi_x[b, dim]) / 2
            if rng.random() < 0.5:
                hi_x[b, dim] = mid
            else:
                lo_x[b, dim] = mid
    nodes = bab._Nodes(
        lo_x,
        hi_x,
        np.full((B, N), -np.inf),
        np.full((B, N), np.inf),
        np.zeros((B, N), dtype=np.int8),
        np.zeros((B, N)),
        np.zeros((B, N)),
        np.zeros(B, dtype=np.int32),
    )
    bab._intermediate(prep, nodes, 0)
    # split 4 random neurons per node (a random side), then re-bound from the first layer
    for b in range(B):
        cols = rng.choice(N, size=4, replace=False)
        nodes.split[b, cols] = rng.choice([-1, 1], size=4).astype(np.int8)
    bab._clamp(nodes.lo, nodes.hi, nodes.split)
    nodes.alpha = rng.random((B, N))
    nodes.beta = rng.random((B, N))
    out = bab._bound(prep, nodes, 1, 20, "babsr")
    for b in range(B):
        X = lo_x[b] + rng.random((4000, 3)) * (hi_x[b] - lo_x[b])
        pre = np.concatenate(net.pre_activations(X), axis=1)
        s = out.split[b]
        inside = np.all((s == 0) | (s * pre >= 0), axis=1)
        vals = net.forward(X[inside])[:, 0] + 0.3
        if vals.size:
            assert vals.max() <= out.ub[b] + 1e-9
            # the node's pre-activation bounds hold too
            assert np.all(pre[inside] >= out.lo[b] - 1e-9) and np.all(pre[inside] <= out.hi[b] + 1e-9)
        else:
            assert out.ub[b] <= np.inf


def test_a_limited_run_never_claims_optimal_with_an_open_gap() -> None:
    rng = np.random.default_rng(5)
    net = random_network(rng, [3, 12, 12, 1], scale=1.5)
    box = Box.linf(np.zeros(3), 1.0)
    truth = _milp_max(net, box, np.ones(1))
    r = maximize(net, box, np.ones(1), node_limit=3)
    assert r.status is SolveStatus.NODE_LIMIT
    assert r.lower_bound <= truth + 1e-9 <= r.upper_bound + 2e-9
    assert r.gap > 0 and r.nodes <= 3 + 2 * 64
    t = maximize(net, box, np.ones(1), time_limit=1e-3)
    assert t.status in (SolveStatus.TIME_LIMIT, SolveStatus.OPTIMAL)
    if t.status is SolveStatus.TIME_LIMIT:
        assert t.lower_bound <= truth + 1e-9 <= t.upper_bound + 2e-9
    else:
        assert t.upper_bound - t.lower_bound <= TOL * max(1, abs(truth))


@pytest.mark.parametrize("seed", range(3))
def test_stop_at_decides_the_side_of_the_threshold(seed: int) -> None:
    """Thresholds on both sides of the optimum: the search stops with the side proven, bounds valid."""
    rng = np.random.default_rng(40 + seed)
    net = random_network(rng, [3, 12, 12, 2], scale=1.5)
    box = Box.linf(np.zeros(3), 0.8)
    c = np.array([1.0, -1.0])
    top = _milp_max(net, box, c)
    bottom = -_milp_max(net, box, -c)
    for delta in (0.05, -0.05):
        r = maximize(net, box, c, stop_at=top + delta)
        assert r.lower_bound - 1e-9 <= top <= r.upper_bound + 1e-9
        if delta > 0:  # not reachable: the certified bound is below the threshold
            assert r.status in (SolveStatus.OBJECTIVE_BOUND, SolveStatus.OPTIMAL)
            assert r.upper_bound < top + delta
        else:  # reachable: an incumbent at or above it, re-simulated
            assert r.status in (SolveStatus.OBJECTIVE_TARGET, SolveStatus.OPTIMAL)
            assert r.value >= top + delta
            assert r.value == pytest.approx(float(c @ net.forward(r.x)), abs=1e-12)
        m = minimize(net, box, c, stop_at=bottom - delta)
        assert m.lower_bound - 1e-9 <= bottom <= m.upper_bound + 1e-9
        if delta > 0:
            assert m.status in (SolveStatus.OBJECTIVE_BOUND, SolveStatus.OPTIMAL)
            assert m.lower_bound > bottom - delta
        else:
            assert m.status in (SolveStatus.OBJECTIVE_TARGET, SolveStatus.OPTIMAL)
            assert m.value <= bottom - delta


def test_stop_at_needs_fewer_nodes_than_closing_the_gap() -> None:
    rng = np.random.default_rng(7)
    net = random_network(rng, [4, 20, 20, 20, 1], scale=1.5)
    box = Box.linf(np.zeros(4), 0.6)
    full = maximize(net, box, [1.0])
    assert full.status is SolveStatus.OPTIMAL
    far = maximize(net, box, [1.0], stop_at=full.value + 0.2 * max(1.0, abs(full.value)))
    assert far.status in (SolveStatus.OBJECTIVE_BOUND, SolveStatus.OPTIMAL) and far.nodes <= full.nodes
    near = maximize(net, box, [1.0], stop_at=full.value - 0.2 * max(1.0, abs(full.value)))
    assert near.status in (SolveStatus.OBJECTIVE_TARGET, SolveStatus.OPTIMAL) and near.nodes <= full.nodes


def test_an_executor_gives_the_same_optimum() -> None:
    rng = np.random.default_rng(8)
    net = random_network(rng, [3, 12, 12, 1], scale=1.4)
    box = Box.linf(np.zeros(3), 0.8)
    serial = maximize(net, box, np.ones(1))
    with ThreadPoolExecutor(2) as pool:
        par = maximize(net, box, np.ones(1), executor=pool)
    assert par.status is SolveStatus.OPTIMAL
    assert par.value == pytest.approx(serial.value, abs=2e-6)


def test_an_affine_network_is_solved_at_a_vertex() -> None:
    net = ReLUNetwork([np.array([[1.0, -2.0]])], [np.array([0.5])])
    r = maximize(net, Box([-1.0, -1.0], [1.0, 2.0]), [1.0])
    assert r.status is SolveStatus.OPTIMAL and r.value == pytest.approx(3.5) and r.upper_bound == pytest.approx(3.5)
    np.testing.assert_array_equal(r.x, [1.0, -1.0])


def test_the_result_is_frozen() -> None:
    net = ReLUNetwork([np.ones((2, 1)), np.ones((1, 2))], [np.zeros(2), np.zeros(1)])
    r = maximize(net, Box([-1.0], [1.0]), [1.0])
    assert r.status is SolveStatus.OPTIMAL and r.value == pytest.approx(2.0)
    with pytest.raises(ValueError, match="read-only"):
        r.x[0] = 3.0
    with pytest.raises(AttributeError):
        r.value = 1.0  # type: ignore[misc]


@pytest.mark.parametrize(
    ("kwargs", "exc", "msg"),
    [
        ({"c": [1.0, 2.0]}, ShapeError, "`c` has shape (2,); expected (1,) to match the network's outputs."),
        ({"c": [np.nan]}, ValidationError, "`c` must be finite; got [nan]."),
        ({"d": "x"}, ValidationError, "`d` must be a finite number; got 'x'."),
        ({"time_limit": 0}, ValidationError, "`time_limit` must be a finite number > 0; got 0."),
        ({"gap_abs": -1}, ValidationError, "`gap_abs` must be a finite number >= 0; got -1."),
        ({"gap_rel": -1}, ValidationError, "`gap_rel` must be a finite number >= 0; got -1."),
        ({"node_limit": 0}, ValidationError, "`node_limit` must be an integer >= 1; got 0."),
        ({"split": "x"}, ValidationError, "`split` must be one of auto, input, relu; got 'x'."),
        ({"branching": "x"}, ValidationError, "`branching` must be one of babsr, width; got 'x'."),
        ({"stop_at": float("nan")}, ValidationError, "`stop_at` must be a finite number or None; got nan."),
        ({"stop_at": "x"}, ValidationError, "`stop_at` must be a finite number or None; got 'x'."),
        ({"executor": 3}, TypeError, "`executor` must be a concurrent.futures.Executor or None; got int."),
        ({"input_box": Box([0.0], [1.0])}, ShapeError, "`input_box` has dimension 1; expected 2 to match"),
    ],
)
def test_messages(kwargs: dict, exc: type, msg: str) -> None:
    net = ReLUNetwork([np.ones((2, 2)), np.ones((1, 2))], [np.zeros(2), np.zeros(1)])
    args = {"input_box": Box([-1.0, -1.0], [1.0, 1.0]), "c": [1.0]}
    args.update(kwargs)
    box, c = args.pop("input_box"), args.pop("c")
    with pytest.raises(exc, match=re.escape(msg)):
        maximize(net, box, c, **args)
