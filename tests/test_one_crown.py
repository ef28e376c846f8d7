"""One CROWN and one Theorem 1 recursion: every backend built from bounds/ equals the numpy one to 1e-9.

The CasADi expressions (``control/ipopt/casadi_crown.py``), the cell search's bounds
(``control/highs/cell_bounds.py``) and the unrolled graph CROWN (``bounds/unrolled.py``) all call
the formulas of ``bounds/crown.py`` and ``bounds/recursion.py``; these tests hold each of
them equal, on random networks of 0 to 3 hidden layers and random boxes, to numpy's
``crown`` / ``step_bounds`` / ``recursion_bounds``.
"""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from milpreach.bounds.crown import crown, crown_preactivations, relu_relaxation
from milpreach.bounds.recursion import (
    _reach_recursion,
    control_boxes,
    recursion_bounds,
    step_bounds,
    substitute_steps,
)
from milpreach.bounds.unrolled import graph_crown, graph_crown_preactivations
from milpreach.control.highs.cell_bounds import cell_bounds, net_of
from milpreach.control.ipopt.casadi_crown import crown_sx, reach_function, recursion_boxes_sx, step_bounds_sx
from milpreach.control.ipopt.casadi_ops import CASADI
from milpreach.core.graph import build_graph
from milpreach.core.network import ReLUNetwork
from milpreach.core.nndm import NNDM
from milpreach.core.sets import Box

TOL = 1e-9
# (n_in, hidden widths, n_out): 0 to 3 hidden layers, widths above and below n_in
SHAPES = [(3, (), 2), (3, (5,), 2), (2, (1,), 3), (4, (8, 3), 2), (3, (6, 9, 4), 2), (5, (2, 7, 7), 1)]


def random_net(seed: int, n_in: int, hidden: tuple[int, ...], n_out: int) -> ReLUNetwork:
    rng = np.random.default_rng(seed)
    dims = [n_in, *hidden, n_out]
    return ReLUNetwork(
        weights=[rng.normal(size=(dims[i + 1], dims[i])) for i in range(len(dims) - 1)],
        biases=[rng.normal(size=dims[i + 1]) * 0.5 for i in range(len(dims) - 1)],
    )


def random_nndm(seed: int, nx: int, nu: int, hidden: tuple[int, ...]) -> NNDM:
    return NNDM(random_net(seed, nx + nu, hidden, nx), state_dim=nx, dt=0.1)


def close(a: object, b: object) -> None:
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    np.testing.assert_allclose(a.reshape(b.shape), b, rtol=0, atol=TOL * max(1.0, float(np.abs(b).max(initial=0))))


def evaluate(outputs: list[object], symbols: list[object], values: list[np.ndarray]) -> list[np.ndarray]:
    f = ca.Function("f", symbols, outputs)
    return [np.array(v) for v in f(*values)] if len(outputs) > 1 else [np.array(f(*values))]


@pytest.mark.parametrize("kind", ["SX", "MX"])
def test_relu_relaxation_on_casadi_is_the_numpy_one(kind: str) -> None:
    rng = np.random.default_rng(0)
    lo = np.concatenate([rng.normal(size=40), [0.0, -1.0, -2.0, 0.0]])
    hi = np.concatenate([lo[:40] + rng.uniform(0, 3, 40), [1.0, 0.0, 2.0, 0.0]])  # stable, on 0, ties
    a, b = getattr(ca, kind).sym("a", lo.size), getattr(ca, kind).sym("b", lo.size)
    got = evaluate(list(relu_relaxation(a, b, CASADI)), [a, b], [lo, hi])
    for g, want in zip(got, relu_relaxation(lo, hi), strict=True):
        close(g, want)


@pytest.mark.parametrize(("n_in", "hidden", "n_out"), SHAPES)
@pytest.mark.parametrize("kind", ["SX", "MX"])
def test_crown_sx_is_numpy_crown(n_in: int, hidden: tuple[int, ...], n_out: int, kind: str) -> None:
    net = random_net(len(hidden) + n_in, n_in, hidden, n_out)
    c, r = getattr(ca, kind).sym("c", n_in), getattr(ca, kind).sym("r", n_in)
    b = crown_sx(net, c, r)
    rng = np.random.default_rng(1)
    for _ in range(3):
        center, radius = rng.normal(size=n_in), rng.uniform(0, 1.5, n_in)
        want = crown(net, Box(center - radius, center + radius))
        got = evaluate([b.lower_A, b.lower_b, b.upper_A, b.upper_b], [c, r], [center, radius])
        for g, w in zip(got, (want.lower_A, want.lower_b, want.upper_A, want.upper_b), strict=True):
            close(g, w)


@pytest.mark.parametrize(("n_in", "hidden", "n_out"), SHAPES)
def test_batched_numpy_crown_is_the_crown_of_each_box(n_in: int, hidden: tuple[int, ...], n_out: int) -> None:
    # the batched kernels (fused first step, chunks) against one box at a time
    net = random_net(7, n_in, hidden, n_out)
    rng = np.random.default_rng(2)
    c, r = rng.normal(size=(300, n_in)), rng.uniform(0, 1, (300, n_in))
    batch = crown(net, Box(c - r, c + r))
    for k in (0, 131, 299):
        one = crown(net, Box(c[k] - r[k], c[k] + r[k]))
        close(batch.lower_A[k], one.lower_A)
        close(batch.upper_b[k], one.upper_b)


@pytest.mark.parametrize("hidden", [(), (4,), (6, 5), (3, 8, 4)])
def test_step_bounds_sx_is_numpy_step_bounds(hidden: tuple[int, ...]) -> None:
    dyn = random_nndm(3, 2, 2, hidden)
    c, r = ca.MX.sym("c", 4), ca.MX.sym("r", 4)
    b = step_bounds_sx(dyn, c, r)
    rng = np.random.default_rng(3)
    center, radius = rng.normal(size=4), rng.uniform(0, 1, 4)
    box = Box(center - radius, center + radius)
    want = step_bounds(dyn, Box(box.lower[:2], box.upper[:2]), Box(box.lower[2:], box.upper[2:]))
    got = evaluate([b.lower_A, b.lower_b, b.upper_A, b.upper_b], [c, r], [center, radius])
    for g, w in zip(got, (want.lower_A, want.lower_b, want.upper_A, want.upper_b), strict=True):
        close(g, w)


@pytest.mark.parametrize(("hidden", "horizon"), [((), 3), ((5,), 2), ((6, 4), 4), ((3, 7, 5), 3)])
@pytest.mark.parametrize("kind", ["SX", "MX"])
def test_recursion_boxes_sx_are_numpy_recursion_boxes(hidden: tuple[int, ...], horizon: int, kind: str) -> None:
    dyn = random_nndm(4, 2, 1, hidden)
    eps = np.array([0.2])
    f = reach_function(dyn, horizon, eps, symbolic=kind)
    rng = np.random.default_rng(4)
    for _ in range(2):
        x, us = rng.normal(size=2) * 0.5, rng.normal(size=(horizon, 1))
        want = _reach_recursion(dyn, Box.point(x), control_boxes(dyn, us, eps))
        lower, upper = f(x, us.reshape(-1))
        for i, box in enumerate(want.boxes):
            close(np.array(lower)[:, i], box.lower)
            close(np.array(upper)[:, i], box.upper)


def test_recursion_boxes_sx_of_an_sx_point_are_the_mx_ones() -> None:
    dyn = random_nndm(5, 2, 2, (4, 4))
    x, u0, u1 = ca.SX.sym("x", 2), ca.SX.sym("u0", 2), ca.SX.sym("u1", 2)
    boxes = recursion_boxes_sx(dyn, x, [u0, u1], np.array([0.1, 0.05]))
    got = evaluate([boxes[1][0], boxes[1][1]], [x, u0, u1], [np.array([0.1, -0.2]), np.ones(2), -np.ones(2)])
    want = _reach_recursion(dyn, Box.point([0.1, -0.2]), control_boxes(dyn, [[1.0, 1.0], [-1.0, -1.0]], [0.1, 0.05]))
    close(got[0], want.boxes[1].lower)
    close(got[1], want.boxes[1].upper)


def test_theorem_1_substitution_on_casadi_is_the_numpy_one() -> None:
    rng = np.random.default_rng(6)
    nx, nu = 3, 2
    stacked = [rng.normal(size=(1, 2 * nx, nx + nu + 1)) for _ in range(4)]
    want = substitute_steps(stacked, nx)
    got = np.array(ca.evalf(substitute_steps([ca.DM(s[0]) for s in stacked], nx, CASADI)))
    close(got, want[0])


@pytest.mark.parametrize(("hidden", "horizon"), [((3,), 2), ((8,), 1), ((6, 5), 2), ((4, 6, 3), 2)])
def test_cell_bounds_are_numpy_crown_and_theorem_1(hidden: tuple[int, ...], horizon: int) -> None:
    # Up to two steps the cell search's forward substitution is Theorem 1's backward one;
    # its second box is also intersected with the one-step concretization, so it lies inside.
    dyn = random_nndm(8, 2, 2, hidden)
    net = net_of(dyn)
    rng = np.random.default_rng(8)
    B, nu = 5, 2
    x = rng.normal(size=2) * 0.3
    lo = rng.uniform(-1.5, 0.5, (B, horizon, nu))
    hi = lo + rng.uniform(0, 1, (B, horizon, nu))
    shift = rng.normal(size=(horizon, nu)) * 0.1
    copies = cell_bounds(net, x, lo, hi, shift)
    for k, cb in enumerate(copies):
        ctrl = [Box(lo[k, i] + shift[i], hi[k, i] + shift[i]) for i in range(horizon)]
        want = _reach_recursion(dyn, Box.point(x), ctrl)
        R = Box.point(x)
        for i in range(horizon):
            dom = Box.product(R, ctrl[i])
            pre, _, _ = crown_preactivations(dyn.net, dom.lower[None], dom.upper[None])
            for (glo, ghi), (wlo, whi) in zip(cb.pre[i], pre, strict=True):
                close(glo, wlo[0])
                close(ghi, whi[0])
            R = Box(cb.slo[i], cb.shi[i])
        close(cb.slo[0], want.boxes[0].lower)
        close(cb.shi[0], want.boxes[0].upper)
        W_lo, b_lo, W_up, b_up = recursion_bounds(want.step_bounds, 2)
        # in the unshifted controls, x_0 folded into the bias
        sv = shift.reshape(-1)
        Ll, ll, Lu, lu = cb.lins[-1]
        close(Ll, W_lo[0][:, 2:])
        close(Lu, W_up[0][:, 2:])
        close(ll, b_lo[0] + W_lo[0][:, :2] @ x + W_lo[0][:, 2:] @ sv)
        close(lu, b_up[0] + W_up[0][:, :2] @ x + W_up[0][:, 2:] @ sv)
        last = want.boxes[-1]
        assert np.all(cb.slo[-1] >= last.lower - TOL) and np.all(cb.shi[-1] <= last.upper + TOL)


@pytest.mark.parametrize("hidden", [(), (5,), (6, 4), (3, 7, 5)])
def test_unrolled_one_step_is_numpy_crown(hidden: tuple[int, ...]) -> None:
    dyn = random_nndm(9, 2, 1, hidden)
    rng = np.random.default_rng(9)
    x0 = Box.linf(rng.normal(size=2) * 0.5, 0.3)
    ctrl = [Box([-0.4], [0.7])]
    graph = build_graph(dyn, 1)
    inputs = graph.input_boxes(x0, ctrl)
    pre = graph_crown_preactivations(graph, inputs)
    dom = Box.product(x0, ctrl[0])
    want_pre, _, _ = crown_preactivations(dyn.net, dom.lower[None], dom.upper[None])
    for layer, (wlo, whi) in enumerate(want_pre):
        close(pre["z", 0, layer].lower, wlo[0])
        close(pre["z", 0, layer].upper, whi[0])
    gb = graph_crown(graph, inputs, graph.state(1))
    want = step_bounds(dyn, x0, ctrl[0])
    close(gb.lower_A["x", 0], want.lower_A[:, :2])
    close(gb.upper_A["u", 0], want.upper_A[:, 2:])
    close(gb.lower_b, want.lower_b)
    close(gb.upper_b, want.upper_b)
