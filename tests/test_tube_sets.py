"""Tests of the tube-MPC sets: dlqr and the outer mRPI approximation of Raković et al. (2005)."""

from __future__ import annotations

import itertools
import re

import numpy as np
import pytest

from milpreach.control.tube.mrpi import (
    blas_single_threaded,
    disturbance_sum,
    dlqr,
    mrpi_alpha,
    mrpi_approximation,
    mrpi_outer,
)
from milpreach.core.errors import ShapeError, SolverError, ValidationError
from milpreach.core.sets import Box, HPolytope, Zonotope

# The example of Raković, Kerrigan, Kouramas, Mayne (2005), eq. (15): a double integrator
# with the gain K = -[1.17, 1.03] and w in the unit infinity ball.
A_PAPER = np.array([[1.0, 1.0], [0.0, 1.0]])
B_PAPER = np.array([[1.0], [1.0]])
ACL_PAPER = A_PAPER + B_PAPER @ -np.array([[1.17, 1.03]])
W_PAPER = Box([-1.0, -1.0], [1.0, 1.0])


def directions(n: int, k: int, seed: int = 0) -> np.ndarray:
    D = np.random.default_rng(seed).normal(size=(k, n))
    return D / np.linalg.norm(D, axis=1, keepdims=True)


def assert_invariant(Acl: np.ndarray, Z: Zonotope, W: Zonotope | Box, tol: float = 1e-9) -> None:
    """Acl Z ⊕ W ⊆ Z: exactly on the facets of Z, and on many sampled directions."""
    Wz = W if isinstance(W, Zonotope) else Zonotope.from_box(W)
    image = Z.linear_map(Acl).minkowski_sum(Wz)
    P = Z.to_hpolytope()
    assert np.all(image.support(P.H) <= P.h + tol)
    D = directions(Z.dim, 1000, seed=1)
    assert np.all(image.support(D) <= Z.support(D) + tol)


def simulate_disturbed(
    Acl: np.ndarray, W: Zonotope, steps: int, runs: int, seed: int, x0: np.ndarray | None = None
) -> np.ndarray:
    """States of x+ = Acl x + w from x0 (default 0), w drawn from the corners of W; shape (steps * runs, n)."""
    rng = np.random.default_rng(seed)
    x = np.zeros((runs, Acl.shape[0])) if x0 is None else np.tile(x0, (runs, 1))
    out = []
    for _ in range(steps):
        x = x @ Acl.T + W.sample_vertices(runs, rng=rng)
        out.append(x)
    return np.concatenate(out)


# ====================================================================== dlqr
def riccati_by_iteration(A, B, Q, R, iters: int = 5000):
    P = Q.copy()
    for _ in range(iters):
        gain = np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
        P = Q + A.T @ P @ A - A.T @ P @ B @ gain
    return -np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A), P


class TestDlqr:
    @pytest.mark.parametrize("seed", [0, 1, 2])
    def test_matches_riccati_iteration(self, seed: int) -> None:
        rng = np.random.default_rng(seed)
        A = rng.normal(size=(3, 3))
        B = rng.normal(size=(3, 2))
        L = rng.normal(size=(3, 3))
        Q = L @ L.T + 0.1 * np.eye(3)
        R = np.diag(rng.uniform(0.1, 2.0, size=2))
        K, P = dlqr(A, B, Q, R)
        K_it, P_it = riccati_by_iteration(A, B, Q, R)
        np.testing.assert_allclose(P, P_it, rtol=1e-8, atol=1e-8)
        np.testing.assert_allclose(K, K_it, rtol=1e-8, atol=1e-8)
        assert np.abs(np.linalg.eigvals(A + B @ K)).max() < 1.0
        assert K.shape == (2, 3) and not K.flags.writeable

    def test_double_integrator_sign_convention(self) -> None:
        K, P = dlqr(A_PAPER, B_PAPER, np.eye(2), 0.01 * np.eye(1))
        # u = K x: the closed loop A + B K is stable, A - B K (the other convention) is not
        assert np.abs(np.linalg.eigvals(A_PAPER + B_PAPER @ K)).max() < 1.0
        assert np.abs(np.linalg.eigvals(A_PAPER - B_PAPER @ K)).max() > 1.0
        np.testing.assert_allclose(P, P.T)

    def test_shape_messages(self) -> None:
        with pytest.raises(ShapeError, match=re.escape("`A` must be a non-empty square matrix; got shape (2, 3).")):
            dlqr(np.ones((2, 3)), np.ones((2, 1)), np.eye(2), np.eye(1))
        msg = "`B` has shape (3, 1); expected (2, m) with m >= 1 to match `A` of shape (2, 2)."
        with pytest.raises(ShapeError, match=re.escape(msg)):
            dlqr(A_PAPER, np.ones((3, 1)), np.eye(2), np.eye(1))
        with pytest.raises(ShapeError, match=re.escape("`Q` has shape (3, 3); expected (2, 2) to match `A`.")):
            dlqr(A_PAPER, B_PAPER, np.eye(3), np.eye(1))
        msg = "`R` has shape (2, 2); expected (1, 1) to match the 1 columns of `B`."
        with pytest.raises(ShapeError, match=re.escape(msg)):
            dlqr(A_PAPER, B_PAPER, np.eye(2), np.eye(2))

    def test_definiteness_messages(self) -> None:
        with pytest.raises(ValidationError, match=re.escape("`Q` must be symmetric; max |Q - Q^T| is 1.")):
            dlqr(A_PAPER, B_PAPER, [[1.0, 1.0], [0.0, 1.0]], np.eye(1))
        with pytest.raises(ValidationError, match=re.escape("`Q` must be positive semidefinite; its smallest")):
            dlqr(A_PAPER, B_PAPER, np.diag([1.0, -1.0]), np.eye(1))
        with pytest.raises(ValidationError, match=re.escape("`R` must be positive definite; its smallest eigenvalue")):
            dlqr(A_PAPER, B_PAPER, np.eye(2), np.zeros((1, 1)))

    def test_unstabilisable_pair_is_reported(self) -> None:
        A = np.diag([2.0, 0.5])
        B = np.array([[0.0], [1.0]])  # the unstable mode is not reachable
        with pytest.raises(ValidationError, match=re.escape("dlqr: the Riccati equation has no stabilising solution")):
            dlqr(A, B, np.eye(2), np.eye(1))


# ====================================================================== mRPI
class TestPaperExample:
    def test_alpha_at_s_10_matches_the_paper(self) -> None:
        # RKKM05 report alpha ≈ 1.9e-5 at s = 10; Polyhedra.jl's reproduction gives 1.91907e-5
        assert mrpi_alpha(ACL_PAPER, W_PAPER, 10) == pytest.approx(1.91907e-5, rel=1e-5)

    def test_algorithm_stops_at_s_10_for_eps_5e_5(self) -> None:
        r = mrpi_approximation(ACL_PAPER, W_PAPER, epsilon=5e-5)
        assert r.s == 10
        assert r.alpha == pytest.approx(1.91907e-5, rel=1e-5)
        assert r.inflation == 0.0
        assert r.zonotope.n_generators == 2 * r.s
        assert r.spectral_radius < 1.0

    @pytest.mark.parametrize("eps", [1e-1, 1e-2, 5e-5])
    def test_invariance(self, eps: float) -> None:
        assert_invariant(ACL_PAPER, mrpi_outer(ACL_PAPER, W_PAPER, epsilon=eps), W_PAPER)

    def test_outer_and_within_epsilon_of_f_inf(self) -> None:
        f_big = disturbance_sum(ACL_PAPER, W_PAPER, 60)  # F_60 ⊆ F_inf, equal to it up to 1e-40
        D = directions(2, 2000, seed=2)
        h_inf = f_big.support(D)
        for eps in (1e-1, 1e-2, 1e-3):
            h = mrpi_outer(ACL_PAPER, W_PAPER, epsilon=eps).support(D)
            assert np.all(h >= h_inf - 1e-12)
            # Z ⊆ F_inf ⊕ B_inf(eps): h_Z(d) <= h_Finf(d) + eps * ||d||_1
            assert np.all(h <= h_inf + eps * np.abs(D).sum(axis=1) + 1e-12)

    def test_contains_long_disturbance_trajectories(self) -> None:
        Z = mrpi_outer(ACL_PAPER, W_PAPER, epsilon=1e-2)
        X = simulate_disturbed(ACL_PAPER, Zonotope.from_box(W_PAPER), steps=300, runs=100, seed=0)
        assert Z.to_hpolytope().contains(X, tol=1e-9).all()

    def test_shrinks_towards_f_inf(self) -> None:
        vols = [mrpi_outer(ACL_PAPER, W_PAPER, epsilon=e).volume() for e in (1.0, 1e-1, 1e-2, 1e-3, 1e-4)]
        assert all(a >= b for a, b in itertools.pairwise(vols))
        v_inf = disturbance_sum(ACL_PAPER, W_PAPER, 60).volume()
        assert vols[-1] >= v_inf
        assert vols[-1] == pytest.approx(v_inf, rel=1e-3)
        assert vols[0] > vols[-1] * 1.01  # the loose end really is looser

    def test_s_grows_as_epsilon_shrinks(self) -> None:
        ss = [mrpi_approximation(ACL_PAPER, W_PAPER, epsilon=e).s for e in (1e-1, 1e-3, 1e-6)]
        assert ss[0] < ss[1] < ss[2]


class TestGeneralDisturbances:
    def test_input_disturbance_spans_a_line(self) -> None:
        # the tube's case: w = B w_u with one input, a segment in R^2
        W = Zonotope([0.0, 0.0], 0.1 * B_PAPER)
        r = mrpi_approximation(ACL_PAPER, W, epsilon=1e-3)
        assert r.inflation > 0.0
        Z = r.zonotope
        assert_invariant(ACL_PAPER, Z, W)
        X = simulate_disturbed(ACL_PAPER, W, steps=200, runs=100, seed=1)
        assert Z.to_hpolytope().contains(X, tol=1e-9).all()
        D = directions(2, 1000, seed=4)
        h_inf = disturbance_sum(ACL_PAPER, W, 60).support(D)
        h = Z.support(D)
        assert np.all(h >= h_inf - 1e-12)
        assert np.all(h <= h_inf + 1e-3 * np.abs(D).sum(axis=1) + 1e-12)

    def test_relative_accuracy_for_a_small_disturbance(self) -> None:
        W = Zonotope([0.0, 0.0], 1e-3 * B_PAPER)
        r = mrpi_approximation(ACL_PAPER, W, epsilon=1e-2, relative=True)
        r_n = disturbance_sum(ACL_PAPER, W, 2).interval_hull().radius.max()
        assert r.epsilon == pytest.approx(1e-2 * r_n)
        assert_invariant(ACL_PAPER, r.zonotope, W, tol=1e-12)
        D = directions(2, 1000, seed=6)
        h_inf = disturbance_sum(ACL_PAPER, W, 60).support(D)
        h = r.zonotope.support(D)
        assert np.all(h >= h_inf - 1e-15)
        assert np.all(h <= h_inf + r.epsilon * np.abs(D).sum(axis=1) + 1e-15)
        # an absolute epsilon of 1e-3 is larger than the set itself: nearly twice the area
        loose = mrpi_outer(ACL_PAPER, W, epsilon=1e-3)
        assert loose.volume() > 1.5 * r.zonotope.volume()

    def test_off_center_disturbance_shifts_the_set(self) -> None:
        W = Zonotope([0.5, -0.2], [[0.3, 0.1], [0.0, 0.2]])
        Z = mrpi_outer(ACL_PAPER, W, epsilon=1e-3)
        np.testing.assert_allclose(Z.center, np.linalg.solve(np.eye(2) - ACL_PAPER, W.center))
        assert_invariant(ACL_PAPER, Z, W)
        # 0 is not in W, so F_s is not inside F_inf: start inside Z, at its center
        X = simulate_disturbed(ACL_PAPER, W, steps=200, runs=100, seed=2, x0=Z.center)
        assert Z.to_hpolytope().contains(X, tol=1e-9).all()

    def test_three_dimensional_with_two_inputs(self) -> None:
        rng = np.random.default_rng(5)
        A = np.eye(3) + 0.1 * rng.normal(size=(3, 3))
        B = rng.normal(size=(3, 2))
        K, _ = dlqr(A, B, np.eye(3), np.eye(2))
        Acl = A + B @ K
        W = Zonotope(np.zeros(3), 0.05 * B)  # a planar disturbance set in R^3
        Z = mrpi_outer(Acl, W, epsilon=1e-3)
        assert_invariant(Acl, Z, W)
        X = simulate_disturbed(Acl, W, steps=100, runs=50, seed=3)
        assert Z.to_hpolytope().contains(X, tol=1e-9).all()

    def test_point_disturbance_gives_the_fixed_point(self) -> None:
        r = mrpi_approximation(ACL_PAPER, Box([0.2, 0.2], [0.2, 0.2]), epsilon=1e-3)
        assert r.s == 0 and r.zonotope.n_generators == 0
        np.testing.assert_allclose(r.zonotope.center, np.linalg.solve(np.eye(2) - ACL_PAPER, [0.2, 0.2]))

    def test_disturbance_sum_is_reachable_set(self) -> None:
        F3 = disturbance_sum(ACL_PAPER, W_PAPER, 3)
        assert F3.n_generators == 6
        X = simulate_disturbed(ACL_PAPER, Zonotope.from_box(W_PAPER), steps=3, runs=500, seed=0)[-500:]
        assert F3.to_hpolytope().contains(X, tol=1e-9).all()


class TestMrpiErrors:
    def test_unstable_closed_loop(self) -> None:
        msg = "`Acl` must be Schur stable (spectral radius < 1); got spectral radius 1."
        with pytest.raises(ValidationError, match=re.escape(msg)):
            mrpi_outer(A_PAPER, W_PAPER)

    def test_dimension_mismatch(self) -> None:
        msg = "`W` has dimension 3; expected 2 to match `Acl` of shape (2, 2)."
        with pytest.raises(ShapeError, match=re.escape(msg)):
            mrpi_outer(ACL_PAPER, Box([-1, -1, -1], [1, 1, 1]))

    def test_wrong_disturbance_type(self) -> None:
        with pytest.raises(TypeError, match=re.escape("`W` must be a Zonotope or a Box; got ndarray.")):
            mrpi_outer(ACL_PAPER, np.ones(2))  # type: ignore[arg-type]

    def test_bad_epsilon(self) -> None:
        with pytest.raises(ValidationError, match=re.escape("`epsilon` must be a finite number > 0; got 0.0.")):
            mrpi_outer(ACL_PAPER, W_PAPER, epsilon=0.0)

    def test_max_terms_reached(self) -> None:
        slow = 0.99 * np.eye(2)
        msg = "mRPI approximation: the accuracy `epsilon` = 1e-06 was not reached within `max_terms` = 50 terms"
        with pytest.raises(SolverError, match=re.escape(msg)):
            mrpi_outer(slow, W_PAPER, epsilon=1e-6, max_terms=50)

    def test_alpha_needs_full_dimensional_w(self) -> None:
        msg = "mrpi_alpha needs a full-dimensional `W`; its generators do not span R^n."
        with pytest.raises(ValidationError, match=re.escape(msg)):
            mrpi_alpha(ACL_PAPER, Zonotope([0.0, 0.0], B_PAPER), 3)


# ====================================================================== Algorithm 1 in batches
def algorithm1_term_by_term(Acl: np.ndarray, G: np.ndarray, epsilon: float) -> tuple[int, float, np.ndarray]:
    """The paper's loop, one term per iteration: ``s``, ``alpha`` and the generators of Z (centred W)."""
    P = Zonotope(np.zeros(G.shape[0]), G).to_hpolytope()
    power = np.eye(G.shape[0])
    support = np.zeros(G.shape[0])
    blocks = []
    for s in range(1, 100_000):
        blocks.append(power @ G)
        support += np.abs(blocks[-1]).sum(axis=1)
        power = Acl @ power
        alpha = float((np.abs(P.H @ power @ G).sum(axis=1) / P.h).max())
        if alpha < 1.0 and alpha / (1.0 - alpha) * support.max() <= epsilon:
            return s, alpha, np.concatenate(blocks, axis=1) / (1.0 - alpha)
    raise AssertionError("no convergence")


@pytest.mark.parametrize(("rho", "seed"), [(0.5, 0), (0.9, 1), (0.97, 2), (0.995, 3)])
def test_batched_algorithm_matches_the_term_by_term_loop(rho: float, seed: int) -> None:
    # rho = 0.995 needs over 256 terms: the answer crosses several batches
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(3, 3))
    Acl = rho * A / np.abs(np.linalg.eigvals(A)).max()
    G = rng.normal(size=(3, 4))
    s, alpha, gens = algorithm1_term_by_term(Acl, G, 1e-3)
    r = mrpi_approximation(Acl, Zonotope(np.zeros(3), G), epsilon=1e-3, max_terms=5000)
    assert r.s == s
    assert r.alpha == pytest.approx(alpha, rel=1e-9)
    np.testing.assert_allclose(r.zonotope.generators, gens, rtol=1e-9, atol=1e-12)
    # the term limit is honoured exactly at s, also inside a batch
    assert mrpi_approximation(Acl, Zonotope(np.zeros(3), G), epsilon=1e-3, max_terms=s).s == s
    with pytest.raises(SolverError, match=re.escape(f"within `max_terms` = {s - 1} terms")):
        mrpi_approximation(Acl, Zonotope(np.zeros(3), G), epsilon=1e-3, max_terms=s - 1)


# ====================================================================== BLAS threads
def test_blas_single_threaded_restores_the_thread_counts() -> None:
    from threadpoolctl import threadpool_info

    def counts() -> list[int]:
        return [lib["num_threads"] for lib in threadpool_info() if lib["user_api"] == "blas"]

    K0, _ = dlqr(A_PAPER, B_PAPER, np.eye(2), np.eye(1))
    before = counts()
    if not before:
        pytest.skip("threadpoolctl finds no BLAS library in this process")
    with blas_single_threaded():
        assert counts() == [1] * len(before)
        with blas_single_threaded():
            K1, _ = dlqr(A_PAPER, B_PAPER, np.eye(2), np.eye(1))
        assert counts() == [1] * len(before)  # the inner exit keeps the outer limit
    assert counts() == before
    np.testing.assert_array_equal(K0, K1)  # one thread, the same numbers
    with pytest.raises(RuntimeError, match="inside"), blas_single_threaded():
        raise RuntimeError("inside")
    assert counts() == before


# ====================================================================== X ⊖ Z emptiness
@pytest.mark.parametrize("seed", range(6))
def test_tightened_emptiness_agrees_with_the_lp(seed: int) -> None:
    from milpreach.control.tube.sets import _tightened_empty

    rng = np.random.default_rng(seed)
    angles = np.arange(6) * np.pi / 3 + rng.uniform(-0.2, 0.2, size=6)
    H = np.stack([np.cos(angles), np.sin(angles)], axis=1)
    P = HPolytope(H, rng.uniform(0.5, 1.5, size=6))  # bounded, the origin in its interior
    for scale in (0.0, 0.3, 0.8, 1.5, 3.0):  # from "origin is a witness" to empty
        shrink = scale * rng.uniform(0.5, 1.5, size=6)
        expected = HPolytope(H, P.h - shrink).is_empty()
        assert _tightened_empty(P, shrink) is expected
    assert not _tightened_empty(P, np.zeros(6))
    one_row = np.zeros(6)
    one_row[0] = P.h[0] + 0.1  # the origin fails this row, points on the far side do not
    assert not _tightened_empty(P, one_row)
    assert _tightened_empty(P, P.h + 10.0)  # every row pushed past the origin by 10: empty (an LP decides)
