"""ReLUNetwork, NNDM and Box: import from torch, save/load, jacobian, and every bad-input message."""

from __future__ import annotations

import itertools
import re

import numpy as np
import pytest
import torch

from milpreach.core.errors import ShapeError, UnsupportedLayerError, ValidationError
from milpreach.core.network import ReLUNetwork
from milpreach.core.nndm import NNDM
from milpreach.core.sets import Box

nn = torch.nn


def torch_forward(module, X: np.ndarray) -> np.ndarray:
    with torch.no_grad():
        return module.double()(torch.from_numpy(X)).numpy()


# ---------------------------------------------------------------------- from_torch
def test_from_torch_matches_torch_forward():
    torch.manual_seed(0)
    seq = nn.Sequential(nn.Linear(3, 16), nn.ReLU(), nn.Linear(16, 8), nn.ReLU(), nn.Linear(8, 2))
    net = ReLUNetwork.from_torch(seq)
    assert net.widths == (3, 16, 8, 2)
    X = np.random.default_rng(0).normal(size=(200, 3))
    np.testing.assert_allclose(net.forward(X), torch_forward(seq, X), rtol=0, atol=1e-12)


def test_from_torch_float32_weights_are_copied_exactly():
    torch.manual_seed(1)
    seq = nn.Sequential(nn.Linear(2, 5), nn.ReLU(), nn.Linear(5, 1))  # float32 parameters
    net = ReLUNetwork.from_torch(seq)
    assert net.weights[0].dtype == np.float64
    np.testing.assert_array_equal(net.weights[0], seq[0].weight.detach().double().numpy())


def test_from_torch_nested_identity_flatten_no_bias():
    torch.manual_seed(2)
    seq = nn.Sequential(
        nn.Flatten(),
        nn.Sequential(nn.Linear(4, 6, bias=False), nn.ReLU()),
        nn.Identity(),
        nn.Sequential(nn.Sequential(nn.Linear(6, 3), nn.ReLU())),
        nn.Linear(3, 2),
    )
    net = ReLUNetwork.from_torch(seq)
    assert net.widths == (4, 6, 3, 2)
    np.testing.assert_array_equal(net.biases[0], np.zeros(6))
    X = np.random.default_rng(2).normal(size=(50, 4))
    np.testing.assert_allclose(net.forward(X), torch_forward(seq, X), rtol=0, atol=1e-12)


def test_from_torch_merges_consecutive_linear_layers():
    torch.manual_seed(3)
    seq = nn.Sequential(nn.Linear(3, 7), nn.Linear(7, 5), nn.ReLU(), nn.Linear(5, 4), nn.Linear(4, 2))
    net = ReLUNetwork.from_torch(seq)
    assert net.widths == (3, 5, 2) and net.n_layers == 2
    X = np.random.default_rng(3).normal(size=(50, 3))
    np.testing.assert_allclose(net.forward(X), torch_forward(seq, X), rtol=0, atol=1e-12)


def test_from_torch_single_linear():
    lin = nn.Linear(3, 2)
    net = ReLUNetwork.from_torch(lin)
    assert net.n_layers == 1 and net.n_relu == 0
    X = np.random.default_rng(4).normal(size=(5, 3))
    np.testing.assert_allclose(net.forward(X), torch_forward(lin, X), rtol=0, atol=1e-12)


def test_to_torch_round_trip(make_net):
    net = make_net(5, [3, 8, 8, 2])
    back = ReLUNetwork.from_torch(net.to_torch())
    for a, b in zip(net.weights + net.biases, back.weights + back.biases):
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize(
    ("seq", "error", "msg"),
    [
        (
            lambda: nn.Sequential(nn.Linear(2, 3), nn.Tanh(), nn.Linear(3, 1)),
            UnsupportedLayerError,
            "layer 1 (Tanh) is not supported; from_torch accepts Linear, ReLU, Identity, Flatten and nested "
            "Sequential.",
        ),
        (
            lambda: nn.Sequential(nn.Linear(2, 3), nn.Sequential(nn.ReLU(), nn.Sigmoid()), nn.Linear(3, 1)),
            UnsupportedLayerError,
            "layer 1.1 (Sigmoid) is not supported;",
        ),
        (
            lambda: nn.Sequential(nn.ReLU(), nn.Linear(3, 1)),
            UnsupportedLayerError,
            "torch module: a ReLU must follow a Linear layer; the ReLU at position 0 "
            "(counting Linear and ReLU layers from 0) starts the network.",
        ),
        (
            lambda: nn.Sequential(nn.Linear(2, 3), nn.ReLU(), nn.ReLU(), nn.Linear(3, 1)),
            UnsupportedLayerError,
            "torch module: a ReLU must follow a Linear layer; the ReLU at position 2 "
            "(counting Linear and ReLU layers from 0) follows another ReLU.",
        ),
        (
            lambda: nn.Sequential(nn.Linear(3, 1), nn.ReLU()),
            UnsupportedLayerError,
            "torch module: the network must end with a Linear layer (no output ReLU).",
        ),
        (
            lambda: nn.Sequential(nn.Linear(3, 4), nn.Linear(3, 1)),
            ShapeError,
            "torch module: a Linear layer takes 3 inputs but follows one with 4 outputs.",
        ),
        (
            lambda: nn.Sequential(nn.Linear(2, 4), nn.ReLU(), nn.Linear(3, 1)),
            ShapeError,
            "`W[1]` has shape (1, 3); expected (1, 4) to match the 4 outputs of layer 0.",
        ),
        (
            lambda: nn.Tanh(),
            UnsupportedLayerError,
            "from_torch expects a torch.nn.Sequential of Linear/ReLU; got Tanh.",
        ),
    ],
)
def test_from_torch_bad_modules(seq, error, msg):
    with pytest.raises(error, match=re.escape(msg)):
        ReLUNetwork.from_torch(seq())


def test_unsupported_layer_is_also_a_not_implemented_error():
    with pytest.raises(NotImplementedError):
        ReLUNetwork.from_torch(nn.Sequential(nn.Linear(2, 2), nn.Tanh(), nn.Linear(2, 1)))


def test_from_torch_nan_weight():
    last = nn.Linear(2, 2)
    with torch.no_grad():
        last.weight[0, 0] = float("nan")
    with pytest.raises(ValidationError, match=re.escape("`W[1]` must be finite; `W[1][0, 0]` is nan.")):
        ReLUNetwork.from_torch(nn.Sequential(nn.Linear(2, 2), nn.ReLU(), last))


# ---------------------------------------------------------------------- constructor and forward
@pytest.mark.parametrize(
    ("weights", "biases", "error", "msg"),
    [
        ([], [], ValidationError, "`weights` must hold at least one layer; got an empty sequence."),
        (
            [np.ones((4, 2))],
            [],
            ShapeError,
            "`weights` has 1 layer(s) but `biases` has 0; expected one bias per weight matrix.",
        ),
        ([np.ones(4)], [np.zeros(4)], ShapeError, "`W[0]` must be 2-D (n_out, n_in); got shape (4,)."),
        (
            [np.ones((4, 2)), np.ones((1, 3))],
            [np.zeros(4), np.zeros(1)],
            ShapeError,
            "`W[1]` has shape (1, 3); expected (1, 4) to match the 4 outputs of layer 0.",
        ),
        ([np.ones((4, 2))], [np.zeros(3)], ShapeError, "`b[0]` has shape (3,); expected (4,) to match `W[0]`."),
        (
            [np.ones((0, 2))],
            [np.zeros(0)],
            ShapeError,
            "`W[0]` has shape (0, 2); every layer needs at least one input and output.",
        ),
        ([[[1.0, np.nan]]], [[0.0]], ValidationError, "`W[0]` must be finite; `W[0][0, 1]` is nan."),
        ([[[1.0, np.inf]]], [[0.0]], ValidationError, "`W[0]` must be finite; `W[0][0, 1]` is inf."),
        ([[[1.0, 2.0]]], [[-np.inf]], ValidationError, "`b[0]` must be finite; `b[0][0]` is -inf."),
        (
            [[["a"]]],
            [[0.0]],
            ValidationError,
            "`W[0]` must be an array of real numbers; got list: could not convert string to float: 'a'.",
        ),
    ],
)
def test_network_bad_weights(weights, biases, error, msg):
    with pytest.raises(error, match=re.escape(msg)):
        ReLUNetwork(weights, biases)


def test_network_is_immutable_and_copies(make_net):
    W = np.ones((2, 2))
    net = ReLUNetwork([W, np.ones((1, 2))], [np.zeros(2), np.zeros(1)])
    W[0, 0] = 5.0  # the network copied its input
    assert net.weights[0][0, 0] == 1.0
    with pytest.raises(ValueError, match="read-only"):
        net.weights[0][0, 0] = 2.0


def test_forward_shapes(make_net):
    net = make_net(6, [3, 5, 2])
    X = np.random.default_rng(6).normal(size=(4, 3))
    out = net.forward(X)
    assert out.shape == (4, 2)
    np.testing.assert_allclose(net.forward(X[1]), out[1], rtol=0, atol=1e-14)
    np.testing.assert_array_equal(net(X), out)
    for bad, shape in ((np.zeros(2), "(2,)"), (np.zeros((2, 2, 3)), "(2, 2, 3)")):
        with pytest.raises(ShapeError, match=re.escape(f"`X` has shape {shape}; expected (3,) or (batch, 3).")):
            net.forward(bad)


def test_pre_activations_match_manual_forward(make_net):
    net = make_net(7, [3, 6, 4, 2])
    X = np.random.default_rng(7).normal(size=(10, 3))
    pre = net.pre_activations(X)
    z1 = X @ net.weights[0].T + net.biases[0]
    np.testing.assert_allclose(pre[0], z1, rtol=0, atol=1e-14)
    np.testing.assert_allclose(pre[1], np.maximum(z1, 0) @ net.weights[1].T + net.biases[1], rtol=0, atol=1e-14)


# ---------------------------------------------------------------------- jacobian
def test_jacobian_matches_autograd_and_finite_differences(make_net):
    net = make_net(8, [4, 10, 10, 3], scale=1.5)
    module = net.to_torch()
    rng = np.random.default_rng(8)
    checked = 0
    for x in rng.normal(size=(20, 4)):
        J = net.jacobian(x)
        assert J.shape == (3, 4)
        auto = torch.autograd.functional.jacobian(module, torch.from_numpy(x)).numpy()
        np.testing.assert_allclose(J, auto, rtol=0, atol=1e-12)
        # finite differences only where no pre-activation is within reach of a kink
        if min(np.abs(z).min() for z in net.pre_activations(x)) < 1e-4:
            continue
        h = 1e-7
        fd = np.stack([(net.forward(x + h * e) - net.forward(x - h * e)) / (2 * h) for e in np.eye(4)], axis=1)
        np.testing.assert_allclose(J, fd, rtol=0, atol=1e-6)
        checked += 1
    assert checked >= 10


def test_jacobian_at_a_kink_takes_derivative_zero():
    net = ReLUNetwork([[[1.0]], [[1.0]]], [[0.0], [0.0]])  # f(x) = relu(x)
    assert net.jacobian([0.0])[0, 0] == 0.0
    assert net.jacobian([1.0])[0, 0] == 1.0


# ---------------------------------------------------------------------- save / load
def test_save_load_round_trip(tmp_path, make_net):
    net = make_net(9, [3, 7, 5, 2])
    path = tmp_path / "f.npz"
    net.save(path, system="pendulum", dt=0.1)
    back = ReLUNetwork.load(path)
    assert back.widths == net.widths
    for a, b in zip(net.weights + net.biases, back.weights + back.biases):
        np.testing.assert_array_equal(a, b)
    assert ReLUNetwork.load_metadata(path) == {"system": "pendulum", "dt": "0.1"}


def test_load_bad_files(tmp_path):
    missing = tmp_path / "nope.npz"
    with pytest.raises(FileNotFoundError, match=re.escape(f"`path` {str(missing)!r} does not exist.")):
        ReLUNetwork.load(missing)
    other = tmp_path / "other.npz"
    np.savez(other, a=np.zeros(2))
    msg = f"{str(other)!r} is not a milpreach network file: it has no `n_layers` entry."
    with pytest.raises(ValidationError, match=re.escape(msg)):
        ReLUNetwork.load(other)


# ---------------------------------------------------------------------- NNDM
@pytest.fixture
def net3(make_net):
    return make_net(10, [3, 4, 2])  # [x (2); u (1)] -> dx (2)


def test_nndm_bad_construction(net3, make_net):
    cases = [
        (dict(state_dim=3), ValidationError, "`state_dim` must be between 1 and 2 (the network has 3 inputs"),
        (dict(state_dim=1), ShapeError, "`net` has 2 outputs; expected 1 (= `state_dim`), one derivative per state."),
        (dict(state_dim=2.0), ValidationError, "`state_dim` must be an integer; got 2.0."),
        (dict(state_dim=True), ValidationError, "`state_dim` must be an integer; got True."),
        (dict(state_dim=2, dt=0.0), ValidationError, "`dt` must be a finite number > 0; got 0.0."),
        (dict(state_dim=2, dt=-0.1), ValidationError, "`dt` must be a finite number > 0; got -0.1."),
        (dict(state_dim=2, dt=np.inf), ValidationError, "`dt` must be a finite number > 0; got inf."),
    ]
    for kwargs, error, msg in cases:
        with pytest.raises(error, match=re.escape(msg)):
            NNDM(net3, **kwargs)
    with pytest.raises(TypeError, match=re.escape("`net` must be a ReLUNetwork; got str.")):
        NNDM("f", 2)


def test_nndm_step_and_rollout(net3):
    dyn = NNDM(net3, 2, dt=0.2)
    assert dyn.control_dim == 1
    rng = np.random.default_rng(10)
    x, us, ws = rng.normal(size=2), rng.normal(size=(5, 1)), 0.1 * rng.normal(size=(5, 1))
    traj = dyn.rollout(x, us, ws)
    assert traj.shape == (6, 2)
    state = x
    for i in range(5):
        state = state + 0.2 * net3.forward(np.concatenate([state, us[i] + ws[i]]))
        np.testing.assert_allclose(traj[i + 1], state, rtol=0, atol=1e-14)
    np.testing.assert_allclose(dyn.step(x, us[0], ws[0]), traj[1], rtol=0, atol=1e-15)
    # batched: a batch of initial states and per-sample controls
    X0 = rng.normal(size=(7, 2))
    U = rng.normal(size=(7, 5, 1))
    batch = dyn.rollout(X0, U)
    assert batch.shape == (7, 6, 2)
    np.testing.assert_allclose(batch[3], dyn.rollout(X0[3], U[3]), rtol=0, atol=1e-15)


def test_nndm_bad_states_and_controls(net3):
    dyn = NNDM(net3, 2)
    cases = [
        (lambda: dyn.step([0.0, 0.0, 0.0], [0.0]), ShapeError, "`x` has shape (3,); expected (2,) or (batch, 2)."),
        (lambda: dyn.step([0.0, 0.0], [0.0, 0.0]), ShapeError, "`u` has shape (2,); expected (1,) or (batch, 1)."),
        (lambda: dyn.step([0.0, np.nan], [0.0]), ValidationError, "`x` must be finite; `x[1]` is nan."),
        (
            lambda: dyn.step(np.zeros((3, 2)), np.zeros((2, 1))),
            ShapeError,
            "batch sizes of `x` (3) and `u` (2) do not broadcast.",
        ),
        (
            lambda: dyn.rollout([0.0, 0.0], np.zeros((0, 1))),
            ValidationError,
            "`us` is empty; expected at least one step.",
        ),
        (
            lambda: dyn.rollout([0.0, 0.0], np.zeros((3, 2))),
            ShapeError,
            "`us` has shape (3, 2); expected (k, 1) or (batch, k, 1).",
        ),
        (
            lambda: dyn.rollout([0.0, 0.0], np.zeros((3, 1)), np.zeros((2, 1))),
            ShapeError,
            "`ws` has 2 steps but `us` has 3; expected the same.",
        ),
    ]
    for call, error, msg in cases:
        with pytest.raises(error, match=re.escape(msg)):
            call()


# ---------------------------------------------------------------------- Box
@pytest.mark.parametrize(
    ("make", "error", "msg"),
    [
        (
            lambda: Box([0.0, 2.0], [1.0, 1.0]),
            ValidationError,
            "`lower` must be <= `upper`; at index 1 lower = 2.0 > upper = 1.0.",
        ),
        (
            lambda: Box([[0.0, 2.0]], [[1.0, 1.0]]),
            ValidationError,
            "`lower` must be <= `upper`; at index (0, 1) lower = 2.0 > upper = 1.0.",
        ),
        (lambda: Box([0.0, np.nan], [1.0, 1.0]), ValidationError, "`lower` must be finite; `lower[1]` is nan."),
        (lambda: Box([0.0], [np.inf]), ValidationError, "`upper` must be finite; `upper[0]` is inf."),
        (lambda: Box([], []), ShapeError, "`lower` must have shape (n,) or (batch, n) with n >= 1; got (0,)."),
        (
            lambda: Box([0.0], [1.0, 2.0]),
            ShapeError,
            "`lower` has shape (1,) but `upper` has shape (2,); expected equal shapes.",
        ),
        (lambda: Box.linf([0.0, 0.0], -1.0), ValidationError, "`radius` must be >= 0; got -1.0."),
        (lambda: Box.hull(np.zeros((0, 2))), ShapeError, "`points` must have shape (m, n) with m >= 1; got (0, 2)."),
        (lambda: Box.product(), ValidationError, "Box.product needs at least one box; got none."),
    ],
)
def test_box_bad_inputs(make, error, msg):
    with pytest.raises(error, match=re.escape(msg)):
        make()


def test_box_basics():
    box = Box([-1.0, 0.0], [1.0, 4.0])
    np.testing.assert_array_equal(box.center, [0.0, 2.0])
    np.testing.assert_array_equal(box.radius, [1.0, 2.0])
    assert box.volume() == 8.0
    assert box.vertices().shape == (4, 2) and box.contains(box.vertices()).all()
    assert not box.contains([1.1, 0.0]) and box.contains([1.1, 0.0], tol=0.2)
    both = Box.product(box, Box([5.0], [6.0]))
    np.testing.assert_array_equal(both.lower, [-1.0, 0.0, 5.0])
    assert box.intersection(Box([2.0, 2.0], [3.0, 3.0])) is None


# ---------------------------------------------------------------------- the affine region map
def _tie_nndm() -> NNDM:
    """x+ = x + 0.1 relu(x + u - 1): one neuron, at its kink when x + u = 1.

    [x; u] -> (1, 1) -> relu -> (1) -> dx/dt
    """
    net = ReLUNetwork([np.array([[1.0, 1.0]]), np.array([[1.0]])], [np.array([-1.0]), np.zeros(1)])
    return NNDM(net, state_dim=1, dt=0.1)


def test_affine_region_ties_count_as_inactive():
    dyn = _tie_nndm()
    r = dyn.affine_region([0.5], [[0.5]])  # pre-activation exactly 0
    assert r.active.tolist() == [False]
    # inactive: x_1 = x_0, constant in u; the face row says z <= 0, i.e. u <= 0.5
    np.testing.assert_array_equal(r.F[1], [[0.0]])
    np.testing.assert_array_equal(r.f[1], [0.5])
    np.testing.assert_allclose(r.A @ [0.5] - r.b, [0.0], atol=1e-15)
    # the same point under the forced active pattern: both regions hold it, with the same state
    on = dyn.affine_region([0.5], [[0.5]], active=[True])
    np.testing.assert_allclose(on.F[1] @ [0.5] + on.f[1], r.F[1] @ [0.5] + r.f[1], atol=1e-15)


@pytest.mark.parametrize("hidden", [(), (8,), (16, 8, 8)])
def test_affine_region_matches_the_rollout(hidden):
    rng = np.random.default_rng(len(hidden))
    sizes = [5, *hidden, 3]  # 3 states, 2 controls
    net = ReLUNetwork(
        [rng.normal(size=(b, a)) / np.sqrt(a) for a, b in itertools.pairwise(sizes)],
        [0.1 * rng.normal(size=b) for b in sizes[1:]],
    )
    dyn = NNDM(net, state_dim=3, dt=0.1)
    N, nu = 3, dyn.control_dim
    x = rng.normal(size=dyn.state_dim)
    u = rng.normal(size=(N, nu))
    w = 0.1 * rng.normal(size=(N, nu))
    r = dyn.affine_region(x, u, shift=w)
    xs = dyn.rollout(x, u + w)
    for i in range(N + 1):
        np.testing.assert_allclose(r.F[i] @ u.reshape(-1) + r.f[i], xs[i], atol=1e-12)
    assert np.all(r.A @ u.reshape(-1) <= r.b + 1e-12)


def test_affine_region_validates_its_input():
    dyn = _tie_nndm()
    with pytest.raises(ShapeError, match=re.escape("`shift` has shape (2, 1); expected (1, 1), the shape of `us`.")):
        dyn.affine_region([0.0], [[0.0]], shift=[[0.0], [0.0]])
    msg = "`active` has 2 entries; expected 1, one per hidden neuron and step."
    with pytest.raises(ShapeError, match=re.escape(msg)):
        dyn.affine_region([0.0], [[0.0]], active=[True, False])
