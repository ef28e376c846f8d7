"""The one-box recursion on bare arrays (bounds.recursion._recursion_chain) against the objects' path, and sound."""

from __future__ import annotations

import numpy as np
import pytest

from milpreach.bounds.linear import LinearBounds
from milpreach.bounds.reach import reach
from milpreach.bounds.recursion import _reach_recursion, _split, _stacked, step_bounds, substitute_steps
from milpreach.core.network import ReLUNetwork
from milpreach.core.nndm import NNDM
from milpreach.core.sets import Box


def _random_dyn(seed: int, hidden: list[int], nx: int = 3, nu: int = 2) -> NNDM:
    rng = np.random.default_rng(seed)
    widths = [nx + nu, *hidden, nx]
    Ws = [rng.normal(size=(widths[i + 1], widths[i])) / np.sqrt(widths[i]) for i in range(len(widths) - 1)]
    bs = [0.1 * rng.normal(size=widths[i + 1]) for i in range(len(widths) - 1)]
    return NNDM(ReLUNetwork(Ws, bs), nx, 0.1)


def _reference(dyn: NNDM, x0: Box, controls: list[Box]) -> list[tuple[LinearBounds, LinearBounds, Box]]:
    """The recursion as the public pieces write it: step_bounds, then substitute_steps from scratch for every k."""
    out = []
    R, dom, stacked = x0, x0, []
    for U in controls:
        S = step_bounds(dyn, R, U)
        stacked.append(_stacked(S))
        W_lo, b_lo, W_up, b_up = _split(substitute_steps(stacked, dyn.state_dim), dyn.state_dim)
        dom = Box.product(dom, U)
        lb = LinearBounds._trusted(W_lo[0], b_lo[0], W_up[0], b_up[0], dom)
        R = lb.box()
        out.append((S, lb, R))
    return out


HIDDEN = [[], [8], [16, 16], [12, 20, 12], [32, 32]]  # 0 to 3 hidden layers
CASES = [(seed, hidden, N) for seed, hidden in enumerate(HIDDEN) for N in (1, 4, 10)]


@pytest.mark.parametrize(("seed", "hidden", "N"), CASES)
def test_chain_equals_the_objects_path_bitwise(seed: int, hidden: list[int], N: int) -> None:
    dyn = _random_dyn(seed, hidden)
    rng = np.random.default_rng(100 + seed)
    x0 = Box.linf(rng.uniform(-0.5, 0.5, 3), 0.05 * seed)  # a point for seed 0
    us = rng.uniform(-1.0, 1.0, (N, 2))
    controls = [Box.linf(u, 0.1) for u in us]
    got = _reach_recursion(dyn, x0, controls)
    want = _reference(dyn, x0, controls)
    assert got.step_bounds is not None and got.bounds is not None
    for S, lb, R, (S0, lb0, R0) in zip(got.step_bounds, got.bounds, got.boxes, want, strict=True):
        for a, b in ((S, S0), (lb, lb0)):
            for name in ("lower_A", "lower_b", "upper_A", "upper_b"):
                np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
            np.testing.assert_array_equal(a.domain.lower, b.domain.lower)
            np.testing.assert_array_equal(a.domain.upper, b.domain.upper)
        np.testing.assert_array_equal(R.lower, R0.lower)
        np.testing.assert_array_equal(R.upper, R0.upper)


def test_chain_equals_the_batched_path_row_by_row() -> None:
    # a batch of one box goes the batched (objects') way: the same numbers
    dyn = _random_dyn(7, [24, 24])
    rng = np.random.default_rng(7)
    x0 = Box.linf(rng.uniform(-0.5, 0.5, 3), 0.02)
    us = rng.uniform(-1.0, 1.0, (6, 2))
    single = _reach_recursion(dyn, x0, [Box.linf(u, 0.1) for u in us])
    batch = _reach_recursion(
        dyn, Box(x0.lower[None], x0.upper[None]), [Box((u - 0.1)[None], (u + 0.1)[None]) for u in us]
    )
    for a, b in zip(single.boxes, batch.boxes, strict=True):
        np.testing.assert_allclose(a.lower, b.lower[0], rtol=0, atol=1e-12)
        np.testing.assert_allclose(a.upper, b.upper[0], rtol=0, atol=1e-12)


@pytest.mark.parametrize(("seed", "hidden"), [(0, []), (1, [8]), (2, [16, 16]), (3, [10, 10, 10])])
def test_chain_boxes_hold_sampled_trajectories(seed: int, hidden: list[int]) -> None:
    dyn = _random_dyn(seed, hidden)
    rng = np.random.default_rng(seed)
    N, eps = 10, 0.1
    x0 = Box.linf(rng.uniform(-0.5, 0.5, 3), 0.05)
    us = rng.uniform(-1.0, 1.0, (N, 2))
    res = reach(dyn, x0, us, eps, method="recursion")
    n = 2000
    starts = rng.uniform(x0.lower, x0.upper, (n, 3))
    ws = rng.uniform(-eps, eps, (n, N, 2))
    traj = dyn.rollout(starts, us, ws)
    for k, box in enumerate(res.boxes, start=1):
        scale = 1e-9 * (1.0 + float(np.abs(traj[:, k]).max()))
        assert np.all(traj[:, k] >= box.lower - scale)
        assert np.all(traj[:, k] <= box.upper + scale)
        # and the linear bounds themselves hold at the samples
        lb = res.bounds[k - 1]
        z = np.concatenate([starts, (us[:k] + ws[:, :k]).reshape(n, -1)], axis=1)
        lo, hi = lb.evaluate(z)
        assert np.all(traj[:, k] >= lo - scale) and np.all(traj[:, k] <= hi + scale)
