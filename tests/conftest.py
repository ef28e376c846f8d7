"""Shared fixtures: tiny hand-checkable networks and random network / NNDM factories."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import pytest

from milpreach.core.network import ReLUNetwork
from milpreach.core.nndm import NNDM
from milpreach.core.sets import Box


# ---------------------------------------------------------------------- random factories
def random_network(
    rng: np.random.Generator, widths: Sequence[int], scale: float = 1.0, bias: float = 0.3
) -> ReLUNetwork:
    """Gaussian weights ``scale / sqrt(fan_in)``, Gaussian biases of std ``bias``."""
    weights = [rng.normal(size=(widths[i + 1], widths[i])) * scale / np.sqrt(widths[i]) for i in range(len(widths) - 1)]
    biases = [rng.normal(size=widths[i + 1]) * bias for i in range(len(widths) - 1)]
    return ReLUNetwork(weights, biases)


def seeded_nndm(seed: int, nx: int, nu: int, hidden: Sequence[int], scale: float, dt: float = 0.1) -> NNDM:
    """An NNDM whose network is :func:`random_network` of widths ``[nx + nu, *hidden, nx]`` from ``seed``."""
    net = random_network(np.random.default_rng(seed), [nx + nu, *hidden, nx], scale=scale)
    return NNDM(net, nx, dt)


def random_box(rng: np.random.Generator, n: int, radius: float = 1.0) -> Box:
    """A box with a Gaussian center and half-widths uniform in ``[0.05, radius]``."""
    return Box.linf(rng.normal(size=n), rng.uniform(0.05, radius, size=n))


@dataclass(frozen=True)
class ReachCase:
    """A random NNDM with an initial box, nominal controls and a perturbation radius."""

    dyn: NNDM
    x0: Box
    us: np.ndarray
    eps: float


def random_reach_case(
    seed: int,
    nx: int | None = None,
    nu: int | None = None,
    hidden: Sequence[int] | None = None,
    horizon: int | None = None,
) -> ReachCase:
    """A reproducible random reach problem; unspecified sizes are drawn from ``seed``."""
    rng = np.random.default_rng(seed)
    nx = int(rng.integers(1, 4)) if nx is None else nx
    nu = int(rng.integers(1, 3)) if nu is None else nu
    if hidden is None:
        hidden = [int(rng.integers(2, 9)) for _ in range(int(rng.integers(1, 4)))]
    horizon = int(rng.integers(1, 6)) if horizon is None else horizon
    net = random_network(rng, [nx + nu, *hidden, nx], scale=float(rng.uniform(0.5, 2.0)))
    dyn = NNDM(net, nx, dt=float(rng.uniform(0.05, 0.5)))
    x0 = Box.linf(rng.normal(size=nx), rng.uniform(0.01, 0.5, size=nx))
    us = rng.normal(size=(horizon, nu))
    return ReachCase(dyn, x0, us, float(rng.uniform(0.0, 0.5)))


@pytest.fixture(scope="session")
def make_net() -> Callable[..., ReLUNetwork]:
    """``make_net(seed, widths, scale=1.0)``: a reproducible random network."""

    def make(seed: int, widths: Sequence[int], scale: float = 1.0) -> ReLUNetwork:
        return random_network(np.random.default_rng(seed), widths, scale)

    return make


@pytest.fixture(scope="session")
def make_case() -> Callable[..., ReachCase]:
    """``make_case(seed, nx=None, nu=None, hidden=None, horizon=None)``: see random_reach_case."""
    return random_reach_case


# ---------------------------------------------------------------------- hand-checked nets
@pytest.fixture
def sign_net() -> ReLUNetwork:
    r"""f(x) = relu(x) - relu(-x) (= x), on the box [-1, 2].

    ::

                +1 --> [z1] relu --> a1 --(+1)--\
        x --<                                    (+) --> f
                -1 --> [z2] relu --> a2 --(-1)--/

    Pre-activations: z1 = x in [-1, 2], z2 = -x in [-2, 1]. IBP: a1 in [0, 2], a2 in
    [0, 1], so f in [0 - 1, 2 - 0] = [-1, 2] (exact). CROWN: neuron 1 (l=-1, u=2) has
    upper line (2/3) z1 + 2/3 and lower slope 1 (u > -l); neuron 2 (l=-2, u=1) has upper
    line (1/3) z2 + 2/3 and lower slope 0 (u < -l). Upper bound: a1's upper line, a2's
    lower line (coefficient -1): f <= (2/3) x + 2/3. Lower bound: a1's lower line, a2's
    upper line: f >= x - ((1/3)(-x) + 2/3) = (4/3) x - 2/3. On [-1, 2] CROWN gives
    [-2, 2], looser than IBP here.
    """
    return ReLUNetwork([[[1.0], [-1.0]], [[1.0, -1.0]]], [[0.0, 0.0], [0.0]])


@pytest.fixture
def net_221() -> ReLUNetwork:
    r"""f(x, y) = relu(x + y) + relu(x - y), on the box [-1, 1]^2.

    ::

        x --+--(+1)--> [z1 = x + y] relu --(+1)--\
            \ /                                   (+) --> f
            / \                                  /
        y --+--(+1 / -1)--> [z2 = x - y] relu --(+1)

    Both pre-activations range over [-2, 2]. IBP: f in [0, 4]. CROWN: each neuron has
    upper line (1/2) z + 1 and lower slope 0 (u = -l, not u > -l), so
    0 <= f <= (1/2)(x + y) + 1 + (1/2)(x - y) + 1 = x + 2, and on the box f in [0, 3].
    The true range is [0, 2].
    """
    return ReLUNetwork([[[1.0, 1.0], [1.0, -1.0]], [[1.0, 1.0]]], [[0.0, 0.0], [0.0]])


@pytest.fixture
def identity_nndm() -> NNDM:
    r"""x+ = x + dt f(x, u) with f(x, u) = relu(x) - relu(-x) = x (u ignored), dt = 0.5.

    ::

        [x; u] --[[1, 0], [-1, 0]]--> relu --[1, -1]--> f = x

    From x0 in [-1, 2]: IBP gives R_1 = [-1, 2] + 0.5 [-1, 2] = [-1.5, 3] (exact, since
    x+ = 1.5 x). One-step CROWN: x+ >= x + 0.5 ((4/3) x - 2/3) = (5/3) x - 1/3, whose
    minimum on [-1, 2] is -2; x+ <= x + 0.5 ((2/3) x + 2/3) = (4/3) x + 1/3, max 3.
    So per-step R_1 = [-2, 3], strictly looser than IBP.
    """
    W1 = np.array([[1.0, 0.0], [-1.0, 0.0]])
    return NNDM(ReLUNetwork([W1, [[1.0, -1.0]]], [[0.0, 0.0], [0.0]]), state_dim=1, dt=0.5)
