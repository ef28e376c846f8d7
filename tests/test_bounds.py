"""IBP and CROWN: hand-checked values, agreement with the reference, soundness, batching."""

from __future__ import annotations

import re

import numpy as np
import pytest
from conftest import random_box, random_network
from hypothesis import given, settings
from hypothesis import strategies as st
from reference_crown import ref_crown, ref_ibp

from milpreach.bounds import LinearBounds, crown, ibp
from milpreach.bounds.crown import crown_preactivations, relu_relaxation
from milpreach.core.errors import ShapeError
from milpreach.core.network import ReLUNetwork
from milpreach.core.sets import Box

TOL = 1e-9


def assert_pointwise_sound(lin: LinearBounds, net: ReLUNetwork, Z: np.ndarray) -> None:
    """lower(z) <= f(z) <= upper(z) at every sample, up to a rounding tolerance."""
    F = net.forward(Z)
    lo, hi = lin.evaluate(Z)
    scale = max(1.0, float(np.abs(F).max()))
    assert np.all(lo <= F + TOL * scale), float((lo - F).max())
    assert np.all(hi + TOL * scale >= F), float((F - hi).max())


# ---------------------------------------------------------------------- hand-checked networks
def test_sign_net_ibp_is_exact(sign_net):
    out = ibp(sign_net, Box([-1.0], [2.0]))
    np.testing.assert_allclose(out.lower, [-1.0], atol=1e-15)
    np.testing.assert_allclose(out.upper, [2.0], atol=1e-15)


def test_sign_net_crown_lines_by_hand(sign_net):
    lin = crown(sign_net, Box([-1.0], [2.0]))
    np.testing.assert_allclose(lin.upper_A, [[2 / 3]], atol=1e-15)
    np.testing.assert_allclose(lin.upper_b, [2 / 3], atol=1e-15)
    np.testing.assert_allclose(lin.lower_A, [[4 / 3]], atol=1e-15)
    np.testing.assert_allclose(lin.lower_b, [-2 / 3], atol=1e-15)
    box = lin.box()
    np.testing.assert_allclose(box.lower, [-2.0], atol=1e-15)
    np.testing.assert_allclose(box.upper, [2.0], atol=1e-15)


def test_crown_is_not_always_inside_ibp(sign_net):
    # CROWN ⊆ IBP is not a theorem: on the sign network CROWN's lower bound is -2 < -1.
    box = Box([-1.0], [2.0])
    assert crown(sign_net, box).box().lower[0] < ibp(sign_net, box).lower[0] - 0.5


def test_net_221_by_hand(net_221):
    box = Box([-1.0, -1.0], [1.0, 1.0])
    out = ibp(net_221, box)
    np.testing.assert_allclose([out.lower[0], out.upper[0]], [0.0, 4.0], atol=1e-15)
    lin = crown(net_221, box)
    np.testing.assert_allclose(lin.upper_A, [[1.0, 0.0]], atol=1e-15)
    np.testing.assert_allclose(lin.upper_b, [2.0], atol=1e-15)
    np.testing.assert_allclose(lin.lower_A, [[0.0, 0.0]], atol=1e-15)
    np.testing.assert_allclose(lin.lower_b, [0.0], atol=1e-15)
    np.testing.assert_allclose([lin.box().lower[0], lin.box().upper[0]], [0.0, 3.0], atol=1e-15)


@pytest.mark.parametrize(
    ("lo", "hi", "expected"),
    [
        (-1.0, 2.0, (2 / 3, 2 / 3, 1.0)),  # unstable, u > -l: lower slope 1
        (-2.0, 1.0, (1 / 3, 2 / 3, 0.0)),  # unstable, u < -l: lower slope 0
        (-1.0, 1.0, (0.5, 0.5, 0.0)),  # u == -l is not u > -l: slope 0
        (0.0, 3.0, (1.0, 0.0, 1.0)),  # l >= 0: identity
        (0.5, 3.0, (1.0, 0.0, 1.0)),
        (-3.0, 0.0, (0.0, 0.0, 0.0)),  # u <= 0: zero
        (-3.0, -1.0, (0.0, 0.0, 0.0)),
    ],
)
def test_relu_relaxation_cases(lo, hi, expected):
    su, tu, sl = relu_relaxation(np.array([lo]), np.array([hi]))
    np.testing.assert_allclose([su[0], tu[0], sl[0]], expected, atol=1e-15)


def test_affine_network_is_exact(make_net):
    net = make_net(3, [4, 3])  # no hidden layer: f(z) = W z + b
    box = random_box(np.random.default_rng(0), 4)
    lin = crown(net, box)
    np.testing.assert_allclose(lin.lower_A, net.weights[0], atol=1e-15)
    np.testing.assert_allclose(lin.upper_A, net.weights[0], atol=1e-15)
    np.testing.assert_allclose(lin.lower_b, net.biases[0], atol=1e-15)
    out = ibp(net, box)
    np.testing.assert_allclose(out.lower, lin.box().lower, atol=1e-12)
    np.testing.assert_allclose(out.upper, lin.box().upper, atol=1e-12)


def test_point_box_is_exact(make_net):
    net = make_net(4, [3, 8, 8, 2])
    x = np.array([0.3, -0.2, 1.1])
    for out in (ibp(net, Box.point(x)), crown(net, Box.point(x)).box()):
        np.testing.assert_allclose(out.lower, net.forward(x), atol=1e-12)
        np.testing.assert_allclose(out.upper, net.forward(x), atol=1e-12)


# ---------------------------------------------------------------------- against the reference
ARCHS = [
    [2, 3, 1],
    [3, 8, 2],
    [2, 5, 5, 3],
    [4, 16, 8, 2],
    [3, 6, 6, 6, 2],
    [2, 4, 7, 5, 4, 3],
    [5, 12, 12, 12, 12, 1],
]


@pytest.mark.parametrize("widths", ARCHS, ids=lambda w: "-".join(map(str, w)))
@pytest.mark.parametrize("seed", [0, 1])
def test_crown_and_ibp_match_reference(widths, seed):
    rng = np.random.default_rng(100 * seed + len(widths))
    net = random_network(rng, widths, scale=1.5)
    box = random_box(rng, widths[0])
    ref = ref_crown(net.weights, net.biases, box.lower, box.upper)
    lin = crown(net, box)
    np.testing.assert_allclose(lin.lower_A, ref.lower_A, rtol=0, atol=TOL)
    np.testing.assert_allclose(lin.upper_A, ref.upper_A, rtol=0, atol=TOL)
    np.testing.assert_allclose(lin.lower_b, ref.lower_b, rtol=0, atol=TOL)
    np.testing.assert_allclose(lin.upper_b, ref.upper_b, rtol=0, atol=TOL)
    np.testing.assert_allclose(lin.box().lower, ref.lower, rtol=0, atol=TOL)
    np.testing.assert_allclose(lin.box().upper, ref.upper, rtol=0, atol=TOL)
    pre, _, _ = crown_preactivations(net, box.lower[None], box.upper[None])
    assert len(pre) == len(ref.pre)
    for (lo, hi), (rlo, rhi) in zip(pre, ref.pre):
        np.testing.assert_allclose(lo[0], rlo, rtol=0, atol=TOL)
        np.testing.assert_allclose(hi[0], rhi, rtol=0, atol=TOL)
    rlo, rhi = ref_ibp(net.weights, net.biases, box.lower, box.upper)
    out = ibp(net, box)
    np.testing.assert_allclose(out.lower, rlo, rtol=0, atol=TOL)
    np.testing.assert_allclose(out.upper, rhi, rtol=0, atol=TOL)


@pytest.mark.parametrize("widths", ARCHS[1:5], ids=lambda w: "-".join(map(str, w)))
def test_batched_crown_and_ibp_match_reference(widths):
    rng = np.random.default_rng(7 + len(widths))
    net = random_network(rng, widths)
    centers = rng.normal(size=(5, widths[0]))
    boxes = Box.linf(centers, rng.uniform(0.05, 1.0, size=(5, widths[0])))
    lin = crown(net, boxes)
    out = ibp(net, boxes)
    assert lin.is_batch and lin.lower_A.shape == (5, widths[-1], widths[0])
    for i in range(5):
        ref = ref_crown(net.weights, net.biases, boxes.lower[i], boxes.upper[i])
        np.testing.assert_allclose(lin.lower_A[i], ref.lower_A, rtol=0, atol=TOL)
        np.testing.assert_allclose(lin.upper_A[i], ref.upper_A, rtol=0, atol=TOL)
        np.testing.assert_allclose(lin.lower_b[i], ref.lower_b, rtol=0, atol=TOL)
        np.testing.assert_allclose(lin.upper_b[i], ref.upper_b, rtol=0, atol=TOL)
        np.testing.assert_allclose(lin.box().lower[i], ref.lower, rtol=0, atol=TOL)
        np.testing.assert_allclose(lin.box().upper[i], ref.upper, rtol=0, atol=TOL)
        rlo, rhi = ref_ibp(net.weights, net.biases, boxes.lower[i], boxes.upper[i])
        np.testing.assert_allclose(out.lower[i], rlo, rtol=0, atol=TOL)
        np.testing.assert_allclose(out.upper[i], rhi, rtol=0, atol=TOL)


def test_linear_bounds_box_is_corollary_1(make_net):
    # A c ± |A| r + b (center/radius) equals (A)+ l + (A)- u + b (the paper's Corollary 1).
    net = make_net(11, [3, 10, 10, 4])
    box = random_box(np.random.default_rng(11), 3)
    lin = crown(net, box)
    lo = np.maximum(lin.lower_A, 0) @ box.lower + np.minimum(lin.lower_A, 0) @ box.upper + lin.lower_b
    hi = np.maximum(lin.upper_A, 0) @ box.upper + np.minimum(lin.upper_A, 0) @ box.lower + lin.upper_b
    np.testing.assert_allclose(lin.box().lower, lo, rtol=0, atol=1e-12)
    np.testing.assert_allclose(lin.box().upper, hi, rtol=0, atol=1e-12)


# ---------------------------------------------------------------------- batching
def test_batched_crown_equals_loop_of_single_calls(make_net):
    net = make_net(5, [4, 16, 16, 3], scale=1.3)
    rng = np.random.default_rng(5)
    n = 300  # more than one internal chunk of the batched implementation
    boxes = Box.linf(rng.normal(size=(n, 4)), rng.uniform(0.0, 1.0, size=(n, 4)))
    lin = crown(net, boxes)
    out = ibp(net, boxes)
    for i in range(0, n, 7):
        single = crown(net, boxes[i])
        np.testing.assert_allclose(lin.lower_A[i], single.lower_A, rtol=0, atol=1e-12)
        np.testing.assert_allclose(lin.upper_A[i], single.upper_A, rtol=0, atol=1e-12)
        np.testing.assert_allclose(lin.lower_b[i], single.lower_b, rtol=0, atol=1e-12)
        np.testing.assert_allclose(lin.upper_b[i], single.upper_b, rtol=0, atol=1e-12)
        sb = ibp(net, boxes[i])
        np.testing.assert_allclose(out.lower[i], sb.lower, rtol=0, atol=1e-12)
        np.testing.assert_allclose(out.upper[i], sb.upper, rtol=0, atol=1e-12)
    item = lin[3]
    assert not item.is_batch and item.domain.dim == 4
    np.testing.assert_allclose(item.box().lower, lin.box().lower[3], atol=1e-12)


# ---------------------------------------------------------------------- soundness by sampling
@pytest.mark.parametrize("seed", range(16))
def test_ibp_and_crown_sound_by_sampling(seed):
    rng = np.random.default_rng(1000 + seed)
    depth = 1 + seed % 4
    widths = [int(rng.integers(1, 5)), *(int(rng.integers(2, 17)) for _ in range(depth)), int(rng.integers(1, 4))]
    net = random_network(rng, widths, scale=float(rng.uniform(0.5, 2.5)))
    box = random_box(rng, widths[0], radius=2.0)
    Z = np.vstack([box.sample(20_000, rng), box.vertices()[: 2 ** min(widths[0], 4)]])
    F = net.forward(Z)
    out = ibp(net, box)
    lin = crown(net, box)
    for b in (out, lin.box()):
        tol = TOL * max(1.0, float(np.abs([b.lower, b.upper]).max()))
        assert b.contains(F, tol=tol).all()
    assert_pointwise_sound(lin, net, Z)


@settings(max_examples=60, derandomize=True, deadline=None, database=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    widths=st.lists(st.integers(1, 6), min_size=2, max_size=5),
    radius=st.floats(0.0, 3.0),
    scale=st.floats(0.1, 3.0),
)
def test_property_sound_and_matches_reference(seed, widths, radius, scale):
    rng = np.random.default_rng(seed)
    net = random_network(rng, widths, scale=scale)
    box = Box.linf(rng.normal(size=widths[0]), radius * rng.random(widths[0]))
    lin = crown(net, box)
    out = ibp(net, box)
    Z = np.vstack([box.sample(500, rng), box.vertices()[:16]])
    F = net.forward(Z)
    tol = TOL * max(1.0, float(np.abs(F).max()))
    assert out.contains(F, tol=tol).all()
    assert lin.box().contains(F, tol=tol).all()
    assert_pointwise_sound(lin, net, Z)
    ref = ref_crown(net.weights, net.biases, box.lower, box.upper)
    np.testing.assert_allclose(lin.box().lower, ref.lower, rtol=0, atol=TOL * max(1.0, np.abs(ref.lower).max()))
    np.testing.assert_allclose(lin.box().upper, ref.upper, rtol=0, atol=TOL * max(1.0, np.abs(ref.upper).max()))


# ---------------------------------------------------------------------- bad input
def test_bound_methods_reject_wrong_box_dimension(net_221):
    box = Box([0.0, 0.0, 0.0], [1.0, 1.0, 1.0])
    msg = "`box` has dimension 3; expected 2 to match the network's inputs."
    for method in (ibp, crown):
        with pytest.raises(ShapeError, match=re.escape(msg)):
            method(net_221, box)


def test_bound_methods_reject_non_box_and_non_network(net_221):
    with pytest.raises(TypeError, match=re.escape("`box` must be a milpreach Box; got ndarray.")):
        crown(net_221, np.zeros(2))
    with pytest.raises(TypeError, match=re.escape("`net` must be a ReLUNetwork; got list.")):
        ibp([[1.0]], Box([0.0], [1.0]))
