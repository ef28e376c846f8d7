"""The CasADi CROWN recursion equals the numpy one, and IPOPT differentiates the right function."""

from __future__ import annotations

import re

import casadi as ca
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from milpreach.bounds.crown import relu_relaxation
from milpreach.bounds.reach import reach
from milpreach.control.ipopt.casadi_crown import (
    network_sx,
    nominal_rollout_sx,
    reach_function,
    relu_relaxation_sx,
)
from milpreach.core.errors import ShapeError, ValidationError
from milpreach.core.network import ReLUNetwork
from milpreach.core.nndm import NNDM


def random_nndm(rng: np.random.Generator, nx: int, nu: int, hidden: list[int], dt: float = 0.1) -> NNDM:
    widths = [nx + nu, *hidden, nx]
    Ws = [rng.normal(size=(widths[i + 1], widths[i])) / np.sqrt(widths[i]) for i in range(len(widths) - 1)]
    bs = [0.5 * rng.normal(size=widths[i + 1]) for i in range(len(widths) - 1)]
    return NNDM(ReLUNetwork(Ws, bs), nx, dt)


def numpy_boxes(dyn: NNDM, x: np.ndarray, us: np.ndarray, eps: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    boxes = reach(dyn, x, us, eps, method="recursion").boxes
    return np.stack([b.lower for b in boxes]), np.stack([b.upper for b in boxes])


def casadi_boxes(F: ca.Function, x: np.ndarray, us: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    lo, hi = F(x, us.reshape(-1))
    return np.asarray(lo).T, np.asarray(hi).T


@settings(derandomize=True, deadline=None, max_examples=25)
@given(
    seed=st.integers(0, 10_000),
    nx=st.integers(1, 3),
    nu=st.integers(1, 2),
    hidden=st.lists(st.integers(1, 7), min_size=0, max_size=3),
    horizon=st.integers(1, 4),
)
def test_casadi_boxes_equal_numpy_recursion(seed: int, nx: int, nu: int, hidden: list[int], horizon: int) -> None:
    # Covers affine networks (no hidden layer), the one-relaxation fast path (one hidden
    # layer feeding a second) and the general backward pass (three hidden layers).
    # Both expression graphs (matrix MX, the default, and scalar SX) build the same boxes.
    rng = np.random.default_rng(seed)
    dyn = random_nndm(rng, nx, nu, hidden)
    eps = rng.uniform(0.0, 0.6, size=nu)
    fns = {kind: reach_function(dyn, horizon, eps, symbolic=kind) for kind in ("MX", "SX")}
    assert fns["MX"].is_a("MXFunction") and fns["SX"].is_a("SXFunction")
    for _ in range(4):
        x = rng.normal(size=nx)
        us = rng.normal(size=(horizon, nu))
        nlo, nhi = numpy_boxes(dyn, x, us, eps)
        for F in fns.values():
            lo, hi = casadi_boxes(F, x, us)
            np.testing.assert_allclose(lo, nlo, rtol=0, atol=1e-9)
            np.testing.assert_allclose(hi, nhi, rtol=0, atol=1e-9)


def test_pendulum_size_network_matches_numpy_and_contains_samples() -> None:
    rng = np.random.default_rng(7)
    dyn = random_nndm(rng, 2, 1, [32, 32])
    eps = np.array([0.1])
    F = reach_function(dyn, 3, eps)
    x = np.array([0.4, -0.3])
    us = rng.uniform(-2, 2, size=(3, 1))
    lo, hi = casadi_boxes(F, x, us)
    nlo, nhi = numpy_boxes(dyn, x, us, eps)
    np.testing.assert_allclose(lo, nlo, rtol=0, atol=1e-9)
    np.testing.assert_allclose(hi, nhi, rtol=0, atol=1e-9)
    ws = rng.uniform(-eps, eps, size=(2000, 3, 1))
    traj = dyn.rollout(x, np.broadcast_to(us, ws.shape), ws)[:, 1:]
    assert np.all(traj >= lo - 1e-9) and np.all(traj <= hi + 1e-9)


def test_zero_eps_boxes_collapse_to_the_nominal_trajectory() -> None:
    rng = np.random.default_rng(3)
    dyn = random_nndm(rng, 2, 1, [6, 6])
    F = reach_function(dyn, 3, 0.0)
    x = np.array([0.2, 0.1])
    us = rng.normal(size=(3, 1))
    lo, hi = casadi_boxes(F, x, us)
    nominal = dyn.rollout(x, us)[1:]
    np.testing.assert_allclose(lo, nominal, atol=1e-9)
    np.testing.assert_allclose(hi, nominal, atol=1e-9)


def test_gradient_of_boxes_matches_finite_differences_of_numpy() -> None:
    # IPOPT works with CasADi's derivative; away from the stability switches it must be
    # the derivative of the numpy boxes.
    rng = np.random.default_rng(11)
    dyn = random_nndm(rng, 2, 2, [8, 8])
    eps = np.array([0.05, 0.1])
    N = 2
    F = reach_function(dyn, N, eps)
    u = ca.SX.sym("u", N * 2)
    x = ca.SX.sym("x", 2)
    lo, hi = F(x, u)
    J = ca.Function("J", [x, u], [ca.jacobian(ca.vertcat(ca.vec(lo), ca.vec(hi)), u)])
    x0 = np.array([0.3, -0.1])
    u0 = rng.normal(size=(N, 2))
    h = 1e-6
    numeric = np.empty((2 * 2 * N, N * 2))
    for j in range(N * 2):
        du = np.zeros(N * 2)
        du[j] = h
        plus = numpy_boxes(dyn, x0, (u0.reshape(-1) + du).reshape(N, 2), eps)
        minus = numpy_boxes(dyn, x0, (u0.reshape(-1) - du).reshape(N, 2), eps)
        # vec() of an (n_x, N) CasADi matrix is column-major: step by step
        numeric[:, j] = np.concatenate([((plus[k] - minus[k]) / (2 * h)).reshape(-1) for k in range(2)])
    analytic = np.asarray(J(x0, u0.reshape(-1)))
    np.testing.assert_allclose(analytic, numeric, atol=1e-5)


def test_relu_relaxation_cases_match_numpy() -> None:
    # stable active, stable inactive, boundaries lo = 0 and hi = 0, the adaptive tie hi = -lo,
    # and unstable neurons either side of it
    lo = np.array([0.5, -2.0, 0.0, -1.0, -1.0, -1.0, -3.0, 0.0])
    hi = np.array([2.0, -0.5, 1.0, 0.0, 1.0, 2.0, 1.0, 0.0])
    su, tu, sl = relu_relaxation(lo[None], hi[None])
    a, b = ca.SX.sym("a", lo.size), ca.SX.sym("b", hi.size)
    f = ca.Function("relax", [a, b], list(relu_relaxation_sx(a, b)))
    got = [np.asarray(v).reshape(-1) for v in f(lo, hi)]
    np.testing.assert_array_equal(got[0], su[0])
    np.testing.assert_array_equal(got[1], tu[0])
    np.testing.assert_array_equal(got[2], sl[0])


def test_network_and_rollout_expressions_match_numpy() -> None:
    rng = np.random.default_rng(5)
    dyn = random_nndm(rng, 2, 1, [5, 4])
    z = ca.SX.sym("z", 3)
    f = ca.Function("f", [z], [network_sx(dyn.net, z)])
    Z = rng.normal(size=(20, 3))
    np.testing.assert_allclose(np.asarray(f(Z.T)).T, dyn.net.forward(Z), atol=1e-12)
    x, u = ca.SX.sym("x", 2), ca.SX.sym("u", 3)
    xs = nominal_rollout_sx(dyn, x, [u[i] for i in range(3)])
    roll = ca.Function("roll", [x, u], [ca.horzcat(*xs)])
    x0, us = rng.normal(size=2), rng.normal(size=(3, 1))
    np.testing.assert_allclose(np.asarray(roll(x0, us.reshape(-1))).T, dyn.rollout(x0, us), atol=1e-12)


def test_reach_function_validates_its_input() -> None:
    rng = np.random.default_rng(0)
    dyn = random_nndm(rng, 2, 1, [3])
    with pytest.raises(TypeError, match=re.escape("`dyn` must be an NNDM; got ReLUNetwork.")):
        reach_function(dyn.net, 1, 0.1)  # type: ignore[arg-type]
    with pytest.raises(ValidationError, match=re.escape("`horizon` must be an integer >= 1; got 0.")):
        reach_function(dyn, 0, 0.1)
    with pytest.raises(ValidationError, match=re.escape("`eps` must be a finite number >= 0; got -0.1.")):
        reach_function(dyn, 1, -0.1)
    with pytest.raises(ShapeError, match=re.escape("`eps` has shape (2,); expected a scalar or (1,)")):
        reach_function(dyn, 1, [0.1, 0.2])
    with pytest.raises(ValidationError, match=re.escape("`symbolic` must be one of 'MX', 'SX'; got 'sx'.")):
        reach_function(dyn, 1, 0.1, symbolic="sx")


def test_mx_reach_function_embeds_in_an_sx_graph() -> None:
    # an MX function called on SX symbols is inlined as scalar operations: same boxes
    rng = np.random.default_rng(2)
    dyn = random_nndm(rng, 2, 1, [6, 5])
    F = reach_function(dyn, 2, 0.2)
    x, u = ca.SX.sym("x", 2), ca.SX.sym("u", 2)
    lo, hi = F(x, u)
    inlined = ca.Function("inlined", [x, u], [lo, hi])
    assert inlined.is_a("SXFunction")
    x0, us = rng.normal(size=2), rng.normal(size=(2, 1))
    for got, want in zip(casadi_boxes(inlined, x0, us), numpy_boxes(dyn, x0, us, np.array([0.2])), strict=True):
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-9)
