"""The cell search's bounds and search moves: triangle relaxation, sparse QP bound, multi-level splits, heuristic."""

from __future__ import annotations

import dataclasses
import math
import multiprocessing
import re
from concurrent.futures import Executor, Future, ProcessPoolExecutor, ThreadPoolExecutor

import numpy as np
import pytest
import scipy.sparse as sp
from conftest import seeded_nndm

from milpreach.control.highs import cells as cells_module
from milpreach.control.highs.cell_bounds import (
    Linearized,
    cell_bounds,
    linearized_lb,
    net_of,
    nominal_pres,
    separable_min,
)
from milpreach.control.highs.cell_problem import CellProblem, StateRows
from milpreach.control.highs.cell_qps import CellQPs
from milpreach.control.highs.cells import CellSearch, _Cell
from milpreach.control.highs.patterns import patterns_of
from milpreach.control.highs.search_types import CellOptions, CellResult
from milpreach.core.errors import ValidationError
from milpreach.core.nndm import NNDM
from milpreach.milp.status import SolveStatus
from milpreach.solvers.qp import SmallQP, _farkas_2d, _farkas_2d_batch, _solve_2d, sparse_qp_lower_bound

DT = 0.1


def random_nndm(seed: int, nx: int = 2, nu: int = 2, hidden: tuple[int, ...] = (8, 8), scale: float = 2.0) -> NNDM:
    return seeded_nndm(seed, nx, nu, hidden, scale, DT)


def box_rows(bound: float, step: int, nx: int = 2) -> StateRows:
    return StateRows(np.vstack([np.eye(nx), -np.eye(nx)]), np.full(2 * nx, bound), step)


def problem_of(
    seed: int, N: int = 2, bound: float = 1.0, scenario_rows: bool = False, hidden: tuple[int, ...] = (8, 8)
) -> CellProblem:
    rng = np.random.default_rng(seed)
    rows = tuple(box_rows(bound, i) for i in range(1, N + 1))
    return CellProblem(
        random_nndm(seed, hidden=hidden),
        rng.uniform(-0.3, 0.3, 2),
        rng.uniform(-1.2, 1.2, (N + 1, 2)),
        np.eye(2),
        2.0 * np.eye(2),
        0.05 * np.eye(2),
        np.full((N, 2), -2.0),
        np.full((N, 2), 2.0),
        nominal_rows=rows,
        scenario_rows=rows if scenario_rows else (),
    )


def feasible_costs(problem: CellProblem, us: np.ndarray, scenarios: tuple[np.ndarray, ...]) -> np.ndarray:
    """Costs of the samples ``us`` ``(S, N n_u)`` that violate no row of any copy (batched rollouts)."""
    N = problem.horizon
    U = us.reshape(-1, N, problem.R.shape[0])
    ok = np.ones(U.shape[0], dtype=bool)
    for shift, rows in [(None, problem.nominal_rows)] + [(w, problem.scenario_rows) for w in scenarios]:
        xs = problem.dyn.rollout(problem.x, U if shift is None else U + shift)
        for r in rows:
            ok &= np.all(xs[:, r.step] @ r.H.T <= r.h, axis=1)
    return np.array([problem.cost(u) for u in us[ok]])


# ====================================================================== the triangle relaxation
@pytest.mark.parametrize(("seed", "n_scenarios"), [(0, 0), (1, 0), (2, 2)])
def test_triangle_bound_is_below_every_feasible_cost_and_above_the_crown_qp(seed: int, n_scenarios: int) -> None:
    # Soundness by sampling (the scenario copies' rows included), on random cells of a
    # random net at N = 2; and the triangle relaxation contains CROWN's linear bounds, so
    # its bound is at least the relaxation QP's (up to the solvers' accuracy).
    problem = problem_of(seed, scenario_rows=n_scenarios > 0)
    rng = np.random.default_rng(seed)
    scenarios = [rng.uniform(-0.3, 0.3, (2, 2)) for _ in range(n_scenarios)]
    search = CellSearch(problem, CellOptions(qp="clarabel"), scenarios)
    checked = 0
    for _ in range(8):
        c = rng.uniform(-1.5, 1.5, (2, 2))
        r = rng.uniform(0.1, 1.0, (2, 2))
        lo, hi = np.maximum(c - r, -2.0), np.minimum(c + r, 2.0)
        copies = search._bounds(lo[None], hi[None], search.shifts)[0]
        tri = search._triangle_lb(_Cell(lo, hi, -np.inf, copies))
        crown_qp = search._relaxation_lb(_Cell(lo, hi, -np.inf, copies))
        if crown_qp == math.inf:
            # CROWN's relaxation is infeasible on the cell, so the tighter one is too
            assert tri == math.inf
        else:
            assert tri >= crown_qp - 1e-6 * (1.0 + abs(crown_qp))
        us = rng.uniform(lo.reshape(-1), hi.reshape(-1), (2000, 4))
        feasible = feasible_costs(problem, us, search.scenarios)
        if feasible.size:
            checked += 1
            assert tri <= feasible.min() + 1e-9
    assert checked >= 3


def test_triangle_bound_is_exact_without_unstable_neurons() -> None:
    # On a cell where every neuron is stable the relaxation is the dynamics itself: its
    # bound is the cell's optimum, the leaf's QP over the one activation pattern.
    problem = problem_of(4, N=1, bound=50.0)
    search = CellSearch(problem, CellOptions(qp="clarabel"))
    lo, hi = np.full((1, 2), 0.3), np.full((1, 2), 0.3 + 1e-4)
    copies = search._bounds(lo[None], hi[None], search.shifts)[0]
    assert copies[0].unstable == 0
    cell = _Cell(lo, hi, -np.inf, copies)
    leaf_lower = search._leaf(cell)[0]
    assert search._triangle_lb(cell) == pytest.approx(leaf_lower, abs=1e-7)


@pytest.mark.parametrize("seed", [0, 2, 5])
def test_searches_with_and_without_the_triangle_bound_find_the_same_optimum(seed: int) -> None:
    # (without the linearized bound, which would make the triangle QPs skip the cells where
    # no constraint can bind)
    problem = problem_of(seed, hidden=(6, 6))
    plain = CellSearch(problem, CellOptions(qp="clarabel", triangle_after=None, linearized=None)).run()
    tri = CellSearch(problem, CellOptions(qp="clarabel", triangle_after=0, triangle_adaptive=False, linearized=None))
    res = tri.run()
    assert plain.status is res.status is SolveStatus.OPTIMAL
    assert tri.info["triangle_qps"] > 0
    assert res.upper == pytest.approx(plain.upper, abs=1e-7)
    assert res.lower <= plain.upper + 1e-7 and plain.lower <= res.upper + 1e-7
    assert res.u is not None and problem.violation(res.u) <= problem.feas_tol


def _root_cell(search: CellSearch) -> _Cell:
    lo, hi = search.p.lower.copy(), search.p.upper.copy()
    return _Cell(lo, hi, -np.inf, search._bounds(lo[None], hi[None], search.shifts)[0])


def test_the_triangle_bound_is_solved_only_where_the_crown_qp_leaves_the_cell_open() -> None:
    # The root box of a random net has far more than 16 activation patterns: a large cell.
    # (without the linearized bound: with it, a cell where no row can bind skips CROWN's QP)
    problem = problem_of(0, bound=50.0)
    options = CellOptions(qp="clarabel", triangle_after=0, triangle_adaptive=False, linearized=None)
    search = CellSearch(problem, options)
    search.nodes = 1
    crown = search._relaxation_lb(_root_cell(search))
    assert math.isfinite(crown)
    # an incumbent below CROWN's bound: its QP prunes the cell, no triangle QP is solved
    search.upper = crown - 1.0
    cell = _root_cell(search)
    assert search._process(cell, None) == "push"
    assert cell.lb == pytest.approx(crown) and "triangle_qps" not in search.info
    # no incumbent: the triangle QP bounds the cell too, at least as high as CROWN's
    search = CellSearch(problem, options)
    search.nodes = 1
    cell = _root_cell(search)
    assert search._process(cell, None) == "push"
    assert search.info["triangle_qps"] == 1
    assert cell.lb >= crown - 1e-6 * (1.0 + abs(crown))
    # the adaptive rule before it switches on: CROWN's QP alone
    search = CellSearch(problem, CellOptions(qp="clarabel", triangle_after=0, linearized=None))
    search.nodes = 1
    cell = _root_cell(search)
    search._process(cell, None)
    assert "triangle_qps" not in search.info and cell.lb == pytest.approx(crown)


def test_the_triangle_qp_is_solved_only_where_a_constraint_can_bind() -> None:
    # with the linearized bound on: rows far outside the reachable states, no triangle QP;
    # a scenario copy whose rows can bind, one
    options = CellOptions(qp="clarabel", triangle_after=0, triangle_adaptive=False)
    far = CellSearch(problem_of(0, bound=50.0), options)
    far.nodes = 1
    cell = _root_cell(far)
    assert far._constraints_idle(cell)
    assert far._process(cell, None) == "split" and "triangle_qps" not in far.info
    live = CellSearch(problem_of(0, scenario_rows=True), options, [np.full((2, 2), 0.1)])
    live.nodes = 1
    cell = _root_cell(live)
    assert not live._constraints_idle(cell)
    live._process(cell, None)
    assert live.info["triangle_qps"] == 1


def test_a_cell_where_no_constraint_can_bind_skips_the_crown_qp() -> None:
    # rows far outside the reachable states and no scenario: with the linearized bound on,
    # the root's CROWN QP is not solved (the cell is split at once); with it off, it is
    far = CellSearch(problem_of(0, bound=50.0), CellOptions(qp="clarabel"))
    far.nodes = 1
    cell = _root_cell(far)
    assert far._constraints_idle(cell)
    solves = far.qp.solves
    assert far._process(cell, None) == "split" and far.qp.solves == solves
    off = CellSearch(problem_of(0, bound=50.0), CellOptions(qp="clarabel", linearized=None))
    assert not off._constraints_idle(_root_cell(off))
    # nominal box rows that bind: the separable bound keeps the states in the box, no QP
    near = CellSearch(problem_of(0), CellOptions(qp="clarabel"))
    assert near._live_copies(_root_cell(near))[1][0] and near._constraints_idle(_root_cell(near))
    # a binding row across coordinates (no separable bound), a binding scenario copy or G
    # rows: the QP is solved
    problem = problem_of(0)
    across = (StateRows(np.array([[1.0, 1.0]]), np.array([0.5]), 1),)
    for search in (
        CellSearch(dataclasses.replace(problem, nominal_rows=across), CellOptions(qp="clarabel")),
        CellSearch(problem_of(0, scenario_rows=True), CellOptions(qp="clarabel"), [np.full((2, 2), 0.1)]),
        CellSearch(dataclasses.replace(problem, G=np.ones((1, 4)), g=np.array([1.0])), CellOptions(qp="clarabel")),
    ):
        assert not search._constraints_idle(_root_cell(search))


def test_the_adaptive_rule_switches_on_once_the_open_cells_stop_decreasing() -> None:
    search = CellSearch(problem_of(0), CellOptions(triangle_after=8000))
    dummy = object()

    def look(nodes: int, lbs: list[float]) -> bool:
        search.nodes = nodes
        search._watch_frontier([(lb, k, dummy) for k, lb in enumerate(lbs)])  # type: ignore[misc]
        return search._tri_on

    assert not look(7999, [0.0] * 500)  # before triangle_after: not even counted
    assert not look(8000, [0.0] * 300)  # the first count
    assert not look(9000, [0.0] * 900)  # within the window of 2048 cells: no new count
    assert not look(10048, [0.0] * 200)  # fewer open cells: CROWN's bounds converge
    # an incumbent of 1.0: the 150 cells bounded above it are not open any more
    search.upper = 1.0
    assert not look(12096, [0.0] * 199 + [2.0] * 150)
    assert "triangle_on_at" not in search.info
    assert look(14144, [0.0] * 199 + [0.5])  # as many as at the last count
    assert search.info["triangle_on_at"] == 14144
    assert look(14145, [])  # on for the rest of the search


def test_triangle_qps_take_at_most_their_share_of_the_cells_processed() -> None:
    # A fixed rule from the first cells on, on a model where CROWN's bounds leave the cells
    # open: the triangle QPs keep to their share of the search, and the optimum is the same
    problem = problem_of(2, N=2)
    free = CellSearch(problem, CellOptions(qp="clarabel", triangle_after=0, triangle_adaptive=False, linearized=None))
    res = free.run()
    qps = res.info.get("triangle_qps", 0)
    assert 0 < qps <= cells_module._TRIANGLE_SHARE * res.nodes + 1
    plain = CellSearch(problem, CellOptions(qp="clarabel", triangle_after=None, linearized=None)).run()
    assert res.upper == pytest.approx(plain.upper, rel=1e-7, abs=1e-9)


def test_the_triangle_bound_is_never_switched_on_without_triangle_after() -> None:
    for adaptive in (True, False):
        search = CellSearch(problem_of(0), CellOptions(triangle_after=None, triangle_adaptive=adaptive))
        for nodes in range(0, 20000, 2048):
            search.nodes = nodes
            search._watch_frontier([(0.0, 0, object())])  # type: ignore[list-item]
        assert "triangle_on_at" not in search.info
        search.nodes = 1
        search._process(_root_cell(search), None)
        assert "triangle_qps" not in search.info


# ====================================================================== the sparse QP bound
@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_sparse_qp_bound_matches_the_dense_qp_with_equalities_as_row_pairs(seed: int) -> None:
    rng = np.random.default_rng(seed)
    n, m, k = 6, 5, 2
    L = rng.normal(size=(3, n))
    H = L.T @ L  # PSD, singular: like the relaxation's Hessian (no weight on activations)
    g = rng.normal(size=n)
    lo, hi = -np.ones(n), np.ones(n)
    A = rng.normal(size=(m, n))
    v0 = rng.uniform(-0.5, 0.5, n)  # a feasible point, so that the QP is feasible
    b = A @ v0 + rng.uniform(0.0, 0.5, m)
    E = rng.normal(size=(k, n))
    e = E @ v0
    lower, v = sparse_qp_lower_bound(sp.csc_array(H), g, 0.7, lo, hi, sp.csr_array(A), b, sp.csr_array(E), e)
    dense = SmallQP("clarabel").solve(H, g, 0.7, lo, hi, np.vstack([A, E, -E]), np.concatenate([b, e, -e]))
    assert dense.feasible and v is not None
    assert lower <= dense.value + 1e-9
    assert lower == pytest.approx(dense.lower, abs=1e-6)


def test_sparse_qp_bound_of_an_infeasible_qp_is_infinite() -> None:
    # v_0 + v_1 = 5 cannot hold in the unit box
    H = sp.csc_array(np.eye(2))
    E = sp.csr_array(np.array([[1.0, 1.0]]))
    A = sp.csr_array((0, 2))
    lower, v = sparse_qp_lower_bound(H, np.zeros(2), 0.0, -np.ones(2), np.ones(2), A, np.zeros(0), E, np.array([5.0]))
    assert lower == math.inf and v is None


# ====================================================================== splits and the heuristic
def test_a_small_frontier_splits_a_cell_into_sixteen_that_tile_it() -> None:
    # batch 4: a round aims at 4 * 4 = 16 children, four bisections of one cell
    problem = problem_of(0)
    search = CellSearch(problem, CellOptions(batch=4))
    lo, hi = problem.lower.copy(), problem.upper.copy()
    copies = search._bounds(lo[None], hi[None], search.shifts)[0]
    heap: list = []
    # no incumbent: nothing is pruned, every child is queued
    search._split([_Cell(lo, hi, -np.inf, copies)], heap, iter(range(10**6)), None, None)
    assert len(heap) == 16
    cells = [item[2] for item in heap]
    vol = sum(float(np.prod(c.hi - c.lo)) for c in cells)
    assert vol == pytest.approx(float(np.prod(hi - lo)))
    # four bisections, one per coordinate (the widest first): every child is a quarter-width box
    for c in cells:
        np.testing.assert_allclose(c.hi - c.lo, (hi - lo) / 2.0)
        assert c.splits == 4
    rng = np.random.default_rng(0)
    for u in rng.uniform(lo.reshape(-1), hi.reshape(-1), (50, 4)):
        inside = [np.all(c.lo.reshape(-1) <= u) and np.all(u <= c.hi.reshape(-1)) for c in cells]
        assert sum(inside) >= 1


def test_a_large_frontier_bisects_once() -> None:
    problem = problem_of(0)
    search = CellSearch(problem, CellOptions(batch=2))
    lo, hi = problem.lower.copy(), problem.upper.copy()
    copies = search._bounds(lo[None], hi[None], search.shifts)[0]
    filler = _Cell(lo, hi, 1e9, copies)
    heap: list = [(1e9, -k, filler) for k in range(6)]  # 6 queued cells: 6 + 2 >= 4 * batch
    search._split([_Cell(lo, hi, -np.inf, copies)], heap, iter(range(10**6)), None, None)
    assert len(heap) == 8


def test_earlier_steps_controls_are_split_first_and_finer() -> None:
    # N = 3, n_u = 2: u_0 drives the neurons of 3 steps, u_2 of one; widths relative to the
    # root box are weighted by sqrt(3), sqrt(2), 1
    problem = problem_of(0, N=3)
    search = CellSearch(problem, CellOptions())
    np.testing.assert_allclose(search.split_weight, np.sqrt([3.0, 3.0, 2.0, 2.0, 1.0, 1.0]))
    lo, hi = problem.lower.reshape(1, -1), problem.upper.reshape(1, -1)

    def coordinate_split(cell_lo: np.ndarray, cell_hi: np.ndarray) -> int:
        kids = search._bisect(cell_lo, cell_hi, 1)
        assert kids[0].shape[0] == 2
        changed = np.flatnonzero(kids[0][0] != kids[0][1])  # the two children's lower corners
        assert changed.size == 1
        return int(changed[0])

    assert coordinate_split(lo, hi) == 0  # all equally wide: the first step's
    # step 0 halved (weighted 0.87), step 1 full (1.41): step 1
    half0 = hi.copy()
    half0[0, :2] = 0.0
    assert coordinate_split(lo, half0) == 2
    # steps 0 and 1 halved (0.87, 0.71), step 2 full (1): step 2
    half01 = half0.copy()
    half01[0, 2:4] = 0.0
    assert coordinate_split(lo, half01) == 4


def test_a_coordinate_narrower_than_min_width_is_not_split_whatever_its_weight() -> None:
    problem = problem_of(0, N=3)
    search = CellSearch(problem, CellOptions(min_width=0.3))
    lo, hi = problem.lower.reshape(1, -1).copy(), problem.upper.reshape(1, -1).copy()
    # step 0 at 0.25 of the root width (weighted 0.43 > 0.3, but itself below min_width),
    # everything else at 0.2: no coordinate may be split
    hi[0, :2] = lo[0, :2] + 0.25 * 4.0
    hi[0, 2:] = lo[0, 2:] + 0.2 * 4.0
    assert search._bisect(lo, hi, 1)[0].shape[0] == 0
    hi[0, 5] = lo[0, 5] + 0.4 * 4.0  # only u_2's second control is wide enough
    kids = search._bisect(lo, hi, 3)
    assert kids[0].shape[0] == 2  # one bisection, then nothing is wide enough
    np.testing.assert_allclose(kids[0][1, 5] - kids[0][0, 5], 0.2 * 4.0)


@pytest.mark.parametrize("seed", [0, 2])
def test_the_optimum_does_not_depend_on_the_order_of_the_splits(seed: int) -> None:
    problem = problem_of(seed, N=2, hidden=(6, 6))
    # batches of 8: a batch of 32 splits this small problem's root into 32 cells in the
    # first round, whatever the order, and the two searches may coincide
    weighted = CellSearch(problem, CellOptions(batch=8)).run()
    reversed_search = CellSearch(problem, CellOptions(batch=8))
    # the last step's controls first: other cells, the same certified optimum
    reversed_search.split_weight = reversed_search.split_weight[::-1].copy()
    other = reversed_search.run()
    assert weighted.status is SolveStatus.OPTIMAL and other.status is SolveStatus.OPTIMAL
    assert weighted.nodes != other.nodes
    assert weighted.upper == pytest.approx(other.upper, rel=1e-7, abs=1e-7)
    assert weighted.u is not None
    # the answer is a real trajectory's cost
    assert problem.cost(weighted.u.reshape(-1)) == pytest.approx(weighted.upper, rel=1e-9, abs=1e-9)


def test_the_heuristic_offers_the_cheapest_candidate_and_only_if_it_improves() -> None:
    problem = problem_of(1, bound=50.0)
    search = CellSearch(problem, CellOptions())
    rng = np.random.default_rng(1)
    us = rng.uniform(-2.0, 2.0, (20, 4))
    costs = [problem.cost(u) for u in us]
    search._try_points(us)
    assert search.best is not None
    np.testing.assert_allclose(search.best, us[int(np.argmin(costs))])
    assert search.upper == pytest.approx(min(costs), rel=1e-12)
    # a worse batch changes nothing
    search._try_points(us[np.argsort(costs)[5:]])
    assert search.upper == pytest.approx(min(costs), rel=1e-12)


def test_the_heuristic_never_offers_a_point_the_robustness_test_rejects() -> None:
    problem = problem_of(1, bound=50.0)
    search = CellSearch(problem, CellOptions())
    calls: list[np.ndarray] = []

    def certify(u: np.ndarray) -> None:  # pragma: no cover - must never be called
        raise AssertionError("the heuristic called the certifier")

    def quick(u: np.ndarray) -> bool:
        calls.append(u)
        return False

    search._certify, search._quick = certify, quick
    search._try_points(np.random.default_rng(2).uniform(-2.0, 2.0, (10, 4)))
    assert len(calls) == 1 and search.best is None and search.upper == math.inf


# ====================================================================== two-variable QPs
@pytest.mark.parametrize("seed", range(12))
def test_two_variable_qps_by_faces_match_clarabel(seed: int) -> None:
    # The face enumeration of SmallQP (two variables) against Clarabel's interior point on
    # random strictly convex QPs, with rows tightened below the certified right-hand sides
    # as the leaves pass them; infeasible ones go to the solver and must say so too.
    rng = np.random.default_rng(seed)
    L = rng.normal(size=(2, 2))
    H = L.T @ L + 0.05 * np.eye(2)
    g = rng.normal(size=2) * 3.0
    lo, hi = -rng.uniform(0.2, 2.0, 2), rng.uniform(0.2, 2.0, 2)
    A = rng.normal(size=(rng.integers(0, 7), 2))
    b_true = rng.normal(size=A.shape[0]) * 0.5 + (0.3 if seed % 4 else -2.0)
    b = b_true - 1e-10
    ref = SmallQP("clarabel")._dispatch(H, g, 0.3, lo, hi, A, b, b_true)
    direct = _solve_2d(H, g, 0.3, lo, hi, A, b, b_true)
    out = SmallQP("highs").solve(H, g, 0.3, lo, hi, A, b, b_true)
    if not ref.feasible:
        # no face is feasible: a Farkas certificate proves it, or the solver does
        assert (direct is None or not direct.feasible) and not out.feasible
        return
    assert direct is not None and direct.u is not None
    assert np.all(A @ direct.u <= b + 1e-9) and np.all(direct.u >= lo) and np.all(direct.u <= hi)
    assert direct.value == pytest.approx(ref.value, abs=1e-7)
    assert direct.lower <= direct.value + 1e-12
    assert direct.lower == pytest.approx(ref.value, abs=1e-6)
    assert out.value == direct.value


def test_farkas_certificates_in_the_plane() -> None:
    box_rows = np.vstack([np.eye(2), -np.eye(2)])
    box_rhs = np.ones(4)
    # v_0 + v_1 >= 1.5 and v_0 - v_1 >= 1.5 meet only at v_0 >= 1.5: outside the unit box
    G = np.vstack([box_rows, [[-1.0, -1.0], [-1.0, 1.0]]])
    assert _farkas_2d(G, np.concatenate([box_rhs, [-1.5, -1.5]]))
    # at -1.0 instead they meet at (1, 0), one point of the box: feasible, no certificate
    assert not _farkas_2d(G, np.concatenate([box_rhs, [-1.0, -1.0]]))
    # a thin strip 1e-6 wide inside the box is feasible too
    strip = np.vstack([box_rows, [[0.0, 1.0], [0.0, -1.0]]])
    assert not _farkas_2d(strip, np.concatenate([box_rhs, [0.3 + 1e-6, -0.3]]))
    # ... and empty when reversed
    assert _farkas_2d(strip, np.concatenate([box_rhs, [0.3 - 1e-6, -0.3]]))


@pytest.mark.parametrize("d", [1, 2, 3])
def test_a_batch_of_qps_gives_what_the_qps_give_one_at_a_time(d: int) -> None:
    # SmallQP.solve_batch (one vectorized face enumeration for d = 2) against solve() per
    # QP, on one shape: feasible and infeasible QPs, an indefinite H (the solver's path),
    # a constant row (dropped by the scalar path), and rows tightened below the certified
    # right-hand sides as the leaves pass them.
    rng = np.random.default_rng(d)
    P, m = 24, 4
    Ls = rng.normal(size=(P, d, d))
    H = Ls.transpose(0, 2, 1) @ Ls + 0.05 * np.eye(d)
    if d > 1:
        H[3] = np.diag(np.r_[1.0, np.zeros(d - 1)])  # singular: the batch leaves it to the scalar path
    g = rng.normal(size=(P, d)) * 3.0
    c = rng.normal(size=P)
    lo, hi = -rng.uniform(0.2, 2.0, d), rng.uniform(0.2, 2.0, d)
    A = rng.normal(size=(P, m, d))
    A[5, 1] = 0.0  # a constant row 0 u <= b
    b_true = rng.normal(size=(P, m)) * 0.5 + np.where(np.arange(P) % 4 == 0, -2.0, 0.3)[:, None]
    b_true[5, 1] = 0.1
    b = b_true - 1e-10
    batch = SmallQP("highs")
    out = batch.solve_batch(H, g, c, lo, hi, A, b, b_true)
    assert batch.solves == P
    single = SmallQP("highs")
    found_infeasible = found_feasible = False
    for p in range(P):
        ref = single.solve(H[p], g[p], float(c[p]), lo, hi, A[p], b[p], b_true[p])
        assert bool(out.feasible[p]) == ref.feasible and bool(out.ok[p]) == ref.ok
        found_infeasible |= not ref.feasible
        if ref.u is None:
            assert np.all(np.isnan(out.u[p]))
            continue
        found_feasible = True
        np.testing.assert_allclose(out.u[p], ref.u, rtol=1e-9, atol=1e-9)
        assert out.value[p] == pytest.approx(ref.value, rel=1e-9, abs=1e-9)
        assert out.lower[p] == pytest.approx(ref.lower, rel=1e-9, abs=1e-9)
        assert out.lower[p] <= out.value[p] + 1e-12
    assert found_feasible and found_infeasible


def test_farkas_certificates_of_a_batch_are_those_of_each_system() -> None:
    rng = np.random.default_rng(3)
    rows = rng.normal(size=(40, 6, 2))
    rhs = rng.normal(size=(40, 6))
    batch = _farkas_2d_batch(rows, rhs)
    assert batch.tolist() == [_farkas_2d(rows[p], rhs[p]) for p in range(40)]
    assert batch.any() and not batch.all()


def test_a_batch_of_cells_is_infeasible_where_each_cell_is() -> None:
    # _infeasible_batch against _infeasible per cell, with scenario copies and G rows
    problem = problem_of(4, bound=0.4, scenario_rows=True)
    problem = CellProblem(
        **{f: getattr(problem, f) for f in ("dyn", "x", "refs", "Q", "Qf", "R", "lower", "upper")},
        nominal_rows=problem.nominal_rows,
        scenario_rows=problem.scenario_rows,
        G=np.array([[1.0, 1.0, 0.0, 0.0]]),
        g=np.array([1.5]),
    )
    rng = np.random.default_rng(4)
    search = CellSearch(problem, CellOptions(), [rng.uniform(-0.3, 0.3, (2, 2))])
    c = rng.uniform(-2.0, 2.0, (40, 2, 2))
    r = rng.uniform(0.05, 0.5, (40, 2, 2))
    lo, hi = np.maximum(c - r, -2.0), np.minimum(c + r, 2.0)
    bounds = search._bounds(lo, hi, search.shifts)
    batch = search._infeasible_batch(lo, hi, bounds)
    assert batch.tolist() == [search._infeasible(lo[k], hi[k], bounds[k]) for k in range(40)]
    assert batch.any() and not batch.all()


@pytest.mark.parametrize("seed", range(3))
def test_the_root_split_at_once_reports_the_roots_unstable_neurons(seed: int) -> None:
    # the root is bounded together with its children and split without its own bounds:
    # the binaries reported are still those of the root box, and the optimum is the
    # search's (compared with a search whose leaves are tiny, max_patterns = 2)
    problem = problem_of(seed, N=1, hidden=(16, 16))
    search = CellSearch(problem, CellOptions())
    res = search.run()
    root = search._bounds(problem.lower[None], problem.upper[None], search.shifts)[0]
    assert res.root_unstable == sum(cb.unstable for cb in root) > CellOptions().max_patterns.bit_length()
    assert res.closed
    other = CellSearch(problem, CellOptions(max_patterns=2)).run()
    assert other.closed
    assert res.upper == pytest.approx(other.upper, rel=1e-7, abs=1e-9)


def test_a_root_with_few_patterns_is_solved_as_a_leaf() -> None:
    # three hidden neurons: at most 8 patterns, so the root takes the ordinary path (one
    # leaf, no split), and the leaf's optimum is below every sampled feasible cost
    problem = problem_of(0, N=1, bound=3.0, hidden=(3,))
    search = CellSearch(problem, CellOptions())
    res = search.run()
    assert res.closed and res.leaves == 1 and res.nodes == 1
    us = np.random.default_rng(0).uniform(-2.0, 2.0, (4000, 2))
    assert res.upper <= feasible_costs(problem, us, ()).min() + 1e-9


def test_a_root_outside_the_control_rows_is_infeasible_without_children() -> None:
    # G u <= g excludes the whole box: nothing is searched, the binaries are the root's
    base = problem_of(1, N=1, hidden=(16, 16))
    problem = CellProblem(
        **{f: getattr(base, f) for f in ("dyn", "x", "refs", "Q", "Qf", "R", "lower", "upper")},
        nominal_rows=base.nominal_rows,
        G=np.array([[1.0, 0.0]]),
        g=np.array([-3.0]),
    )
    search = CellSearch(problem, CellOptions())
    res = search.run()
    assert res.status is SolveStatus.INFEASIBLE and res.nodes == 0 and res.lower == math.inf
    root = search._bounds(problem.lower[None], problem.upper[None], search.shifts)[0]
    assert res.root_unstable == sum(cb.unstable for cb in root) > 0


# ====================================================================== the QP backends
def reference_qps() -> list[tuple[str, tuple[np.ndarray, ...]]]:
    """Small QPs ``(H, g, c, lo, hi, A, b)`` every backend must agree on."""
    rng = np.random.default_rng(7)
    out = []
    for d in (1, 2, 3, 6):
        L = rng.normal(size=(d, d))
        H = L.T @ L + 0.05 * np.eye(d)
        lo, hi = -np.ones(d), np.ones(d)
        A = rng.normal(size=(8, d))
        g = rng.normal(size=d) * 3.0
        out.append((f"feasible d={d}", (H, g, 0.5, lo, hi, A, np.full(8, 0.4))))
        # rows through the origin pushed past it on both sides: empty
        out.append((f"infeasible d={d}", (H, g, 0.5, lo, hi, np.vstack([A[:1], -A[:1]]), np.array([-0.1, -0.1]))))
        # the same row three times and the minimizer on it: degenerate multipliers
        a = rng.normal(size=d)
        out.append((f"degenerate d={d}", (np.eye(d), -4.0 * a, 0.0, lo, hi, np.vstack([a, a, a]), np.full(3, 0.1))))
        # rank-one H and a zero H (an LP over the box and a row)
        v = rng.normal(size=(d, 1))
        out.append((f"rank-one H d={d}", (v @ v.T, g, 0.0, lo, hi, A[:3], np.full(3, 0.2))))
        out.append((f"zero H d={d}", (np.zeros((d, d)), g, 1.0, lo, hi, A[:2], np.full(2, 0.3))))
    return out


@pytest.mark.parametrize(("name", "qp"), reference_qps(), ids=[n for n, _ in reference_qps()])
def test_daqp_agrees_with_highs_and_clarabel_on_the_reference_qps(name: str, qp: tuple[np.ndarray, ...]) -> None:
    H, g, c, lo, hi, A, b = qp
    outs = {backend: SmallQP(backend)._dispatch(H, g, c, lo, hi, A, b, b) for backend in ("daqp", "highs", "clarabel")}
    ours = outs["daqp"]
    for backend, ref in outs.items():
        assert ref.ok, backend
        assert ref.feasible == ours.feasible, backend
        if ours.feasible:
            assert ours.value == pytest.approx(ref.value, rel=1e-7, abs=1e-7), backend
    if not ours.feasible:
        assert ours.lower == math.inf and ours.u is None
        return
    assert ours.u is not None
    assert np.all(A @ ours.u <= b + 1e-9) and np.all(ours.u >= lo) and np.all(ours.u <= hi)
    # the bound is certified by weak duality: below the value, and tight at the optimum
    assert ours.lower <= ours.value + 1e-12
    assert ours.lower == pytest.approx(ours.value, rel=1e-7, abs=1e-7)


@pytest.mark.parametrize("d", [1, 2, 3])
def test_a_batch_by_daqp_gives_what_highs_gives(d: int) -> None:
    # solve_batch with the daqp backend (face enumeration only for d = 2 batches of few rows)
    # against HiGHS QP by QP, feasible and infeasible, with rows tightened below b_true
    rng = np.random.default_rng(10 + d)
    P, m = 20, 4
    Ls = rng.normal(size=(P, d, d))
    H = Ls.transpose(0, 2, 1) @ Ls + 0.05 * np.eye(d)
    g = rng.normal(size=(P, d)) * 3.0
    c = rng.normal(size=P)
    lo, hi = -np.ones(d), np.ones(d)
    A = rng.normal(size=(P, m, d))
    b_true = rng.normal(size=(P, m)) * 0.5 + np.where(np.arange(P) % 4 == 0, -2.0, 0.3)[:, None]
    b = b_true - 1e-10
    out = SmallQP("daqp").solve_batch(H, g, c, lo, hi, A, b, b_true)
    for p in range(P):
        ref = SmallQP("highs")._solve(H[p], g[p], float(c[p]), lo, hi, A[p], b[p], b_true[p], faces=False)
        assert bool(out.feasible[p]) == ref.feasible
        if ref.feasible:
            assert out.value[p] == pytest.approx(ref.value, rel=1e-7, abs=1e-7)
            assert out.lower[p] <= out.value[p] + 1e-12


def test_an_unknown_qp_backend_names_the_choices() -> None:
    with pytest.raises(
        ValidationError, match=re.escape("`qp` must be one of ['highs', 'clarabel', 'daqp']; got 'osqp'.")
    ):
        SmallQP("osqp")


# ====================================================================== Theorem 1 backwards
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_backward_substitution_is_sound_and_inside_the_forward_one(seed: int) -> None:
    # From N = 3 on the two substitutions differ; the backward one picks each one-step
    # bound by the sign of the row's own accumulated coefficient, so it is never looser.
    dyn = random_nndm(seed)
    net = net_of(dyn)
    rng = np.random.default_rng(seed)
    B, N, nu = 4, 5, 2
    x = rng.normal(size=2) * 0.3
    lo = rng.uniform(-1.5, 0.5, (B, N, nu))
    hi = lo + rng.uniform(0.0, 1.0, (B, N, nu))
    shift = rng.normal(size=(N, nu)) * 0.1
    back = cell_bounds(net, x, lo, hi, shift, backward=True)
    fwd = cell_bounds(net, x, lo, hi, shift, backward=False)
    tighter = 0.0
    for k in range(B):
        U = rng.uniform(lo[k], hi[k], (2000, N, nu))
        xs = dyn.rollout(x, U + shift)[:, 1:]
        assert np.all(xs >= back[k].slo - 1e-9) and np.all(xs <= back[k].shi + 1e-9)
        Ll, ll, Lu, lu = back[k].stacked
        flat = U.reshape(2000, -1)
        assert np.all(np.einsum("nxd,sd->snx", Ll, flat) + ll <= xs + 1e-9)
        assert np.all(np.einsum("nxd,sd->snx", Lu, flat) + lu >= xs - 1e-9)
        assert np.all(back[k].slo >= fwd[k].slo - 1e-9) and np.all(back[k].shi <= fwd[k].shi + 1e-9)
        # up to two steps they are one substitution
        np.testing.assert_allclose(back[k].slo[:2], fwd[k].slo[:2], atol=1e-12)
        tighter += float(np.sum(fwd[k].shi - fwd[k].slo) - np.sum(back[k].shi - back[k].slo))
    assert tighter > 0.0


def test_backward_and_forward_substitution_find_the_same_optimum_on_a_random_net() -> None:
    problem = problem_of(0, N=3, hidden=(4,))
    back = CellSearch(problem, CellOptions()).run()
    fwd = CellSearch(problem, CellOptions(substitution="forward")).run()
    assert back.status is SolveStatus.OPTIMAL and fwd.status is SolveStatus.OPTIMAL
    assert back.upper == pytest.approx(fwd.upper, rel=1e-7, abs=1e-7)


def _pendulum_problem(x: np.ndarray, k: int, N: int) -> CellProblem:
    import milpreach.systems as systems

    pend = systems.pendulum()
    X = pend.X
    rows = tuple(
        StateRows(np.vstack([np.eye(2), -np.eye(2)]), np.concatenate([X.upper, -X.lower]), i) for i in range(1, N + 1)
    )
    return CellProblem(
        pend.dyn,
        np.asarray(x, dtype=float),
        pend.reference(k, x, horizon=N),
        np.asarray(pend.Q),
        np.asarray(pend.Qf),
        np.asarray(pend.R),
        np.tile(pend.U.lower, (N, 1)),
        np.tile(pend.U.upper, (N, 1)),
        nominal_rows=rows,
    )


def test_backward_substitution_keeps_the_optima_of_recorded_pendulum_steps_with_fewer_cells() -> None:
    # states of the closed loop from x0 = [0.5, 0] (the Pendulum run), N = 3
    nodes = {"backward": 0, "forward": 0}
    for k, x in enumerate([[0.5, 0.0], [0.52, 0.36], [0.57, 0.71]]):
        problem = _pendulum_problem(np.array(x), k, 3)
        # (without the linearized bound, whose tangent pass does not use the substitution, and
        # in batches of 8, where the cells processed follow the bounds closest to best first)
        res = {s: CellSearch(problem, CellOptions(substitution=s, linearized=None, batch=8)).run() for s in nodes}
        assert all(r.status is SolveStatus.OPTIMAL for r in res.values())
        assert res["backward"].upper == pytest.approx(res["forward"].upper, rel=1e-7, abs=1e-9)
        for s, r in res.items():
            nodes[s] += r.nodes
    assert nodes["backward"] <= nodes["forward"]


def test_an_unknown_substitution_names_the_choices() -> None:
    with pytest.raises(ValidationError, match=re.escape("`substitution` must be 'backward' or 'forward'; got 'up'.")):
        CellOptions(substitution="up")


def _brute_force_optimum(problem: CellProblem) -> float:
    """The step optimum by enumerating every activation pattern of every neuron of every step (one QP each).

    Independent of the cell search: the pattern's affine rollout is built here, and each
    pattern's region (every pre-activation's sign) is a constraint of its QP.
    """
    dyn, N = problem.dyn, problem.horizon
    nx, nu = problem.x.size, problem.R.shape[0]
    d = N * nu
    Ws, bs = [np.asarray(w) for w in dyn.net.weights], [np.asarray(b) for b in dyn.net.biases]
    n_neurons = [w.shape[0] for w in Ws[:-1]]
    per_step = sum(n_neurons)
    qp = SmallQP("clarabel")
    best = math.inf
    for bits in range(1 << (N * per_step)):
        on = [(bits >> t) & 1 for t in range(N * per_step)]
        F, f = np.zeros((nx, d)), problem.x.copy()  # x_i = F u + f
        rows, rhs, states = [], [], []
        t = 0
        for i in range(N):
            A = np.zeros((nx + nu, d))
            A[:nx] = F
            A[nx:, i * nu : (i + 1) * nu] = np.eye(nu)
            a = np.concatenate([f, np.zeros(nu)])
            for W, b, n in zip(Ws[:-1], bs[:-1], n_neurons, strict=True):
                A, a = W @ A, W @ a + b
                mask = np.array(on[t : t + n], dtype=float)
                t += n
                sign = np.where(mask > 0, -1.0, 1.0)  # on: pre >= 0; off: pre <= 0
                rows.append(sign[:, None] * A)
                rhs.append(-sign * a)
                A, a = mask[:, None] * A, mask * a
            F, f = F + dyn.dt * (Ws[-1] @ A), f + dyn.dt * (Ws[-1] @ a + bs[-1])
            states.append((F, f))
        for r in problem.nominal_rows:
            Fi, fi = states[r.step - 1]
            rows.append(r.H @ Fi)
            rhs.append(r.h - r.H @ fi)
        H = np.kron(np.eye(N), problem.R)
        g, c = np.zeros(d), 0.0
        e0 = problem.x - problem.refs[0]
        c += float(e0 @ problem.Q @ e0)
        for i, (Fi, fi) in enumerate(states):
            W = problem.Qf if i == N - 1 else problem.Q
            e = fi - problem.refs[i + 1]
            H = H + Fi.T @ W @ Fi
            g = g + 2.0 * Fi.T @ W @ e
            c += float(e @ W @ e)
        out = qp.solve(
            H, g, c, problem.lower.reshape(-1), problem.upper.reshape(-1), np.concatenate(rows), np.concatenate(rhs)
        )
        if out.feasible and out.ok:
            best = min(best, out.value)
    return best


@pytest.mark.parametrize("seed", [0, 1, 4])
def test_the_search_optimum_is_the_brute_force_pattern_enumeration_at_n_2(seed: int) -> None:
    # x+ = x + dt W2 relu(W1 relu(W0 [x; u] + b0) + b1) + dt b2, widths 3 -> 3 -> 2 -> 2:
    # 5 neurons a step, 2^10 patterns over two steps, each a QP over its linear region
    rng = np.random.default_rng(seed)
    N = 2
    rows = tuple(box_rows(1.5, i) for i in range(1, N + 1))
    problem = CellProblem(
        seeded_nndm(seed, 2, 1, (3, 2), 2.0, DT),
        rng.uniform(-0.3, 0.3, 2),
        rng.uniform(-1.0, 1.0, (N + 1, 2)),
        np.eye(2),
        2.0 * np.eye(2),
        0.05 * np.eye(1),
        np.full((N, 1), -3.0),
        np.full((N, 1), 3.0),
        nominal_rows=rows,
    )
    want = _brute_force_optimum(problem)
    for substitution in ("backward", "forward"):
        res = CellSearch(problem, CellOptions(substitution=substitution)).run()
        assert res.status is SolveStatus.OPTIMAL
        assert res.upper == pytest.approx(want, rel=1e-6, abs=1e-7)


# ====================================================================== the linearized bound
def _linearized(
    search: CellSearch, lo: np.ndarray, hi: np.ndarray, rounds: int, slopes: np.ndarray | None = None
) -> Linearized:
    """The linearized bound of the one cell ``[lo, hi]``, from its centre's rollout."""
    copies = search._bounds(lo[None], hi[None], search.shifts)[0]
    p = search.p
    return linearized_lb(
        search.net,
        p.x,
        p.refs,
        search.cost.weights,
        search.cost.c0,
        search.cost.r_diag,
        lo[None],
        hi[None],
        nominal_pres([copies[0]]),
        p.dyn.rollout(p.x, ((lo + hi) / 2.0)[None]),
        rounds,
        0.2,
        slopes0=slopes,
    )


def _linearized_of(
    search: CellSearch, lo: np.ndarray, hi: np.ndarray, rounds: int, slopes: np.ndarray | None = None
) -> tuple[float, np.ndarray]:
    lin = _linearized(search, lo, hi, rounds, slopes)
    return float(lin.lb[0]), lin.u[0]


def _free_problem(
    rng: np.random.Generator, seed: int, hidden: tuple[int, ...], N: int, nu: int, ref: float
) -> CellProblem:
    """A random net at ``N`` with weights ``I, 2 I, 0.05 I``, controls in ``[-2, 2]`` and no state rows."""
    return CellProblem(
        seeded_nndm(seed, 2, nu, hidden, 2.0, DT),
        rng.uniform(-0.3, 0.3, 2),
        rng.uniform(-ref, ref, (N + 1, 2)),
        np.eye(2),
        2.0 * np.eye(2),
        0.05 * np.eye(nu),
        np.full((N, nu), -2.0),
        np.full((N, nu), 2.0),
    )


@pytest.mark.parametrize(
    ("seed", "hidden", "N", "diagonal"),
    [(0, (8, 8), 2, True), (1, (6,), 3, False), (2, (5, 5, 5), 3, True), (3, (10, 6), 4, False), (4, (12,), 1, False)],
)
def test_the_linearized_bound_is_below_every_sampled_cost(
    seed: int, hidden: tuple[int, ...], N: int, diagonal: bool
) -> None:
    # Soundness by sampling on random cells of random nets, without constraints (the bound
    # ignores them), with full (non-diagonal) weights where ``diagonal`` is False: R then
    # enters through its least eigenvalue. Every round's tangent gives a bound, so any
    # number of rounds is sound; the minimizing controls lie in the cell.
    rng = np.random.default_rng(seed)
    nx, nu = 2, 2
    if diagonal:
        Q, Qf, R = np.diag(rng.uniform(0.5, 2.0, nx)), np.diag(rng.uniform(0.5, 3.0, nx)), 0.05 * np.eye(nu)
    else:
        M = rng.normal(size=(nx, nx))
        S = rng.normal(size=(nu, nu))
        Q, Qf, R = M @ M.T + 0.1 * np.eye(nx), 2.0 * np.eye(nx), 0.05 * (S @ S.T) + 0.01 * np.eye(nu)
    problem = CellProblem(
        seeded_nndm(seed, nx, nu, hidden, 2.0, DT),
        rng.uniform(-0.3, 0.3, nx),
        rng.uniform(-1.2, 1.2, (N + 1, nx)),
        Q,
        Qf,
        R,
        np.full((N, nu), -2.0),
        np.full((N, nu), 2.0),
    )
    search = CellSearch(problem, CellOptions(qp="clarabel"))
    for _ in range(6):
        c = rng.uniform(-1.5, 1.5, (N, nu))
        r = rng.uniform(0.05, 1.0, (N, nu))
        lo, hi = np.maximum(c - r, -2.0), np.minimum(c + r, 2.0)
        us = rng.uniform(lo.reshape(-1), hi.reshape(-1), (3000, N * nu))
        sampled = problem.batch_cost(us)[0].min()
        previous = -math.inf
        for rounds in (0, 1, 4, 12):
            lb, u = _linearized_of(search, lo, hi, rounds)
            assert lb <= sampled + 1e-9 * (1.0 + abs(sampled))
            # the best of more rounds is never below the best of fewer
            assert lb >= previous - 1e-12
            previous = lb
            assert np.all(u >= lo.reshape(-1) - 1e-12) and np.all(u <= hi.reshape(-1) + 1e-12)
        # any first slopes in [0, 1] (a parent's) give a bound too
        slopes = rng.uniform(0.0, 1.0, (1, N * sum(hidden)))
        lb, _ = _linearized_of(search, lo, hi, 4, slopes)
        assert lb <= sampled + 1e-9 * (1.0 + abs(sampled))


@pytest.mark.parametrize(("seed", "hidden", "N"), [(0, (8, 8), 2), (2, (6, 6), 3), (5, (10,), 4)])
def test_the_linearized_bound_is_below_the_triangle_qp_and_rises_towards_it(
    seed: int, hidden: tuple[int, ...], N: int
) -> None:
    # Weak duality: for any tangent and slopes the linearized bound is at most the minimum
    # of the QP over the triangle relaxation of every neuron (on the same pre-activation
    # bounds), its best value over both; the rounds are an ascent on that dual, and 200 of
    # them close nearly all the distance from CROWN's own slopes (round 0) to it
    rng = np.random.default_rng(seed)
    problem = _free_problem(rng, seed, hidden, N, 1, 1.0)
    search = CellSearch(problem, CellOptions(qp="clarabel"))
    closed = []
    for _ in range(4):
        c = rng.uniform(-1.0, 1.0, (N, 1))
        lo, hi = np.maximum(c - 0.6, -2.0), np.minimum(c + 0.6, 2.0)
        cell = _Cell(lo, hi, -math.inf, search._bounds(lo[None], hi[None], search.shifts)[0])
        triangle = search._triangle_lb(cell)
        first, _ = _linearized_of(search, lo, hi, 0)
        many, _ = _linearized_of(search, lo, hi, 200)
        assert first <= many <= triangle + 1e-6 * (1.0 + abs(triangle))
        if triangle - first > 1e-6 * (1.0 + abs(triangle)):
            closed.append((many - first) / (triangle - first))
    assert closed and np.median(closed) >= 0.9


def test_the_linearized_bound_is_the_cost_on_a_cell_without_unstable_neurons() -> None:
    # A tiny cell: every neuron stable, CROWN exact, so the tangent at the relaxed (= true)
    # trajectory leaves only the quadratic remainder, which vanishes with the cell's width
    problem = problem_of(3, N=2)
    search = CellSearch(problem, CellOptions(qp="clarabel"))
    u0 = np.array([[0.31, -0.42], [0.17, 0.55]])
    for width in (1e-3, 1e-5):
        lo, hi = u0 - width, u0 + width
        copies = search._bounds(lo[None], hi[None], search.shifts)[0]
        assert copies[0].unstable == 0
        lb, _ = _linearized_of(search, lo, hi, 8)
        cost = problem.cost(u0.reshape(-1))
        assert cost - 50.0 * width <= lb <= cost + 1e-12


@pytest.mark.parametrize("seed", [0, 2, 5])
def test_searches_with_and_without_the_linearized_bound_find_the_same_optimum(seed: int) -> None:
    problem = problem_of(seed, N=2)
    on = CellSearch(problem, CellOptions(qp="clarabel")).run()
    off = CellSearch(problem, CellOptions(qp="clarabel", linearized=None)).run()
    assert on.status is off.status is SolveStatus.OPTIMAL
    assert on.upper == pytest.approx(off.upper, rel=1e-7, abs=1e-9)
    assert on.nodes <= off.nodes


def test_a_small_cell_is_a_leaf_with_more_patterns_than_a_large_one() -> None:
    # 5 unstable neurons (32 patterns > max_patterns = 16): split while the cell is wide, a
    # leaf once it is narrower than 1/64 of the root box in every coordinate
    search = CellSearch(problem_of(0), CellOptions(qp="clarabel"))
    root = _root_cell(search)
    cell = _Cell(root.lo, root.hi, -math.inf, root.copies)
    cell.copies = [type(cb)(cb.batch, cb.k, 5) for cb in root.copies[:1]]
    assert search._n_patterns(cell) == 32
    assert not search._is_leaf(cell)
    mid = (root.lo + root.hi) / 2.0
    width = (root.hi - root.lo) / 100.0
    small = _Cell(mid - width / 2.0, mid + width / 2.0, -math.inf, cell.copies)
    assert search._is_leaf(small)
    # past 16 x max_patterns even a small cell is split
    small.copies = [type(cb)(cb.batch, cb.k, 9) for cb in root.copies[:1]]
    small.live = None
    assert not search._is_leaf(small)


def test_the_linearized_bound_is_not_used_on_an_indefinite_cost() -> None:
    # A tangent lies below a convex cost only: a hand-built CellProblem with an indefinite
    # Q gets no linearized bound (the controllers check their weights PSD before this)
    base = problem_of(0)
    Q = np.array([[1.0, 0.0], [0.0, -0.5]])
    problem = CellProblem(
        base.dyn, base.x, base.refs, Q, base.Qf, base.R, base.lower, base.upper, nominal_rows=base.nominal_rows
    )
    assert not CellSearch(problem, CellOptions()).cost.convex
    assert CellSearch(base, CellOptions()).cost.convex


def test_batch_cost_is_cost_row_by_row() -> None:
    problem = problem_of(1, N=3)
    us = np.random.default_rng(1).uniform(-2.0, 2.0, (7, problem.n_vars))
    cost, xs = problem.batch_cost(us)
    np.testing.assert_allclose(cost, [problem.cost(u) for u in us], rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(xs[3], problem.rollout(us[3]), rtol=0.0, atol=1e-14)


def test_a_split_that_would_end_past_the_time_limit_is_not_begun(monkeypatch: pytest.MonkeyPatch) -> None:
    # a fake clock (one tick a reading) and splits of 100 ticks: the search stops before a
    # split it cannot finish in time, so it ends within a few readings of its limit, not a
    # split's length past it; its bounds still bracket the optimum (the unsplit cells are open)
    problem = problem_of(2, N=2)
    optimum = CellSearch(problem, CellOptions()).run().upper
    clock = {"t": 0.0}

    def tick() -> float:
        clock["t"] += 1.0
        return clock["t"]

    split = CellSearch._split

    def slow_split(self: CellSearch, *args: object) -> None:
        clock["t"] += 100.0
        split(self, *args)  # type: ignore[arg-type]

    monkeypatch.setattr(cells_module.time, "perf_counter", tick)
    monkeypatch.setattr(CellSearch, "_split", slow_split)
    # (without the rule, the limits of 250 and 450 ticks end 56 and 24 ticks past them)
    for limit in (150.0, 250.0, 350.0, 450.0):
        clock["t"] = 0.0
        res = CellSearch(problem, CellOptions(time_limit=limit)).run()
        assert res.status is SolveStatus.TIME_LIMIT and "time limit" in res.message
        assert res.time <= limit + 5.0
        assert res.lower <= optimum + 1e-9 <= res.upper + 2e-9


def test_the_crown_qp_without_the_scenario_states_has_the_same_minimum(monkeypatch: pytest.MonkeyPatch) -> None:
    # scenario copies with box rows lose their state variables (two rows on the controls
    # per bounded coordinate): the same bound as the QP that keeps them, and the same
    # verdict on the cells it proves infeasible
    rng = np.random.default_rng(0)
    pairs = []
    for seed in range(4):
        problem = problem_of(seed, N=2, bound=0.8, scenario_rows=True)
        search = CellSearch(problem, CellOptions(qp="clarabel"), [rng.uniform(-0.3, 0.3, (2, 2)) for _ in range(3)])
        for _ in range(10):
            c, r = rng.uniform(-2, 2, (2, 2)), rng.uniform(0.05, 1.0, (2, 2))
            lo, hi = np.clip(c - r, -2, 2), np.clip(c + r, -2, 2)
            cell = _Cell(lo, hi, -np.inf, search._bounds(lo[None], hi[None], search.shifts)[0])
            keep, live = search._live_copies(cell)
            if len(keep) > 1:
                pairs.append((search, cell, [cell.copies[k] for k in keep], live))
    assert len(pairs) >= 10
    # (a copy whose state box lies past a row keeps its states: the cell is infeasible)
    n_projected = sum(s.qps._coordinate_limits(copies[1], live[1]) is not None for s, _, copies, live in pairs)
    assert n_projected >= 10
    projected = [s.qps.crown_qp_lb(cell.lo, cell.hi, copies, live) for s, cell, copies, live in pairs]
    monkeypatch.setattr(CellQPs, "_coordinate_limits", lambda self, cb, live: None)
    full = [s.qps.crown_qp_lb(cell.lo, cell.hi, copies, live) for s, cell, copies, live in pairs]
    assert any(math.isinf(v) for v in full) and not all(math.isinf(v) for v in full)
    for a, b in zip(projected, full, strict=True):
        assert (math.isinf(a) and math.isinf(b)) or a == pytest.approx(b, rel=1e-7, abs=1e-7)


@pytest.mark.parametrize("min_width", [1e-9, 0.01, 0.05, 0.3])
def test_the_batched_bisection_is_each_cell_bisected_alone(min_width: float) -> None:
    # reference: one cell at a time, each level along the then widest weighted coordinate,
    # the new halves after the old ones; cells that stop early (min_width) mixed in
    search = CellSearch(problem_of(0, N=3), CellOptions(min_width=min_width))

    def alone(lo: np.ndarray, hi: np.ndarray, levels: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        los, his, of = [np.zeros((0, lo.shape[1]))], [np.zeros((0, lo.shape[1]))], []
        for k in range(lo.shape[0]):
            a, b = lo[k : k + 1], hi[k : k + 1]
            if ((b - a)[0] / search.root_width).max() <= min_width:
                continue
            for _ in range(levels):
                width = (b[0] - a[0]) / search.root_width
                if width.max() <= min_width:
                    break
                j = int(np.argmax(np.where(width > min_width, width * search.split_weight, -1.0)))
                mid = (a[:, j] + b[:, j]) / 2.0
                a, b = np.concatenate([a, a]), np.concatenate([b, b])
                b[: mid.size, j] = mid
                a[mid.size :, j] = mid
            los.append(a)
            his.append(b)
            of += [k] * a.shape[0]
        return np.concatenate(los), np.concatenate(his), np.array(of, dtype=int)

    rng = np.random.default_rng(0)
    for _ in range(20):
        P = int(rng.integers(1, 9))
        lo = rng.uniform(-2.0, 0.0, (P, 6))
        hi = lo + rng.uniform(0.0, 1.0, (P, 6)) * rng.choice([0.01, 1.0, 4.0], (P, 6))
        for levels in (1, 2, 3, 5):
            for got, want in zip(search._bisect(lo, hi, levels), alone(lo, hi, levels), strict=True):
                np.testing.assert_array_equal(got, want)


# ====================================================================== bounds inherited by children
@pytest.mark.parametrize(("seed", "hidden", "N"), [(0, (8, 8), 2), (3, (10, 6), 3), (4, (12,), 1)])
def test_a_cells_linearized_bound_as_a_function_of_u_bounds_its_sub_cells(
    seed: int, hidden: tuple[int, ...], N: int
) -> None:
    # The best round's bound beta + sum (r u - a) u holds at every u of the cell (one
    # relaxation of the whole cell), so its minimum over any sub-box is below every cost
    # sampled there, and over the cell itself it is the cell's bound.
    rng = np.random.default_rng(seed)
    problem = _free_problem(rng, seed, hidden, N, 2, 1.2)
    search = CellSearch(problem, CellOptions(qp="clarabel"))
    d = search.d
    for _ in range(4):
        c = rng.uniform(-1.5, 1.5, (N, 2))
        lo, hi = np.maximum(c - 0.8, -2.0), np.minimum(c + 0.8, 2.0)
        lin = _linearized(search, lo, hi, 6)
        r = np.broadcast_to(search.cost.r_diag, (1, d))
        whole = separable_min(lin.coef, lin.base, r, lo.reshape(1, -1), hi.reshape(1, -1))
        assert whole[0] == pytest.approx(lin.lb[0], rel=1e-12, abs=1e-12)
        for _ in range(5):
            a, b = rng.uniform(lo.reshape(-1), hi.reshape(-1), (2, d))
            sub_lo, sub_hi = np.minimum(a, b), np.maximum(a, b)
            bound = separable_min(lin.coef, lin.base, r, sub_lo[None], sub_hi[None])[0]
            us = rng.uniform(sub_lo, sub_hi, (2000, d))
            sampled = problem.batch_cost(us)[0].min()
            assert bound <= sampled + 1e-9 * (1.0 + abs(sampled))
            # a sub-box's minimum is never below the whole cell's
            assert bound >= whole[0] - 1e-12


def test_children_pruned_by_their_parents_bound_leave_the_optimum_unchanged(monkeypatch: pytest.MonkeyPatch) -> None:
    # The inherited bound only drops children whose own bounds would be at least as high:
    # the search without it (the children bounded by CROWN first) finds the same optimum.
    problem = problem_of(7, N=3, bound=1.0)
    with_it = CellSearch(problem, CellOptions(qp="clarabel")).run()
    assert with_it.info.get("inherited_prunes", 0) > 0
    monkeypatch.setattr(cells_module, "separable_min", lambda coef, base, r, lo, hi: np.full(lo.shape[0], -np.inf))
    without = CellSearch(problem, CellOptions(qp="clarabel")).run()
    assert with_it.closed and without.closed
    assert with_it.upper == pytest.approx(without.upper, abs=1e-7)


def test_a_batch_mostly_pruned_keeps_only_its_kept_cells_arrays() -> None:
    # a cut that prunes most of 64 random cells: the kept cells' copies sit on batches of
    # their own rows, with the same bounds as the full batch's
    problem = problem_of(3, N=3, bound=0.8, scenario_rows=True)
    search = CellSearch(problem, CellOptions(qp="clarabel"), [np.full((3, 2), 0.1)])
    rng = np.random.default_rng(0)
    lo = rng.uniform(-2.0, 1.0, (64, 3, 2))
    hi = lo + rng.uniform(0.05, 1.0, (64, 3, 2))
    full = search._bounds(lo, hi, search.shifts)
    lbs = np.full(64, -np.inf)
    everything = search.bound_batch(lo, hi, lbs, np.inf, full)
    cut = float(np.quantile(everything.lb, 0.3))
    res = search.bound_batch(lo, hi, lbs, cut, full)
    assert 0 < len(res.kept) < cells_module._COMPACT_BELOW * 64
    for j, k in enumerate(res.kept):
        for new, old in zip(res.bounds[j], full[k], strict=True):
            # (one batch holds every copy of the cells bounded together)
            assert new.batch is not old.batch and new.batch.slo.shape[0] == len(res.kept) * len(search.shifts)
            assert new.unstable == old.unstable
            assert np.array_equal(new.slo, old.slo) and np.array_equal(new.shi, old.shi)
            for a, b in zip(new.stacked, old.stacked, strict=True):
                assert np.array_equal(a, b)
            for step_new, step_old in zip(new.pre, old.pre, strict=True):
                for (l1, h1), (l2, h2) in zip(step_new, step_old, strict=True):
                    assert np.array_equal(l1, l2) and np.array_equal(h1, h2)
    # nothing pruned: the cells keep the batch they were bounded in
    assert all(c.batch is f.batch for j, k in enumerate(everything.kept) for c, f in zip(everything.bounds[j], full[k]))


# ====================================================================== parallel bounds
class _FailingExecutor(Executor):
    """An executor whose tasks fail (``where="submit"``: it refuses them; ``"result"``: they raise)."""

    def __init__(self, where: str) -> None:
        self.where = where

    def submit(self, fn, /, *args, **kwargs):  # type: ignore[no-untyped-def]
        if self.where == "submit":
            raise RuntimeError("the pool is broken")
        fut: Future[object] = Future()
        fut.set_exception(RuntimeError("the worker died"))
        return fut


def _summary(res: CellResult) -> tuple[object, ...]:
    return res.status, res.nodes, res.leaves, res.upper, res.lower


@pytest.mark.parametrize("kind", ["thread", "process"])
def test_cells_bounded_on_an_executor_give_the_search_without_it(kind: str) -> None:
    # The chunks' results are merged in order and bounded from the same problem and
    # scenarios (rebuilt from a pickle in the workers): the same cells, the same answer.
    problem = problem_of(3, N=3, bound=0.8, scenario_rows=True)
    scenarios = [np.full((3, 2), 0.1), np.full((3, 2), -0.1)]
    serial = CellSearch(problem, CellOptions(qp="clarabel", batch=32, node_limit=400), scenarios).run()
    if kind == "thread":
        executor: Executor = ThreadPoolExecutor(2)
    else:
        executor = ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("fork"))
    with executor:
        options = CellOptions(qp="clarabel", batch=32, node_limit=400, executor=executor, workers=2)
        search = CellSearch(problem, options, scenarios)
        parallel = search.run()
    assert _summary(parallel) == _summary(serial)
    assert np.array_equal(parallel.u, serial.u)
    assert "parallel_failures" not in parallel.info
    assert parallel.info["parallel_batches"] > 0


@pytest.mark.parametrize("where", ["submit", "result"])
def test_a_failing_executor_is_reported_and_its_chunks_bounded_here(where: str) -> None:
    problem = problem_of(3, N=3, bound=0.8)
    options = CellOptions(qp="clarabel", batch=32, node_limit=300)
    serial = CellSearch(problem, options).run()
    parallel = CellSearch(problem, dataclasses.replace(options, executor=_FailingExecutor(where))).run()
    assert _summary(parallel) == _summary(serial)
    assert parallel.info["parallel_failures"] > 0


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [({"executor": 4}, "`executor` must be a concurrent.futures.Executor"), ({"workers": 0}, "`workers` must be")],
)
def test_bad_parallel_options_are_refused(kwargs: dict[str, object], message: str) -> None:
    with pytest.raises(ValidationError, match=re.escape(message)):
        CellOptions(**kwargs)  # type: ignore[arg-type]


# ====================================================================== activation patterns
@pytest.mark.parametrize(("seed", "hidden", "N", "nu"), [(0, (8, 8), 2, 2), (1, (6, 6, 6), 3, 1), (2, (10,), 4, 1)])
def test_each_pattern_is_the_rollout_on_its_region_and_the_regions_cover_the_cell(
    seed: int, hidden: tuple[int, ...], N: int, nu: int
) -> None:
    # At a sampled control of a small cell exactly one pattern's sign rows hold (up to
    # ties on a kink), and its affine map gives the NNDM rollout of the shifted controls.
    rng = np.random.default_rng(seed)
    dyn = seeded_nndm(seed, 2, nu, hidden, 2.0, DT)
    net = net_of(dyn)
    checked = 0
    for _ in range(30):
        c = rng.uniform(-1.0, 1.0, (N, nu))
        r = rng.uniform(0.005, 0.08, (N, nu))
        lo, hi = c - r, c + r
        x = rng.uniform(-0.3, 0.3, 2)
        shift = rng.uniform(-0.1, 0.1, (N, nu))
        cb = cell_bounds(net, x, lo[None], hi[None], shift)[0]
        if not 1 <= cb.unstable <= 8:
            continue
        pats = patterns_of(net, x, shift, cb)
        assert pats.M.shape == (1 << cb.unstable, N + 1, 2, N * nu)
        us = rng.uniform(lo.reshape(-1), hi.reshape(-1), (50, N * nu))
        xs = dyn.rollout(x, us.reshape(-1, N, nu) + shift)
        for u, want in zip(us, xs, strict=True):
            holds = np.all(pats.SA @ u <= pats.Sb + 1e-9, axis=1)
            assert holds.sum() >= 1
            p = int(np.flatnonzero(holds)[0])
            assert np.allclose(pats.M[p] @ u + pats.m[p], want, atol=1e-9)
        checked += 1
    assert checked >= 5
