"""Tests of encode_network: exactness by fixing inputs, brute-force maxima, cvxpy composition."""

from __future__ import annotations

import itertools
import re

import numpy as np
import pytest
from scipy.optimize import linprog

from milpreach.core.errors import ShapeError, ValidationError
from milpreach.core.network import ReLUNetwork
from milpreach.core.sets import Box
from milpreach.encoders import NetworkEncoding, encode_network
from milpreach.solvers.highs import solve_milp


def random_net(seed: int, widths: tuple[int, ...]) -> ReLUNetwork:
    rng = np.random.default_rng(seed)
    return ReLUNetwork(
        [rng.normal(size=(o, i)) for i, o in itertools.pairwise(widths)],
        [rng.normal(size=o) * 0.5 for o in widths[1:]],
    )


@pytest.mark.parametrize("bounds", ["ibp", "crown", "obbt"])
@pytest.mark.parametrize("widths", [(3, 6, 5, 2), (2, 4, 1), (3, 2)])
def test_fixed_inputs_reproduce_forward(bounds: str, widths: tuple[int, ...]) -> None:
    net = random_net(0, widths)
    box = Box([-1.0] * widths[0], [1.0] * widths[0])
    enc = encode_network(net, box, bounds=bounds)
    assert isinstance(enc, NetworkEncoding)
    rng = np.random.default_rng(1)
    for x in box.sample(5, rng):
        res = solve_milp(enc.fix_inputs(x))
        assert res.x is not None
        np.testing.assert_allclose(enc.outputs(res.x), net.forward(x), atol=1e-7)
        np.testing.assert_allclose(enc.inputs(res.x), x, atol=1e-12)
        assert enc.output_error(res.x) < 1e-7
        # the forward assignment is feasible and reads back the same outputs
        a = enc.assignment(x)
        np.testing.assert_allclose(enc.outputs(a), net.forward(x), atol=1e-12)


def brute_force_max(net: ReLUNetwork, box: Box, j: int) -> float:
    """Max of output j over the box by one LP per activation pattern of the one hidden layer."""
    (W0, W1), (b0, b1) = net.weights, net.biases
    best = -np.inf
    for pattern in itertools.product([0.0, 1.0], repeat=W0.shape[0]):
        d = np.array(pattern)
        # y_j = W1[j] diag(d) (W0 x + b0) + b1[j]; active: W0 x + b0 >= 0; inactive: <= 0
        c = -(W1[j] * d) @ W0
        sign = np.where(d > 0, -1.0, 1.0)
        res = linprog(c, A_ub=sign[:, None] * W0, b_ub=-sign * b0, bounds=list(zip(box.lower, box.upper, strict=True)))
        if res.status == 0:
            best = max(best, -res.fun + (W1[j] * d) @ b0 + b1[j])
    return float(best)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_exact_max_equals_brute_force(seed: int) -> None:
    net = random_net(seed, (2, 5, 2))
    box = Box([-1.0, -0.5], [1.0, 1.5])
    enc = encode_network(net, box)
    solver = enc.to_highs()
    for j in range(2):
        res = solver.solve(enc.output_objective(j), sense="max")
        assert res.objective == pytest.approx(brute_force_max(net, box, j), abs=1e-6)
        assert res.x is not None and enc.output_error(res.x) < 1e-7


def test_weighted_objective_and_relaxation_bound_the_optimum() -> None:
    net = random_net(3, (3, 8, 2))
    box = Box.linf(np.zeros(3), 1.0)
    enc = encode_network(net, box)
    c = enc.output_objective([1.0, -2.0])
    exact = solve_milp(enc.model, objective=c, sense="max")
    relaxed = solve_milp(enc.relaxed().model, objective=c, sense="max")
    assert relaxed.objective >= exact.objective - 1e-7
    samples = box.sample(2000, np.random.default_rng(0))
    assert exact.objective >= float((net.forward(samples) @ [1.0, -2.0]).max()) - 1e-9
    assert np.all(enc.output_bounds().lower <= net.forward(samples).min(axis=0) + 1e-9)


def test_cvxpy_emission_composes_with_user_constraints() -> None:
    cp = pytest.importorskip("cvxpy")
    net = random_net(4, (2, 6, 2))
    box = Box([-1.0, -1.0], [1.0, 1.0])
    enc = encode_network(net, box)
    v, cons = enc.to_cvxpy()
    # the user's own problem: max y_1 with x_0 <= 0 and y_0 >= its value at the origin
    y0_origin = float(net.forward([0.0, 0.0])[0])
    prob = cp.Problem(cp.Maximize(v["output"][1]), [*cons, v["input"][0] <= 0, v["output"][0] >= y0_origin])
    prob.solve(solver="HIGHS")
    x = np.asarray(v["input"].value)
    y = net.forward(x)
    assert x[0] <= 1e-7 and y[0] >= y0_origin - 1e-6
    np.testing.assert_allclose(np.asarray(v["output"].value), y, atol=1e-6)
    # the same problem by sampling never beats it
    s = box.sample(4000, np.random.default_rng(5))
    s = s[s[:, 0] <= 0]
    ys = net.forward(s)
    assert prob.value >= ys[ys[:, 0] >= y0_origin, 1].max() - 1e-7


def test_repr_and_bounds_accessors() -> None:
    net = random_net(5, (2, 4, 3, 1))
    enc = encode_network(net, Box([0.0, 0.0], [1.0, 1.0]), bounds="ibp")
    assert repr(enc).startswith("NetworkEncoding(widths=(2, 4, 3, 1), bounds='ibp'")
    assert enc.preactivation_bounds(1).dim == 3
    assert enc.input_columns().shape == (2,) and enc.output_columns().shape == (1,)
    assert enc.n_binaries == enc.stats.n_binaries


def test_errors_name_the_argument() -> None:
    net = random_net(6, (2, 3, 1))
    with pytest.raises(ShapeError, match=re.escape("`input_box` has dimension 3; expected 2.")):
        encode_network(net, Box.linf(np.zeros(3), 1.0))
    with pytest.raises(
        ValidationError, match=re.escape("`bounds` must be one of ['ibp', 'crown', 'unrolled', 'obbt']")
    ):
        encode_network(net, Box.linf(np.zeros(2), 1.0), bounds="milp")
    with pytest.raises(TypeError, match=re.escape("`net` must be a ReLUNetwork; got list.")):
        encode_network([1], Box.linf(np.zeros(2), 1.0))  # type: ignore[arg-type]
    enc = encode_network(net, Box.linf(np.zeros(2), 1.0))
    with pytest.raises(
        ValidationError, match=re.escape("`weights` as an output index must be an integer in [0, 1); got 3.")
    ):
        enc.output_objective(3)
    with pytest.raises(ShapeError, match=re.escape("`weights` has shape (2,); expected (1,) or an output index.")):
        enc.output_objective([1.0, 2.0])
    with pytest.raises(ShapeError, match=re.escape("`x` has shape (3,); expected (2,).")):
        enc.fix_inputs([0.0, 0.0, 0.0])
    with pytest.raises(ValidationError, match=re.escape("`layer` must be an integer in [0, 0]; got 1.")):
        enc.preactivation_bounds(1)
