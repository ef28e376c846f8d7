"""The tube sets' fast paths: the per-problem cache of tube_sets_at and the checked inner calls give the same sets."""

from __future__ import annotations

import gc
import re

import numpy as np
import pytest

import milpreach.control.tube.sets as tube_module
from milpreach.control.problem import RobustTracking
from milpreach.control.tube.mrpi import (
    _alpha,
    _dlqr_checked,
    _facets,
    _mrpi_checked,
    dlqr,
    mrpi_approximation,
)
from milpreach.control.tube.sets import linearize, tube_sets_at, tube_sets_from_linearization
from milpreach.core.errors import ValidationError
from milpreach.core.network import ReLUNetwork
from milpreach.core.nndm import NNDM
from milpreach.core.sets import Box, Zonotope

DT = 0.1


def small_problem(seed: int = 2, R: float = 0.1) -> RobustTracking:
    """A 2-state, 1-control ReLU model (one hidden layer of 8): a few activation regions near the origin."""
    rng = np.random.default_rng(seed)
    widths = [3, 8, 2]
    Ws = [rng.normal(size=(widths[i + 1], widths[i])) / np.sqrt(widths[i]) for i in range(2)]
    bs = [0.3 * rng.normal(size=widths[i + 1]) for i in range(2)]
    dyn = NNDM(ReLUNetwork(Ws, bs), 2, DT)
    return RobustTracking(dyn, Q=np.eye(2), R=R, X=Box([-3, -3], [3, 3]), U=Box([-2], [2]), eps=0.05)


def assert_same_sets(a, b) -> None:
    """Two TubeSets with the very same numbers (the cache returns the stored arrays)."""
    np.testing.assert_array_equal(a.K, b.K)
    np.testing.assert_array_equal(a.Z.center, b.Z.center)
    np.testing.assert_array_equal(a.Z.generators, b.Z.generators)
    for s, t in zip(a.state_shrink, b.state_shrink, strict=True):
        np.testing.assert_array_equal(s, t)
    assert (a.controls is None) == (b.controls is None)
    if a.controls is not None:
        np.testing.assert_array_equal(a.controls.lower, b.controls.lower)
        np.testing.assert_array_equal(a.controls.upper, b.controls.upper)
    assert a.state_empty == b.state_empty
    assert {k: v for k, v in a.info.items() if k != "sets_cached"} == {
        k: v for k, v in b.info.items() if k != "sets_cached"
    }


# ====================================================================== the cache of tube_sets_at
def test_cache_hits_exactly_on_a_repeated_linearization() -> None:
    prob = small_problem()
    rng = np.random.default_rng(0)
    points = [rng.uniform(-0.5, 0.5, 2) for _ in range(12)]
    seen: set[bytes] = set()
    hits = 0
    for x in points:
        A, B = linearize(prob, x, [0.0])
        key = A.tobytes() + B.tobytes()
        got = tube_sets_at(prob, x, [0.0])
        fresh = tube_sets_at(prob, x, [0.0], cache=False)
        assert got.info["sets_cached"] is (key in seen) and fresh.info["sets_cached"] is False
        assert_same_sets(got, fresh)
        np.testing.assert_array_equal(got.A, A)
        assert got.set_time > 0
        hits += key in seen
        seen.add(key)
    assert 0 < hits < len(points)  # both kinds of call were seen


def test_cache_keeps_the_mrpi_options_apart() -> None:
    prob = small_problem()
    x = np.array([0.1, -0.2])
    coarse = tube_sets_at(prob, x, [0.0], epsilon=0.1)
    fine = tube_sets_at(prob, x, [0.0], epsilon=0.01)
    assert not fine.info["sets_cached"]
    assert fine.info["mrpi_terms"] > coarse.info["mrpi_terms"]
    assert tube_sets_at(prob, x, [0.0], epsilon=0.1).info["sets_cached"]


def test_cache_is_bounded_and_forgets_the_oldest(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(tube_module, "SET_CACHE_SIZE", 2)
    prob = small_problem()
    # three linearizations with different bytes: a nonlinear model, three controls
    us = ([0.0], [1.5], [-1.5])
    x = np.array([0.1, 0.2])
    keys = {b"".join(m.tobytes() for m in linearize(prob, x, u)) for u in us}
    assert len(keys) == 3
    for u in us:
        assert not tube_sets_at(prob, x, u).info["sets_cached"]
    assert len(tube_module._problem_data(prob).sets) == 2
    assert tube_sets_at(prob, x, us[2]).info["sets_cached"]
    assert not tube_sets_at(prob, x, us[0]).info["sets_cached"]  # evicted


def test_cache_repeats_the_error_of_a_linearization() -> None:
    prob = small_problem(R=0.0)  # a valid problem (R >= 0), but LQR needs R > 0
    msg = "`R` must be positive definite; its smallest eigenvalue is 0."
    for _ in range(2):
        with pytest.raises(ValidationError, match=re.escape(msg)):
            tube_sets_at(prob, [0.1, 0.2], [0.0])
    with pytest.raises(ValidationError, match=re.escape(msg)):
        tube_sets_at(prob, [0.1, 0.2], [0.0], cache=False)


def test_cache_lives_as_long_as_its_problem() -> None:
    prob = small_problem()
    tube_sets_at(prob, [0.1, 0.2], [0.0])
    gc.collect()
    before = len(tube_module._PROBLEMS)
    assert prob in tube_module._PROBLEMS
    del prob
    gc.collect()
    assert len(tube_module._PROBLEMS) == before - 1


def test_mrpi_options_are_validated_before_the_cache() -> None:
    prob = small_problem()
    with pytest.raises(ValidationError, match=re.escape("`epsilon` must be a finite number > 0; got -1.0.")):
        tube_sets_at(prob, [0.1, 0.2], [0.0], epsilon=-1.0)
    with pytest.raises(ValidationError, match=re.escape("`max_terms` must be an integer >= 1; got 0.")):
        tube_sets_at(prob, [0.1, 0.2], [0.0], max_terms=0)
    with pytest.raises(ValidationError, match=re.escape("`epsilon` must be a finite number > 0; got 0.0.")):
        tube_sets_from_linearization(prob, [[1.0, DT], [0.0, 1.0]], [[0.0], [DT]], epsilon=0.0)


# ====================================================================== the checked inner calls
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_checked_calls_match_the_public_ones(seed: int) -> None:
    rng = np.random.default_rng(seed)
    A = np.eye(3) + 0.1 * rng.normal(size=(3, 3))
    B = 0.1 * rng.normal(size=(3, 2))
    Q, R = np.eye(3), np.diag([0.5, 2.0])
    K, P = dlqr(A, B, Q, R)
    K2, P2, rho = _dlqr_checked(A, B, Q, R)
    np.testing.assert_array_equal(K, K2)
    np.testing.assert_array_equal(P, P2)
    Acl = A + B @ K
    assert rho == pytest.approx(np.abs(np.linalg.eigvals(Acl)).max(), rel=1e-12)
    W = Zonotope.from_box(Box([-0.1, -0.2], [0.1, 0.2])).linear_map(B)  # spans a plane only: widened
    public = mrpi_approximation(Acl, W, epsilon=0.01, max_terms=5000, relative=True)
    inner = _mrpi_checked(Acl, rho, W, 0.01, 5000, True)
    assert (inner.s, inner.alpha, inner.inflation) == (public.s, public.alpha, public.inflation)
    np.testing.assert_array_equal(inner.zonotope.generators, public.zonotope.generators)


@pytest.mark.parametrize("seed", range(6))
def test_parallelotope_facets_give_the_enumerated_alpha(seed: int) -> None:
    # eq. (11) with G^-1's rows as normals equals eq. (11) with to_hpolytope's facets
    rng = np.random.default_rng(seed)
    n = 2 + seed % 3
    G = rng.normal(size=(n, n))
    A = 0.9 * rng.normal(size=(n, n)) / np.sqrt(n)
    power = np.linalg.matrix_power(A, 1 + seed)
    P = Zonotope._trusted(np.zeros(n), G).to_hpolytope()
    normals, offsets = _facets(G)
    assert normals.shape == (n, n)
    expected = _alpha(power, G, P.H, P.h)
    assert _alpha(power, G, normals, offsets) == pytest.approx(expected, rel=1e-12)
    # the normals do describe the set: every generator sum sits on or inside the facets
    corners = np.array(np.meshgrid(*[[-1.0, 1.0]] * n)).reshape(n, -1).T @ G.T
    assert np.all(np.abs(corners @ normals.T) <= offsets + 1e-9)
    eye_normals, eye_offsets = _facets(np.eye(n))
    np.testing.assert_array_equal(eye_normals, np.eye(n))
    np.testing.assert_array_equal(eye_offsets, np.ones(n))


def algorithm1_by_loop(A: np.ndarray, G: np.ndarray, epsilon: float) -> tuple[int, float, float]:
    """Algorithm 1 term by term (eqs. (11), (13), (14)), facets from to_hpolytope: ``s``, ``alpha``, ``M(s)``."""
    n = A.shape[0]
    P = Zonotope._trusted(np.zeros(n), G).to_hpolytope()
    support, power = np.zeros(n), np.eye(n)
    for s in range(1, 5000):
        support = support + np.abs(power @ G).sum(axis=1)
        power = A @ power
        alpha = _alpha(power, G, P.H, P.h)
        if alpha <= epsilon / (epsilon + support.max()):  # eq. (14) without the division
            return s, alpha, float(support.max())
    raise AssertionError("no s found")


@pytest.mark.parametrize("seed", range(4))
def test_shared_powers_and_the_unit_box_give_the_loop_s(seed: int) -> None:
    from milpreach.control.tube.mrpi import _algorithm1, _PowerChunks

    rng = np.random.default_rng(seed)
    n = 2 + seed % 2
    A = rng.normal(size=(n, n))
    A *= 0.97 / np.abs(np.linalg.eigvals(A)).max()  # slow: a few chunks of terms
    G = rng.normal(size=(n, n + 1))
    shared = _PowerChunks(A, 5000)
    box = _algorithm1(A, np.eye(n), 1e-2, 5000, shared)
    assert len(shared.chunks) >= 3
    main = _algorithm1(A, G, 1e-3, 5000, shared)  # reads the box run's chunks, then grows them
    for got, G_ in ((box, np.eye(n)), (main, G)):
        s, alpha, M = algorithm1_by_loop(A, G_, 1e-3 if G_ is G else 1e-2)
        assert got[0] == s
        assert got[1] == pytest.approx(alpha, rel=1e-9) and got[3] == pytest.approx(M, rel=1e-9)
    alone = _algorithm1(A, G, 1e-3, 5000)
    assert alone[:2] == main[:2] and alone[3] == main[3]
    np.testing.assert_array_equal(alone[2], main[2])


# ====================================================================== the gain on checked inputs
@pytest.mark.parametrize("seed", range(4))
def test_checked_dlqr_is_dlqr(seed: int) -> None:
    # the tube's path (inputs checked once per problem) gives dlqr's K and P, and the
    # stabilizing closed loop: P solves the DARE, A + B K is Schur stable
    rng = np.random.default_rng(seed)
    n, m = 2 + seed % 3, 1 + seed % 2
    A = np.eye(n) + 0.3 * rng.normal(size=(n, n))
    B = rng.normal(size=(n, m))
    L = rng.normal(size=(n, n))
    Q = (L @ L.T + 0.1 * np.eye(n)) * 10.0 ** (seed - 2)
    Q = (Q + Q.T) / 2
    R = np.diag(rng.uniform(0.01, 2.0, size=m))
    K, P, rho = _dlqr_checked(A, B, Q, R)
    K2, P2 = dlqr(A, B, Q, R)
    np.testing.assert_array_equal(K, K2)
    np.testing.assert_array_equal(P, P2)
    residual = Q + A.T @ P @ A - A.T @ P @ B @ np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A) - P
    assert np.abs(residual).max() <= 1e-9 * (1.0 + np.abs(P).max())
    assert rho == pytest.approx(float(np.abs(np.linalg.eigvals(A + B @ K)).max()), rel=1e-12) and rho < 1.0


def test_checked_dlqr_fails_as_dlqr_does() -> None:
    # an unstabilisable pair: the mode at 1.5 is not reached by B
    A, B = np.diag([1.5, 0.5]), np.array([[0.0], [1.0]])
    Q, R = np.eye(2), np.eye(1)
    with pytest.raises(ValidationError) as public_error:
        dlqr(A, B, Q, R)
    with pytest.raises(ValidationError) as checked_error:
        _dlqr_checked(A, B, Q, R)
    assert str(checked_error.value) == str(public_error.value)
    assert str(checked_error.value).startswith("dlqr: ")


# ====================================================================== chunks of powers
@pytest.mark.parametrize("first", [1, 5, 16, 40])
def test_power_chunks_hold_consecutive_powers_side_by_side(first: int) -> None:
    from milpreach.control.tube.mrpi import _PowerChunks

    rng = np.random.default_rng(first)
    A = 0.3 * rng.normal(size=(3, 3))
    chunks = _PowerChunks(A, 100, first)
    done = 0
    for j in range(4):
        powers = chunks.chunk(j)
        assert powers is not None
        k = powers.shape[1] - 1
        assert k == min(first * 2**j, 100 - done)
        for i in (0, k // 2, k):  # [r, i, c] is entry (r, c) of A^(done + i)
            np.testing.assert_allclose(powers[:, i, :], np.linalg.matrix_power(A, done + i), rtol=1e-12, atol=1e-15)
        done += k
        if done >= 100:
            assert chunks.chunk(j + 1) is None
            break
    np.testing.assert_allclose(chunks.table(2)[:, 2, :], A @ A, rtol=1e-14)


def test_first_chunk_follows_the_decay_of_the_spectral_radius() -> None:
    from milpreach.control.tube.mrpi import _FIRST_DECAY, _MAX_CHUNK, _first_chunk

    assert _first_chunk(0.1, 3, 5000) == 16  # fast decay: the minimum
    assert _first_chunk(0.5, 3, 5000) == 28  # 14 / (1 - 0.5)
    assert _first_chunk(0.99, 3, 5000) == int(np.ceil(_FIRST_DECAY / 0.01))
    assert _first_chunk(1.0 - 1e-9, 3, 5000) == _MAX_CHUNK
    assert _first_chunk(0.99, 3, 50) == 50  # never past max_terms
    assert _first_chunk(0.1, 20, 5000) == 20  # at least n: the relative radius reads A^0 .. A^(n-1)


# ====================================================================== U ⊖ K Z ⊖ W
@pytest.mark.parametrize("seed", [0, 3])
def test_tube_sets_are_the_public_set_operations(seed: int) -> None:
    from milpreach.core.sets import pontryagin_difference

    prob = small_problem(seed)
    rng = np.random.default_rng(seed)
    for _ in range(3):
        x, u = rng.uniform(-1, 1, size=2), rng.uniform(-1, 1, size=1)
        tube = tube_sets_at(prob, x, u, cache=False)
        K, _ = dlqr(tube.A, tube.B, prob.Q, prob.R)
        np.testing.assert_array_equal(tube.K, K)
        approx = mrpi_approximation(
            tube.A + tube.B @ K, Zonotope.from_box(prob.W).linear_map(tube.B), 1e-2, 5000, relative=True
        )
        assert tube.info["mrpi_terms"] == approx.s and tube.info["mrpi_alpha"] == approx.alpha
        np.testing.assert_array_equal(tube.Z.generators, approx.zonotope.generators)
        np.testing.assert_array_equal(tube.state_shrink[0], tube.Z.support(prob.state_polytope().H))
        U1 = pontryagin_difference(prob.U, tube.Z.linear_map(K))
        expected = None if U1 is None else pontryagin_difference(U1, prob.W)
        assert tube.controls is not None and isinstance(expected, Box)
        np.testing.assert_array_equal(tube.controls.lower, expected.lower)
        np.testing.assert_array_equal(tube.controls.upper, expected.upper)


# ====================================================================== LAPACK without numpy.linalg's wrappers
@pytest.mark.parametrize("seed", range(6))
def test_small_lapack_calls_are_numpys(seed: int) -> None:
    from milpreach.control.tube.mrpi import _complement, _solve, spectral_radius

    rng = np.random.default_rng(seed)
    n = 1 + seed % 4
    A = rng.normal(size=(n, n)) * 10.0 ** (seed - 3)
    b = rng.normal(size=(n, 2))
    # the same LAPACK routines: equal to rounding on any build (bitwise on this one)
    assert spectral_radius(A) == pytest.approx(float(np.abs(np.linalg.eigvals(A)).max()), rel=1e-13)
    np.testing.assert_allclose(_solve(A, b), np.linalg.solve(A, b), rtol=1e-12, atol=1e-300)
    G = rng.normal(size=(n + 1, n))  # rank n in R^(n+1): a one-column complement
    N = _complement(G)
    assert N.shape == (n + 1, 1)
    np.testing.assert_allclose(N.T @ N, np.eye(1), atol=1e-14)
    np.testing.assert_allclose(G.T @ N, np.zeros((n, 1)), atol=1e-12 * np.abs(G).max())
    with pytest.raises(np.linalg.LinAlgError, match=re.escape("Singular matrix")):
        _solve(np.zeros((n, n)), b)


@pytest.mark.parametrize("seed", range(6))
def test_controls_are_two_pontryagin_differences(seed: int) -> None:
    from milpreach.control.tube.sets import _controls, _problem_data
    from milpreach.core.sets import pontryagin_difference

    prob = small_problem(seed)  # U = [-2, 2], W = [-0.05, 0.05]
    data = _problem_data(prob)
    rng = np.random.default_rng(seed)
    # from wide margins to U ⊖ S just empty, and U ⊖ S ⊖ W crossing by rounding only
    for width in (0.1, 1.0, 1.9, 1.95, 2.0 - 0.05 * (1 - 1e-14), 2.5):
        S = Zonotope(np.array([0.01 * rng.normal()]), np.array([[width]]))
        up = S.center + np.abs(S.generators).sum(axis=1)
        down = -S.center + np.abs(S.generators).sum(axis=1)
        U1 = pontryagin_difference(prob.U, S)
        expected = None if U1 is None else pontryagin_difference(U1, prob.W)
        got = _controls(prob.U, up, down, data)
        assert (got is None) == (expected is None)
        if got is not None and expected is not None:
            np.testing.assert_array_equal(got.lower, expected.lower)
            np.testing.assert_array_equal(got.upper, expected.upper)
