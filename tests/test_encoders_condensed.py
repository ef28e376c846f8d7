"""The condensed big-M encoding (equalities and stable neurons substituted, optional ideal
rows): same MILP as the full encoding, same LP relaxation without the ideal rows, a tighter
one with them, every forward pass feasible, and its errors."""

from __future__ import annotations

import re

import numpy as np
import pytest
from conftest import random_network
from hypothesis import given, settings
from hypothesis import strategies as st
from test_encoders import milp_extremes, pattern_extremes, tiny_case

from milpreach.core.errors import BigMError, ShapeError, ValidationError
from milpreach.core.nndm import NNDM
from milpreach.core.sets import Box
from milpreach.encoders import BOUND_METHODS, encode
from milpreach.encoders.condensed import CondensedEncoding, condense
from milpreach.solvers import HighsSolver


def condensed_extremes(ce: CondensedEncoding, relax: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Min and max of every ``x_k[j]`` (k = 1..N) over the condensed model, by HiGHS's MIP."""
    solver = HighsSolver(ce.model)
    N, nx = ce.horizon, ce.dyn.state_dim
    lo, hi = np.empty((N, nx)), np.empty((N, nx))
    for k in range(1, N + 1):
        for j in range(nx):
            c, off = ce.state_objective(k, j)
            for sense, out in (("min", lo), ("max", hi)):
                res = solver.solve(
                    c, sense=sense, offset=off, mip_rel_gap=1e-9, mip_abs_gap=1e-9, relax=relax, method="mip"
                )
                out[k - 1, j] = res.require_optimal().objective
    return lo, hi


def three_layer(seed: int, horizon: int, nx: int = 2, nu: int = 1) -> tuple[NNDM, Box, list[Box]]:
    rng = np.random.default_rng(seed)
    dyn = NNDM(random_network(rng, [nx + nu, 6, 6, nx], scale=1.3), nx, dt=0.2)
    x0 = Box.linf(rng.normal(size=nx) * 0.5, rng.uniform(0.05, 0.3, size=nx))
    return dyn, x0, [Box.linf(rng.normal(size=nu) * 0.5, 0.3) for _ in range(horizon)]


# ---------------------------------------------------------------------- the same MILP
@pytest.mark.parametrize(("seed", "hidden", "horizon"), [(30, [2, 1], 2), (31, [3], 2), (32, [2, 2], 1)])
@pytest.mark.parametrize("ideal", [0, 6])
def test_milp_range_equals_pattern_enumeration(seed: int, hidden: list[int], horizon: int, ideal: int) -> None:
    dyn, x0, controls = tiny_case(seed, hidden, horizon)
    lo, hi = condensed_extremes(condense(dyn, horizon, x0, controls, ideal_inputs=ideal))
    ref_lo, ref_hi = pattern_extremes(dyn, x0, controls)
    np.testing.assert_allclose(lo, ref_lo, atol=1e-6)
    np.testing.assert_allclose(hi, ref_hi, atol=1e-6)


@pytest.mark.parametrize("bounds", BOUND_METHODS)
def test_same_milp_and_same_lp_relaxation_as_the_full_encoding(bounds: str) -> None:
    dyn, x0, controls = three_layer(3, 2)
    enc = encode(dyn, 2, x0, controls, bounds=bounds)
    ce = condense(dyn, 2, x0, controls, bounds=bounds)
    assert ce.n_binaries == enc.n_binaries and ce.stats.bounds == bounds
    assert ce.model.n_cols < enc.model.n_cols and ce.model.n_rows < enc.model.n_rows
    for relax in (False, True):
        a, b = condensed_extremes(ce, relax=relax), milp_extremes(enc, relax=relax)
        np.testing.assert_allclose(a[0], b[0], atol=1e-7)
        np.testing.assert_allclose(a[1], b[1], atol=1e-7)


def test_ideal_rows_tighten_the_lp_and_keep_the_milp() -> None:
    dyn, x0, controls = three_layer(4, 1)
    plain = condense(dyn, 1, x0, controls, ideal_inputs=0)
    ideal = condense(dyn, 1, x0, controls, ideal_inputs=6)
    assert ideal.model.n_rows > plain.model.n_rows and ideal.model.n_cols == plain.model.n_cols
    assert np.count_nonzero(ideal.row_neuron >= 0) > np.count_nonzero(plain.row_neuron >= 0)
    lp_plain, lp_ideal = condensed_extremes(plain, relax=True), condensed_extremes(ideal, relax=True)
    assert np.all(lp_ideal[0] >= lp_plain[0] - 1e-9) and np.all(lp_ideal[1] <= lp_plain[1] + 1e-9)
    assert np.any(lp_ideal[0] > lp_plain[0] + 1e-6) or np.any(lp_ideal[1] < lp_plain[1] - 1e-6)
    for got, want in zip(condensed_extremes(ideal), condensed_extremes(plain), strict=True):
        np.testing.assert_allclose(got, want, atol=1e-7)


@settings(max_examples=25, derandomize=True, deadline=None)
@given(seed=st.integers(0, 10_000), horizon=st.integers(1, 3), ideal=st.sampled_from([0, 3, 6]))
def test_every_forward_pass_is_a_feasible_point(seed: int, horizon: int, ideal: int) -> None:
    dyn, x0, controls = three_layer(seed, horizon)
    ce = condense(dyn, horizon, x0, controls, ideal_inputs=ideal)
    rng = np.random.default_rng(seed)
    for _ in range(20):
        x = x0.sample(1, rng)[0]
        us = np.stack([c.sample(1, rng)[0] for c in controls])
        y = ce.assignment(x, us)
        assert ce.violation(y) <= 1e-9
        np.testing.assert_allclose(ce.states(y), dyn.rollout(x, us), atol=1e-12)
        got_x, got_us = ce.inputs(y)
        np.testing.assert_allclose(got_x, x, atol=0)
        np.testing.assert_allclose(got_us, us, atol=0)
        np.testing.assert_array_equal(ce.forward_from(y), y)


# ---------------------------------------------------------------------- structure
def test_fixed_inputs_have_no_columns() -> None:
    dyn, _, controls = three_layer(5, 2)
    x = np.array([0.1, -0.2])
    pinned = [controls[0], Box.point(controls[1].center)]
    ce = condense(dyn, 2, x, pinned)
    # x0 is a point and u_1 is fixed: only u_0 is a free input column
    assert np.count_nonzero(ce.input_index >= 0) == 1
    np.testing.assert_allclose(ce.input_value[:2], x)
    assert ce.model.n_cols == 1 + 2 * ce.n_binaries
    np.testing.assert_allclose(ce.states(ce.assignment(x, [controls[0].center, controls[1].center]))[0], x)
    # the relaxed box of x_N (computed on demand) contains every reachable state
    lo, hi = ce.state_box(2)
    rng = np.random.default_rng(0)
    for _ in range(200):
        us = np.stack([c.sample(1, rng)[0] for c in pinned])
        x2 = dyn.rollout(x, us)[2]
        assert np.all(x2 >= lo - 1e-9) and np.all(x2 <= hi + 1e-9)


def test_objectives_map_to_states() -> None:
    dyn, x0, controls = three_layer(6, 2)
    ce = condense(dyn, 2, x0, controls)
    y = ce.assignment(x0.center, [c.center for c in controls])
    traj = dyn.rollout(x0.center, np.stack([c.center for c in controls]))
    for k in range(3):
        for j in range(2):
            c, off = ce.state_objective(k, j)
            assert c @ y + off == pytest.approx(traj[k, j], abs=1e-12)
    assert repr(ce).startswith("CondensedEncoding(horizon=2, bounds='crown'")


# ---------------------------------------------------------------------- errors
def test_condense_argument_messages() -> None:
    dyn, x0, controls = three_layer(7, 1)
    with pytest.raises(ValidationError, match=re.escape("`ideal_inputs` must be an integer >= 0; got -1.")):
        condense(dyn, 1, x0, controls, ideal_inputs=-1)
    with pytest.raises(ValidationError, match=re.escape("`ideal_inputs` must be an integer >= 0; got True.")):
        condense(dyn, 1, x0, controls, ideal_inputs=True)
    with pytest.raises(
        ValidationError, match=re.escape("`bounds` must be one of ['ibp', 'crown', 'unrolled', 'obbt']")
    ):
        condense(dyn, 1, x0, controls, bounds="lp")
    with pytest.raises(ShapeError, match=re.escape("`controls` has 1 boxes; expected 2 (one per step)")):
        condense(dyn, 2, x0, controls)
    with pytest.raises(TypeError, match=re.escape("`dyn` must be an NNDM; got str.")):
        condense("dyn", 1, x0, controls)  # type: ignore[arg-type]
    with pytest.raises(ValidationError, match=re.escape("`x0` must be bounded (finite)")):
        condense(dyn, 1, np.array([np.inf, 0.0]), controls)
    with pytest.raises(BigMError, match=re.escape("above `big_m_limit` = 0.001")):
        condense(dyn, 1, x0, controls, big_m_limit=1e-3)
    ce = condense(dyn, 1, x0, controls)
    with pytest.raises(ShapeError, match=re.escape("`x0` and `us` hold 4 values; expected 2 + 1 x 1 = 3.")):
        ce.assignment(np.zeros(2), np.zeros((1, 2)))
    with pytest.raises(ShapeError, match=re.escape(f"`y` has shape (2,); expected ({ce.model.n_cols},).")):
        ce.states(np.zeros(2))
    with pytest.raises(ValidationError, match=re.escape("`k` must be an integer in [0, 1]; got 2.")):
        ce.state_objective(2, 0)
    with pytest.raises(ValidationError, match=re.escape("`j` must be an integer in [0, 2); got 5.")):
        ce.state_objective(1, 5)
