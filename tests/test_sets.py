"""Tests of the set algebra: Box, Zonotope, HPolytope and the Pontryagin difference."""

from __future__ import annotations

import itertools
import re

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial import ConvexHull

from milpreach.core.errors import ShapeError, ValidationError
from milpreach.core.sets import Box, HPolytope, Zonotope, pontryagin_difference, shrunk_box


def random_directions(n: int, k: int, seed: int = 0) -> np.ndarray:
    D = np.random.default_rng(seed).normal(size=(k, n))
    return D / np.linalg.norm(D, axis=1, keepdims=True)


def all_corners(z: Zonotope) -> np.ndarray:
    """Every point c + G xi with xi in {-1, 1}^m (the vertices are among them)."""
    signs = np.array(list(itertools.product([-1.0, 1.0], repeat=z.n_generators)))
    return z.center + signs @ z.generators.T


def shoelace(V: np.ndarray) -> float:
    x, y = V[:, 0], V[:, 1]
    return 0.5 * abs(float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))


@pytest.fixture
def zono2() -> Zonotope:
    rng = np.random.default_rng(3)
    return Zonotope(rng.normal(size=2), rng.normal(size=(2, 5)))


# ====================================================================== Box
class TestBox:
    def test_constructor_copies_and_freezes(self) -> None:
        lo = np.array([0.0, -1.0])
        box = Box(lo, [1, 2])
        lo[0] = 5.0
        assert box.lower[0] == 0.0
        assert box.lower.dtype == np.float64
        with pytest.raises(ValueError):
            box.lower[0] = 1.0
        assert np.array_equal(box.center, [0.5, 0.5])
        assert np.array_equal(box.radius, [0.5, 1.5])

    def test_scalar_bounds_become_one_dimensional(self) -> None:
        assert Box(0, 1).dim == 1

    def test_point_linf_hull(self) -> None:
        p = Box.point([1.0, 2.0])
        assert p.volume() == 0.0 and p.contains([1.0, 2.0])
        b = Box.linf([1.0, 2.0], 0.5)
        assert np.array_equal(b.lower, [0.5, 1.5]) and np.array_equal(b.upper, [1.5, 2.5])
        h = Box.hull([[0.0, 1.0], [2.0, -1.0], [1.0, 0.0]])
        assert np.array_equal(h.lower, [0.0, -1.0]) and np.array_equal(h.upper, [2.0, 1.0])

    def test_lower_above_upper_is_named(self) -> None:
        with pytest.raises(ValidationError, match=re.escape("`lower` must be <= `upper`; at index 1 lower = ")) as e:
            Box([0.0, 2.0], [1.0, 1.0])
        assert "2.0" in str(e.value) and "1.0" in str(e.value)

    def test_nan_is_named(self) -> None:
        with pytest.raises(ValidationError, match=re.escape("`lower` must be finite; `lower[1]` is nan.")):
            Box([0.0, np.nan], [1.0, 1.0])

    def test_shape_mismatch_is_named(self) -> None:
        msg = "`lower` has shape (2,) but `upper` has shape (3,); expected equal shapes."
        with pytest.raises(ShapeError, match=re.escape(msg)):
            Box([0.0, 0.0], [1.0, 1.0, 1.0])

    def test_negative_radius_is_refused(self) -> None:
        with pytest.raises(ValidationError, match=re.escape("`radius` must be >= 0; got")):
            Box.linf([0.0, 0.0], -1.0)

    def test_volume_single_and_batch(self) -> None:
        assert Box([0, 0, 0], [1, 2, 3]).volume() == 6.0
        batch = Box([[0, 0], [1, 1]], [[1, 2], [4, 2]])
        assert np.array_equal(batch.volume(), [2.0, 3.0])
        assert batch.batch_size == 2 and batch[1].volume() == 3.0

    def test_product(self) -> None:
        p = Box.product(Box([0], [1]), Box([-1, -2], [1, 2]))
        assert np.array_equal(p.lower, [0, -1, -2]) and np.array_equal(p.upper, [1, 1, 2])
        assert p.volume() == 8.0
        batched = Box.product(Box([[0], [1]], [[1], [3]]), Box([5], [6]))
        assert batched.lower.shape == (2, 2) and np.array_equal(batched.volume(), [1.0, 2.0])

    def test_product_needs_a_box(self) -> None:
        with pytest.raises(ValidationError, match=re.escape("Box.product needs at least one box; got none.")):
            Box.product()

    def test_contains_and_sample(self) -> None:
        box = Box([-1.0, 0.0], [1.0, 3.0])
        X = box.sample(500, rng=0)
        assert box.contains(X).all()
        assert box.contains([0.0, 1.0]) and not box.contains([0.0, 3.5])
        assert box.contains([1.0 + 1e-12, 1.0], tol=1e-9)

    def test_intersection(self) -> None:
        a, b = Box([0, 0], [2, 2]), Box([1, -1], [3, 1])
        c = a.intersection(b)
        assert c is not None
        assert np.array_equal(c.lower, [1, 0]) and np.array_equal(c.upper, [2, 1])
        assert a.intersection(Box([3, 3], [4, 4])) is None

    def test_vertices(self) -> None:
        V = Box([0, 0, 0], [1, 2, 3]).vertices()
        assert V.shape == (8, 3)
        assert {tuple(v) for v in V} == set(itertools.product([0.0, 1.0], [0.0, 2.0], [0.0, 3.0]))


# ====================================================================== Zonotope
class TestZonotopeBasics:
    def test_arrays_are_readonly_float64(self) -> None:
        z = Zonotope([0, 1], [[1, 0], [0, 2]])
        assert z.center.dtype == np.float64 and z.generators.dtype == np.float64
        assert not z.center.flags.writeable and not z.generators.flags.writeable
        assert z.dim == 2 and z.n_generators == 2

    def test_point_zonotope(self) -> None:
        z = Zonotope([1.0, 2.0], np.zeros((2, 0)))
        assert z.n_generators == 0 and z.volume() == 0.0
        assert z.support([1.0, 1.0]) == 3.0

    def test_generator_shape_is_named(self) -> None:
        msg = "`generators` has shape (3, 2); expected (2, m) to match the 2-dimensional `center`."
        with pytest.raises(ShapeError, match=re.escape(msg)):
            Zonotope([0.0, 0.0], np.ones((3, 2)))

    def test_nan_generator_is_named(self) -> None:
        with pytest.raises(ValidationError, match=re.escape("`generators` must be finite; `generators[1, 0]` is nan.")):
            Zonotope([0.0, 0.0], [[1.0], [np.nan]])

    def test_center_must_be_a_vector(self) -> None:
        with pytest.raises(ShapeError, match=re.escape("`center` must be 1-D; got shape (2, 2).")):
            Zonotope(np.zeros((2, 2)), np.zeros((2, 1)))

    def test_direction_shape_is_named(self, zono2: Zonotope) -> None:
        with pytest.raises(ShapeError, match=re.escape("`direction` has shape (3,); expected (2,) or (k, 2).")):
            zono2.support([1.0, 0.0, 0.0])


class TestZonotopeSupport:
    def test_support_is_the_max_over_all_corners(self, zono2: Zonotope) -> None:
        D = random_directions(2, 200)
        h = zono2.support(D)
        assert h.shape == (200,)
        np.testing.assert_allclose(h, (all_corners(zono2) @ D.T).max(axis=0), rtol=0, atol=1e-12)

    def test_sampled_points_never_exceed_the_support(self, zono2: Zonotope) -> None:
        D = random_directions(2, 100, seed=1)
        X = zono2.sample(5000, rng=2)
        assert np.all(zono2.support(D) + 1e-12 >= X @ D.T)

    def test_single_direction_returns_a_float(self, zono2: Zonotope) -> None:
        assert isinstance(zono2.support([1.0, 0.0]), float)

    def test_interval_hull_matches_axis_supports(self, zono2: Zonotope) -> None:
        hull = zono2.interval_hull()
        eye = np.eye(2)
        np.testing.assert_allclose(hull.upper, zono2.support(eye))
        np.testing.assert_allclose(hull.lower, -zono2.support(-eye))
        assert hull.contains(zono2.sample(1000, rng=0)).all()

    def test_linear_map_support_identity(self, zono2: Zonotope) -> None:
        M = np.array([[1.0, 2.0], [0.5, -1.0], [3.0, 0.0]])
        image = zono2.linear_map(M)
        D = random_directions(3, 50)
        np.testing.assert_allclose(image.support(D), zono2.support(D @ M), atol=1e-12)

    def test_linear_map_shape_is_named(self, zono2: Zonotope) -> None:
        msg = "`M` has shape (2, 3); expected (p, 2) to act on this 2-D zonotope."
        with pytest.raises(ShapeError, match=re.escape(msg)):
            zono2.linear_map(np.ones((2, 3)))

    def test_minkowski_sum_adds_supports(self, zono2: Zonotope) -> None:
        box = Box([-1.0, 0.0], [2.0, 0.5])
        other = Zonotope([1.0, 1.0], [[0.3], [0.2]])
        D = random_directions(2, 50)
        total = zono2.minkowski_sum(box).minkowski_sum(other)
        expected = zono2.support(D) + D @ box.center + np.abs(D) @ box.radius + other.support(D)
        np.testing.assert_allclose(total.support(D), expected, atol=1e-12)

    def test_minkowski_sum_dimension_mismatch(self, zono2: Zonotope) -> None:
        msg = "Zonotope.minkowski_sum: the sets have dimensions 2 and 3; expected equal dimensions."
        with pytest.raises(ShapeError, match=re.escape(msg)):
            zono2.minkowski_sum(Box([0, 0, 0], [1, 1, 1]))

    def test_from_box_keeps_the_box(self) -> None:
        box = Box([-1.0, 2.0, 0.0], [1.0, 5.0, 0.0])
        z = Zonotope.from_box(box)
        assert z.n_generators == 2  # the flat side needs no generator
        hull = z.interval_hull()
        np.testing.assert_array_equal(hull.lower, box.lower)
        np.testing.assert_array_equal(hull.upper, box.upper)

    def test_from_box_refuses_a_batch(self) -> None:
        with pytest.raises(ShapeError, match=re.escape("`box` must be a single Box; got a batch of 2 boxes.")):
            Zonotope.from_box(Box([[0.0], [1.0]], [[1.0], [2.0]]))

    def test_translate_and_scale(self, zono2: Zonotope) -> None:
        d = np.array([1.0, -2.0])
        D = random_directions(2, 20)
        np.testing.assert_allclose(zono2.translate(d).support(D), zono2.support(D) + D @ d)
        np.testing.assert_allclose(zono2.scale(2.0).support(D), 2.0 * zono2.support(D))


class TestZonotopeVolume:
    def test_unit_cubes(self) -> None:
        for n in range(1, 6):
            assert Zonotope.from_box(Box(-np.ones(n), np.ones(n))).volume() == pytest.approx(2.0**n)

    def test_area_matches_shoelace_of_vertices(self, zono2: Zonotope) -> None:
        V = zono2.vertices()
        assert V.shape == (2 * zono2.n_generators, 2)
        assert zono2.volume() == pytest.approx(shoelace(V), rel=1e-12)

    def test_area_is_the_sum_over_generator_pairs(self) -> None:
        G = np.random.default_rng(12).normal(size=(2, 30))
        pairs = sum(abs(np.linalg.det(G[:, [i, j]])) for i, j in itertools.combinations(range(30), 2))
        assert Zonotope(np.zeros(2), G).volume() == pytest.approx(4.0 * pairs, rel=1e-12)

    def test_area_matches_monte_carlo(self, zono2: Zonotope) -> None:
        hull = zono2.interval_hull()
        X = hull.sample(200_000, rng=5)
        inside = zono2.to_hpolytope().contains(X).mean()
        # 200k samples: standard error of the hit rate is below 0.12 %
        assert inside * hull.volume() == pytest.approx(zono2.volume(), rel=0.01)

    @pytest.mark.parametrize("n, m", [(3, 3), (3, 6), (4, 6)])
    def test_volume_matches_convex_hull(self, n: int, m: int) -> None:
        rng = np.random.default_rng(n * 10 + m)
        z = Zonotope(rng.normal(size=n), rng.normal(size=(n, m)))
        assert z.volume() == pytest.approx(ConvexHull(all_corners(z)).volume, rel=1e-9)

    def test_volume_3d_matches_monte_carlo(self) -> None:
        rng = np.random.default_rng(11)
        z = Zonotope(np.zeros(3), rng.normal(size=(3, 5)))
        hull = z.interval_hull()
        X = hull.sample(200_000, rng=1)
        inside = z.to_hpolytope().contains(X).mean()
        assert inside * hull.volume() == pytest.approx(z.volume(), rel=0.02)

    def test_flat_zonotope_has_zero_volume(self) -> None:
        assert Zonotope(np.zeros(3), np.ones((3, 2))).volume() == 0.0
        # three coplanar generators: every determinant vanishes
        G = np.array([[1.0, 0.0, 1.0], [0.0, 1.0, 1.0], [0.0, 0.0, 0.0]])
        assert Zonotope(np.zeros(3), G).volume() == pytest.approx(0.0, abs=1e-12)

    @settings(derandomize=True, deadline=None, max_examples=40)
    @given(
        st.lists(
            st.tuples(st.floats(-5, 5, allow_nan=False), st.floats(-5, 5, allow_nan=False)), min_size=1, max_size=8
        )
    )
    def test_area_equals_shoelace_property(self, gens: list[tuple[float, float]]) -> None:
        z = Zonotope([0.3, -0.2], np.array(gens).T)
        V = z.vertices()
        area = shoelace(V) if V.shape[0] >= 3 else 0.0
        assert z.volume() == pytest.approx(area, rel=1e-9, abs=1e-9)


class TestZonotopeReduceOrder:
    def test_result_contains_the_original(self) -> None:
        rng = np.random.default_rng(7)
        z = Zonotope(rng.normal(size=3), rng.normal(size=(3, 20)))
        r = z.reduce_order(8)
        assert r.n_generators <= 8
        D = random_directions(3, 2000, seed=8)
        assert np.all(r.support(D) >= z.support(D) - 1e-12)
        # every corner of the original is inside the reduced zonotope's H-representation
        corners = z.center + np.random.default_rng(9).choice([-1.0, 1.0], size=(2000, 20)) @ z.generators.T
        assert r.to_hpolytope().contains(corners, tol=1e-9).all()

    def test_small_zonotope_unchanged(self, zono2: Zonotope) -> None:
        assert zono2.reduce_order(10) is zono2

    def test_reduce_to_a_box(self, zono2: Zonotope) -> None:
        r = zono2.reduce_order(2)
        hull = zono2.interval_hull()
        np.testing.assert_allclose(r.interval_hull().lower, hull.lower)
        np.testing.assert_allclose(r.volume(), hull.volume())

    def test_too_few_generators_is_named(self, zono2: Zonotope) -> None:
        msg = "`max_generators` must be >= the dimension 2 (the boxed generators alone need 2); got 1."
        with pytest.raises(ValidationError, match=re.escape(msg)):
            zono2.reduce_order(1)


class TestZonotopePoints:
    def test_contains_by_lp(self, zono2: Zonotope) -> None:
        P = zono2.to_hpolytope()
        X = zono2.interval_hull().sample(60, rng=4)
        np.testing.assert_array_equal(zono2.contains(X), P.contains(X, tol=1e-9))
        assert zono2.contains(zono2.center)

    def test_contains_vertices_and_rejects_points_just_outside(self, zono2: Zonotope) -> None:
        V = zono2.vertices()
        assert zono2.contains(V).all()
        outward = V - zono2.center
        outward /= np.linalg.norm(outward, axis=1, keepdims=True)
        assert not zono2.contains(V + 1e-3 * outward).any()

    def test_samples_are_inside(self, zono2: Zonotope) -> None:
        P = zono2.to_hpolytope()
        assert P.contains(zono2.sample(2000, rng=1), tol=1e-9).all()
        assert P.contains(zono2.sample_vertices(2000, rng=1), tol=1e-9).all()

    def test_vertices_merge_parallel_generators(self) -> None:
        z = Zonotope([0.0, 0.0], [[1.0, 2.0, 0.0], [0.0, 0.0, 1.0]])
        V = z.vertices()
        assert V.shape == (4, 2)
        assert {tuple(v) for v in np.round(V, 12)} == {(-3.0, -1.0), (3.0, -1.0), (3.0, 1.0), (-3.0, 1.0)}

    def test_vertices_only_in_2d(self) -> None:
        msg = "Zonotope.vertices is implemented for 2-D zonotopes; this one has dimension 3."
        with pytest.raises(ShapeError, match=re.escape(msg)):
            Zonotope(np.zeros(3), np.eye(3)).vertices()

    def test_to_hpolytope_support_matches(self) -> None:
        rng = np.random.default_rng(2)
        z = Zonotope(rng.normal(size=3), rng.normal(size=(3, 4)))
        P = z.to_hpolytope()
        D = random_directions(3, 10, seed=3)
        np.testing.assert_allclose(P.support(D), z.support(D), rtol=1e-7, atol=1e-7)

    def test_to_hpolytope_needs_full_dimension(self) -> None:
        msg = (
            "Zonotope.to_hpolytope needs a full-dimensional zonotope; its 2 generators span a space of dimension 1 < 2."
        )
        with pytest.raises(ValidationError, match=re.escape(msg)):
            Zonotope([0.0, 0.0], [[1.0, 2.0], [1.0, 2.0]]).to_hpolytope()


# ====================================================================== HPolytope
@pytest.fixture
def triangle() -> HPolytope:
    # x >= 0, y >= 0, x + y <= 1
    return HPolytope([[-1.0, 0.0], [0.0, -1.0], [1.0, 1.0]], [0.0, 0.0, 1.0])


class TestHPolytope:
    def test_validation_messages(self) -> None:
        msg = "`h` has shape (2,); expected (3,) to match the 3 rows of `H`."
        with pytest.raises(ShapeError, match=re.escape(msg)):
            HPolytope(np.ones((3, 2)), [1.0, 1.0])
        with pytest.raises(ShapeError, match=re.escape("`H` must have shape (k, n) with n >= 1; got (3,).")):
            HPolytope(np.ones(3), [1.0, 1.0, 1.0])
        with pytest.raises(ValidationError, match=re.escape("`h` must be finite; `h[1]` is inf.")):
            HPolytope(np.ones((2, 2)), [1.0, np.inf])

    def test_support_of_a_box_by_lp(self) -> None:
        box = Box([-1.0, 0.0, 2.0], [1.0, 3.0, 2.5])
        P = HPolytope.from_box(box)
        D = random_directions(3, 20)
        np.testing.assert_allclose(P.support(D), D @ box.center + np.abs(D) @ box.radius, atol=1e-9)

    def test_support_of_the_triangle(self, triangle: HPolytope) -> None:
        np.testing.assert_allclose(triangle.support([[1.0, 0.0], [1.0, 1.0], [-1.0, -1.0], [1.0, 2.0]]), [1, 1, 0, 2])

    def test_unbounded_and_empty_supports(self) -> None:
        half = HPolytope([[1.0, 0.0]], [1.0])
        assert half.support([1.0, 0.0]) == 1.0
        assert half.support([-1.0, 0.0]) == np.inf
        empty = HPolytope([[1.0, 0.0], [-1.0, 0.0]], [-1.0, -1.0])
        assert empty.is_empty() and empty.support([1.0, 0.0]) == -np.inf
        assert not half.is_empty()

    def test_contains(self, triangle: HPolytope) -> None:
        assert triangle.contains([0.2, 0.2]) and not triangle.contains([0.6, 0.6])
        np.testing.assert_array_equal(triangle.contains([[0.0, 0.0], [1.0, 0.0], [-0.1, 0.0]]), [True, True, False])

    def test_bounding_box(self, triangle: HPolytope) -> None:
        box = triangle.bounding_box()
        assert box is not None
        np.testing.assert_allclose(box.lower, [0, 0], atol=1e-9)
        np.testing.assert_allclose(box.upper, [1, 1], atol=1e-9)
        assert HPolytope([[1.0], [-1.0]], [-1.0, -1.0]).bounding_box() is None

    def test_unbounded_bounding_box_is_named(self) -> None:
        msg = "the polyhedron is unbounded along coordinate 0; it has no bounding box."
        with pytest.raises(ValidationError, match=re.escape(msg)):
            HPolytope([[0.0, 1.0], [0.0, -1.0]], [1.0, 1.0]).bounding_box()

    def test_intersect(self, triangle: HPolytope) -> None:
        cut = triangle.intersect(HPolytope([[1.0, 0.0]], [0.25]))
        assert cut.n_constraints == 4
        assert cut.support([1.0, 0.0]) == pytest.approx(0.25)
        assert cut.contains([0.2, 0.7]) and not cut.contains([0.3, 0.1])

    def test_intersect_can_be_empty(self, triangle: HPolytope) -> None:
        assert triangle.intersect(HPolytope([[-1.0, -1.0]], [-2.0])).is_empty()

    def test_chebyshev_center(self) -> None:
        c, r = HPolytope.from_box(Box([0.0, 0.0], [4.0, 2.0])).chebyshev_center()
        assert r == pytest.approx(1.0)
        assert c[1] == pytest.approx(1.0) and 1.0 - 1e-9 <= c[0] <= 3.0 + 1e-9

    def test_chebyshev_center_of_empty_set(self) -> None:
        with pytest.raises(ValidationError, match=re.escape("the polyhedron is empty; it has no Chebyshev center.")):
            HPolytope([[1.0], [-1.0]], [-1.0, -1.0]).chebyshev_center()


# ====================================================================== Pontryagin difference
class TestPontryagin:
    def test_box_minus_box_exact(self) -> None:
        out = pontryagin_difference(Box([0.0, -1.0], [4.0, 1.0]), Box([-0.5, 0.0], [1.0, 0.25]))
        assert isinstance(out, Box)
        np.testing.assert_allclose(out.lower, [0.5, -1.0])
        np.testing.assert_allclose(out.upper, [3.0, 0.75])

    def test_box_minus_itself_is_a_point_despite_rounding(self) -> None:
        box = Box([0.1, -0.3], [0.7, 0.3])
        out = pontryagin_difference(box, Box.linf(box.center - box.center, box.radius))
        assert isinstance(out, Box)
        np.testing.assert_allclose(out.lower, box.center, atol=1e-15)
        assert out.volume() == 0.0

    def test_shrunk_box_from_supports(self) -> None:
        # [l + h_S(-e), u - h_S(e)]: supports up = (0.5, 0.25), down = (1.0, 0.0)
        out = shrunk_box(np.array([0.0, -1.0]), np.array([4.0, 1.0]), np.array([0.5, 0.25]), np.array([1.0, 0.0]))
        assert isinstance(out, Box)
        np.testing.assert_array_equal(out.lower, [1.0, -1.0])
        np.testing.assert_array_equal(out.upper, [3.5, 0.75])
        # bounds crossing by rounding (1e-14, under 1e-12 of the scale) meet at their midpoint
        lo, hi = np.array([-1.0]), np.array([1.0])
        point = shrunk_box(lo, hi, np.array([1.0 + 1e-14]), np.array([1.0]))
        assert point is not None
        assert point.lower[0] == point.upper[0] == pytest.approx(-0.5e-14, abs=1e-16)
        # crossing by more is empty, and so is an infinite support
        assert shrunk_box(lo, hi, np.array([1.5]), np.array([1.0])) is None
        assert shrunk_box(lo, hi, np.array([np.inf]), np.array([0.0])) is None

    def test_empty_difference_is_none(self) -> None:
        assert pontryagin_difference(Box([0.0], [1.0]), Box([-1.0], [1.0])) is None
        P = HPolytope.from_box(Box([0.0, 0.0], [1.0, 1.0]))
        assert pontryagin_difference(P, Zonotope([0.0, 0.0], [[1.0], [1.0]])) is None

    def test_box_minus_zonotope(self, zono2: Zonotope) -> None:
        A = Box([-10.0, -10.0], [10.0, 10.0])
        out = pontryagin_difference(A, zono2)
        assert isinstance(out, Box)
        hull = zono2.interval_hull()
        np.testing.assert_allclose(out.lower, A.lower - hull.lower)
        np.testing.assert_allclose(out.upper, A.upper - hull.upper)

    @pytest.mark.parametrize("kind", ["box", "hpoly"])
    def test_difference_plus_b_stays_in_a(self, kind: str, zono2: Zonotope) -> None:
        # (A ⊖ B) ⊕ B ⊆ A, sampled
        rng = np.random.default_rng(0)
        base = Box([-8.0, -6.0], [9.0, 7.0])
        A: Box | HPolytope = (
            base
            if kind == "box"
            else HPolytope(
                np.concatenate([np.eye(2), -np.eye(2), [[1.0, 1.0], [1.0, -2.0]]]),
                np.concatenate([base.upper, -base.lower, [10.0, 12.0]]),
            )
        )
        diff = pontryagin_difference(A, zono2)
        assert diff is not None
        region = diff if isinstance(diff, Box) else diff.bounding_box()
        assert region is not None
        P = region.sample(4000, rng=rng)
        if isinstance(diff, HPolytope):
            P = P[diff.contains(P)]
        assert P.shape[0] > 500
        shifted = P + zono2.sample_vertices(P.shape[0], rng=rng)
        inside = A.contains(shifted, tol=1e-9)
        assert np.all(inside)

    def test_hpolytope_difference_is_tight(self, triangle: HPolytope) -> None:
        B = Box([-0.05, -0.05], [0.05, 0.05])
        diff = triangle.pontryagin_difference(B)
        assert diff is not None
        # the shrunken triangle: x, y >= 0.05 and x + y <= 0.9
        np.testing.assert_allclose(diff.h, [-0.05, -0.05, 0.9])
        # a point just outside the difference has some b in B that leaves the triangle
        p = np.array([0.45, 0.45]) + 1e-3
        assert not diff.contains(p)
        assert not triangle.contains(p + B.upper)

    def test_dimension_mismatch(self) -> None:
        msg = "pontryagin_difference: the sets have dimensions 2 and 1; expected equal dimensions."
        with pytest.raises(ShapeError, match=re.escape(msg)):
            pontryagin_difference(Box([0.0, 0.0], [1.0, 1.0]), Box([0.0], [0.1]))

    def test_unsupported_kinds(self, zono2: Zonotope) -> None:
        with pytest.raises(TypeError, match=re.escape("`A` must be a Box or an HPolytope; got Zonotope.")):
            pontryagin_difference(zono2, Box([0.0, 0.0], [0.1, 0.1]))  # type: ignore[arg-type]
        with pytest.raises(TypeError, match=re.escape("`B` must be a Box, Zonotope or HPolytope; got list.")):
            pontryagin_difference(Box([0.0], [1.0]), [0.1])  # type: ignore[arg-type]
