"""Solvers: statuses, results, the HiGHS wrapper, MIQP by outer approximation, and a bank of
reference problems with known answers run on every backend."""

from __future__ import annotations

import itertools
import math
import re
import sys
from dataclasses import FrozenInstanceError, dataclass, replace

import highspy
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from milpreach.analysis.verify import check_miqp
from milpreach.core.errors import InfeasibleError, MissingDependencyError, SolverError, ValidationError
from milpreach.milp.model import MILPModel
from milpreach.milp.status import from_cvxpy, from_highs, from_scip, from_scipy
from milpreach.solvers import HighsSolver, SolveStatus, solve_milp, solve_miqp, solve_miqp_oa, solve_qp
from milpreach.solvers._optional import has_pyscipopt
from milpreach.solvers.backends import BACKENDS, solve, solve_cvxpy, solve_scip, solve_scipy
from milpreach.solvers.quadratic import factor_quadratic

INF = math.inf
HAS_SCIP = has_pyscipopt()
needs_scip = pytest.mark.skipif(not HAS_SCIP, reason="pyscipopt (extra `scip`) is not installed")


def no_rows(n: int) -> dict[str, object]:
    return {"A": np.zeros((0, n)), "row_lower": [], "row_upper": []}


# ---------------------------------------------------------------------- the reference bank
@dataclass(frozen=True)
class Reference:
    """A small problem whose optimum is known by hand (worked out in ``note``)."""

    name: str
    model: MILPModel
    optimum: float | None  # None: infeasible
    note: str


def _bank() -> list[Reference]:
    out = []
    # max x + y  s.t. x + 2y <= 4, 3x + y <= 6, x, y >= 0: vertex (1.6, 1.2), value 2.8.
    lp = MILPModel([-1, -1], [[1, 2], [3, 1]], [-INF, -INF], [4, 6], [0, 0], [10, 10])
    out.append(Reference("lp", lp, -2.8, "vertex (1.6, 1.2) of x + 2y = 4, 3x + y = 6"))
    # the same with x, y integer: (2, 0), (1, 1), (0, 2) all give 2.
    out.append(
        Reference(
            "milp",
            MILPModel(lp.c, lp.A, lp.row_lower, lp.row_upper, [0, 0], [10, 10], [1, 1]),
            -2.0,
            "integer points of the LP's polygon: best x + y is 2",
        )
    )
    # knapsack: max 10a + 13b + 7c + 8d, 4a + 6b + 3c + 5d <= 10, binary: {a, b} (weight 10) gives 23.
    out.append(
        Reference(
            "knapsack",
            MILPModel([-10, -13, -7, -8], [[4, 6, 3, 5]], [-INF], [10], [0] * 4, [1] * 4, [1] * 4),
            -23.0,
            "subsets of weight <= 10: {a,b} 23, {b,c} 20, {a,d} 18, {a,c} 17",
        )
    )
    # min x + y, 2x + 3y = 12, x, y integer >= 0: (6,0) 6, (3,2) 5, (0,4) 4.
    out.append(
        Reference(
            "equality",
            MILPModel([1, 1], [[2, 3]], [12], [12], [0, 0], [20, 20], [1, 1]),
            4.0,
            "integer solutions of 2x + 3y = 12",
        )
    )
    # x + y >= 3 with x, y binary: infeasible.
    out.append(
        Reference(
            "infeasible",
            MILPModel([1, 1], [[1, 1]], [3], [INF], [0, 0], [1, 1], [1, 1]),
            None,
            "x + y <= 2 < 3",
        )
    )
    # min (x-1)^2 + (y-2)^2, x + y <= 2: projection (0.5, 1.5), value 0.5.
    out.append(
        Reference(
            "qp",
            MILPModel([-2, -4], [[1, 1]], [-INF], [2], [-5, -5], [5, 5], P=np.eye(2), offset=5.0),
            0.5,
            "projection of (1, 2) on x + y <= 2",
        )
    )
    # min (x-1.3)^2 + (y-0.6)^2, x, y integer in [0, 3]: (1, 1), value 0.09 + 0.16.
    out.append(
        Reference(
            "miqp",
            MILPModel(
                [-2.6, -1.2],
                **no_rows(2),
                col_lower=[0, 0],
                col_upper=[3, 3],
                integrality=[1, 1],
                P=np.eye(2),
                offset=1.3**2 + 0.6**2,
            ),
            0.25,
            "nearest integer point to (1.3, 0.6)",
        )
    )
    # min (x - y)^2 + (x - 2.4)^2, x integer in [0, 5], y in [0, 1]: x = 2, y = 1 gives 1 + 0.16.
    # (x = 1: 0 + 1.96; x = 3: 4 + 0.36.)  P = [[2, -1], [-1, 1]], c = (-4.8, 0), offset 5.76.
    out.append(
        Reference(
            "miqp-coupled",
            MILPModel(
                [-4.8, 0.0],
                **no_rows(2),
                col_lower=[0, 0],
                col_upper=[5, 1],
                integrality=[1, 0],
                P=[[2, -1], [-1, 1]],
                offset=5.76,
            ),
            1.16,
            "x = 2, y = 1",
        )
    )
    return out


BANK = _bank()


def _can_take(backend: str, model: MILPModel) -> bool:
    if backend == "scipy":
        return not model.is_quadratic
    if backend == "scip":
        return HAS_SCIP
    if backend == "cvxpy":
        return not (model.is_quadratic and model.is_mip) or HAS_SCIP  # cvxpy's MIQP goes through SCIP
    return True


@pytest.mark.parametrize("backend", sorted(BACKENDS))
@pytest.mark.parametrize("ref", BANK, ids=[r.name for r in BANK])
def test_reference_bank(ref: Reference, backend: str) -> None:
    if not _can_take(backend, ref.model):
        pytest.skip(f"{backend} cannot take {ref.name}")
    res = solve(ref.model, backend)
    if ref.optimum is None:
        assert res.status is SolveStatus.INFEASIBLE
        assert res.x is None and res.objective is None
        return
    assert res.status is SolveStatus.OPTIMAL, (res, ref.note)
    assert res.objective == pytest.approx(ref.optimum, abs=1e-5), ref.note
    assert res.dual_bound <= res.objective + 1e-9
    assert ref.model.is_feasible(res.x, tol=1e-6)
    assert ref.model.objective_value(res.x) == pytest.approx(res.objective, abs=1e-9)
    assert res.basis == "incumbent"


def test_backend_name_is_checked() -> None:
    with pytest.raises(
        ValidationError, match=re.escape("`backend` must be one of ['cvxpy', 'highs', 'scip', 'scipy']; got 'gurobi'.")
    ):
        solve(BANK[0].model, "gurobi")


# ---------------------------------------------------------------------- statuses
def test_every_highs_status_is_mapped_one_by_one() -> None:
    expected = {
        "kOptimal": "optimal",
        "kInfeasible": "infeasible",
        "kUnbounded": "unbounded",
        "kUnboundedOrInfeasible": "infeasible_or_unbounded",
        "kTimeLimit": "time_limit",
        "kIterationLimit": "iteration_limit",
        "kSolutionLimit": "solution_limit",
        "kObjectiveBound": "objective_bound",
        "kObjectiveTarget": "objective_target",
        "kInterrupt": "interrupted",
        "kHighsInterrupt": "interrupted",
        "kMemoryLimit": "memory_limit",
        "kNotset": "not_solved",
        "kLoadError": "error",
        "kModelError": "error",
        "kPresolveError": "error",
        "kSolveError": "error",
        "kPostsolveError": "error",
        "kModelEmpty": "optimal",
        "kUnknown": "unknown",
    }
    for name, member in highspy.HighsModelStatus.__members__.items():
        assert from_highs(member) == expected[name], name  # a new HiGHS status fails here until mapped
    assert from_highs("kSolutionLimit", node_limit_set=True) is SolveStatus.NODE_LIMIT
    assert from_highs("kSomethingNew") is SolveStatus.UNKNOWN


def test_status_is_a_str_enum() -> None:
    assert SolveStatus.TIME_LIMIT == "time_limit"
    assert str(SolveStatus.OPTIMAL) == "optimal"
    assert SolveStatus.TIME_LIMIT.is_limit and not SolveStatus.OPTIMAL.is_limit
    assert SolveStatus.GAP_REACHED is SolveStatus.GAP_LIMIT


def test_scipy_scip_cvxpy_status_maps() -> None:
    assert from_scipy(0) is SolveStatus.OPTIMAL
    assert from_scipy(2) is SolveStatus.INFEASIBLE
    assert from_scipy(3) is SolveStatus.UNBOUNDED
    assert from_scipy(1, "Time limit reached. (HiGHS Status 13: Time limit reached)") is SolveStatus.TIME_LIMIT
    msg16 = "The HiGHS status code was not recognized. (HiGHS Status 16: Solution limit reached)"
    assert from_scipy(4, msg16, node_limit_set=True) is SolveStatus.NODE_LIMIT
    assert from_scipy(4, msg16) is SolveStatus.SOLUTION_LIMIT
    assert from_scipy(1, "Iteration limit reached.") is SolveStatus.ITERATION_LIMIT
    assert from_scipy(4, "something else") is SolveStatus.UNKNOWN
    assert from_scip("optimal") is SolveStatus.OPTIMAL
    assert from_scip("timelimit") is SolveStatus.TIME_LIMIT
    assert from_scip("nodelimit") is SolveStatus.NODE_LIMIT
    assert from_scip("gaplimit") is SolveStatus.GAP_LIMIT
    assert from_scip("inforunbd") is SolveStatus.INFEASIBLE_OR_UNBOUNDED
    assert from_scip("brand-new") is SolveStatus.UNKNOWN
    assert from_cvxpy("optimal") is SolveStatus.OPTIMAL
    assert from_cvxpy("optimal_inaccurate") is SolveStatus.UNKNOWN  # not a proof
    assert from_cvxpy("infeasible") is SolveStatus.INFEASIBLE


def market_split(m: int = 4, n: int = 30, seed: int = 0) -> MILPModel:
    """Cornuéjols-Dawande market split with slacks: min sum |slack|; notoriously hard for B&B.

    The objective is a sum of nonnegative slacks, so every dual bound must be <= any
    feasible objective and the optimum is >= 0.
    """
    rng = np.random.default_rng(seed)
    a = rng.integers(0, 100, size=(m, n)).astype(float)
    b = np.floor(a.sum(axis=1) / 2)
    A = np.hstack([a, np.eye(m), -np.eye(m)])
    c = np.concatenate([np.zeros(n), np.ones(2 * m)])
    hi = np.concatenate([np.ones(n), np.full(2 * m, INF)])
    return MILPModel(c, A, b, b, np.zeros(n + 2 * m), hi, np.concatenate([np.ones(n), np.zeros(2 * m)]))


@pytest.mark.parametrize("backend", ["highs", "scipy", "scip"])
def test_time_limit_keeps_the_dual_bound_and_says_so(backend: str) -> None:
    if backend == "scip" and not HAS_SCIP:
        pytest.skip("pyscipopt not installed")
    res = solve(market_split(), backend, time_limit=0.05)
    assert res.status is SolveStatus.TIME_LIMIT
    assert res.basis == "dual_bound" and not res.closed
    assert res.dual_bound <= 1e-9 or res.objective is None or res.dual_bound <= res.objective + 1e-9
    if math.isfinite(res.dual_bound):
        assert res.value == res.dual_bound  # the answer rests on the (sound) dual bound
    else:
        with pytest.raises(SolverError, match=re.escape("proved no finite bound; raise the time or node limit.")):
            _ = res.value
    with pytest.raises(SolverError, match=re.escape("expected an optimal solution.")):
        res.require_optimal()


@pytest.mark.parametrize("backend", ["highs", "scipy", "scip"])
def test_node_limit(backend: str) -> None:
    if backend == "scip" and not HAS_SCIP:
        pytest.skip("pyscipopt not installed")
    res = solve(market_split(seed=1), backend, node_limit=1)
    assert res.status is SolveStatus.NODE_LIMIT
    assert res.basis == "dual_bound"
    if res.objective is not None:
        assert res.dual_bound <= res.objective + 1e-9


def test_infeasible_result_is_never_a_number() -> None:
    res = solve_milp(BANK[4].model)
    assert res.status is SolveStatus.INFEASIBLE
    assert res.dual_bound == INF  # the optimum of an infeasible minimization
    with pytest.raises(InfeasibleError, match=re.escape("the problem is infeasible (highs")):
        _ = res.value
    with pytest.raises(InfeasibleError):
        res.require_optimal()


def test_unbounded() -> None:
    lp = MILPModel([-1.0, 0.0], [[1.0, 1.0]], [0.0], [INF], [0.0, 0.0], [INF, 1.0])
    res = solve_milp(lp)
    assert res.status in (SolveStatus.UNBOUNDED, SolveStatus.INFEASIBLE_OR_UNBOUNDED)
    assert res.objective is None and res.dual_bound == -INF
    with pytest.raises(SolverError):
        _ = res.value


def test_result_is_frozen_and_read_only() -> None:
    res = solve_milp(BANK[1].model)
    with pytest.raises(FrozenInstanceError):
        res.status = SolveStatus.UNKNOWN  # type: ignore[misc]
    assert res.x is not None
    with pytest.raises(ValueError):
        res.x[0] = 5.0
    assert "status=optimal" in repr(res)


# ---------------------------------------------------------------------- the HiGHS wrapper
def test_built_once_and_resolved_with_new_objectives_and_bounds() -> None:
    knap = BANK[2].model
    solver = HighsSolver(knap)
    h = solver.highs
    first = solver.solve()
    assert first.objective == pytest.approx(-23.0)
    # a new objective on the same HiGHS instance, then the same as a fresh solve
    c2 = np.array([-1.0, -1.0, -1.0, -1.0])
    again = solver.solve(c2)
    assert again.objective == pytest.approx(solve_milp(knap, objective=c2).objective)
    assert again.objective == pytest.approx(-2.0)  # at most two items fit
    # maximize, then fix an item out via its column bounds
    up = solver.solve(np.array([10.0, 13.0, 7.0, 8.0]), sense="max")
    assert up.sense == "max" and up.objective == pytest.approx(23.0) and up.dual_bound >= 23.0 - 1e-9
    solver.set_col_bounds([1], 0.0, 0.0)
    assert solver.solve().objective == pytest.approx(18.0)  # {a, d}
    solver.reset_col_bounds()
    assert solver.solve().objective == pytest.approx(23.0)
    # the relaxation, for this solve only: the LP value is at least the MILP's
    lp = solver.solve(relax=True)
    assert lp.objective >= 23.0 - 1e-9 and lp.nodes == 0
    assert solver.is_mip and solver.solve().objective == pytest.approx(23.0)  # integrality restored
    assert solver.highs is h and solver.n_rows == knap.n_rows  # nothing was rebuilt


def test_warm_start_is_accepted() -> None:
    knap = BANK[2].model
    res = solve_milp(knap, warm_start=[1.0, 1.0, 0.0, 0.0])
    assert res.objective == pytest.approx(-23.0)
    with pytest.raises(ValueError, match=re.escape("`warm_start` has shape (2,); expected (4,).")):
        solve_milp(knap, warm_start=[1.0, 1.0])


def test_unknown_highs_option_is_an_error() -> None:
    with pytest.raises(ValidationError, match=re.escape("`options` holds 'tme_limit', which is not a HiGHS option")):
        HighsSolver(BANK[0].model, {"tme_limit": 1.0})
    with pytest.raises(ValidationError, match=re.escape("HiGHS option 'presolve' does not accept the value 3.5.")):
        HighsSolver(BANK[0].model, {"presolve": 3.5})
    with pytest.raises(TypeError):
        solve_milp(BANK[0].model, tme_limit=1.0)  # type: ignore[call-arg]


def test_solve_options_are_validated() -> None:
    with pytest.raises(ValidationError, match=re.escape("`time_limit` must be a finite number > 0; got -1.")):
        solve_milp(BANK[0].model, time_limit=-1)
    with pytest.raises(ValidationError, match=re.escape("`node_limit` must be an integer >= 1; got 0.")):
        solve_milp(BANK[0].model, node_limit=0)
    with pytest.raises(ValidationError, match=re.escape('`sense` must be "min" or "max"; got \'up\'.')):
        solve_milp(BANK[0].model, objective=[1.0, 1.0], sense="up")  # type: ignore[arg-type]


def test_highs_never_gets_a_hessian_with_integer_columns(monkeypatch: pytest.MonkeyPatch) -> None:
    miqp = BANK[6].model
    with pytest.raises(SolverError, match=re.escape("HiGHS cannot solve a mixed-integer QP")):
        HighsSolver(miqp)
    integer_columns_at_hessian: list[int] = []
    real = highspy.Highs.passHessian

    def spy(self: highspy.Highs, *args: object) -> object:
        integer_columns_at_hessian.append(sum(int(v) != 0 for v in self.getLp().integrality_))
        return real(self, *args)

    # the spy's measure sees integer columns where there are some
    assert sum(int(v) != 0 for v in HighsSolver(BANK[1].model).highs.getLp().integrality_) == 2
    monkeypatch.setattr(highspy.Highs, "passHessian", spy)
    res = solve_miqp_oa(miqp)
    assert res.status is SolveStatus.OPTIMAL
    # OA passes a Hessian only to its continuous QP subproblem, never with an integer column
    assert integer_columns_at_hessian == [0]
    solver = HighsSolver(BANK[5].model)  # a continuous QP may carry a Hessian ...
    assert integer_columns_at_hessian == [0, 0]
    msg = "refusing to make columns integer: this HiGHS model has a Hessian"
    with pytest.raises(SolverError, match=re.escape(msg)):
        solver.set_integrality([0], True)  # ... but then no column may become integer


def test_solve_milp_refuses_a_quadratic_and_scipy_too() -> None:
    with pytest.raises(ValidationError, match=re.escape("solve_milp takes a linear objective")):
        solve_milp(BANK[5].model)
    with pytest.raises(ValidationError, match=re.escape("scipy.optimize.milp takes linear objectives only")):
        solve_scipy(BANK[5].model)


# ---------------------------------------------------------------------- the model
def test_model_validation_messages() -> None:
    with pytest.raises(ValueError, match=re.escape("`A` has shape (1, 3); expected ('*', 2).")):
        MILPModel([1, 1], [[1, 2, 3]], [0], [1], [0, 0], [1, 1])
    with pytest.raises(
        ValidationError,
        match=re.escape("`col_lower` must be <= `col_upper`; at index 1 col_lower = 2.0 > col_upper = 1.0."),
    ):
        MILPModel([1, 1], np.zeros((0, 2)), [], [], [0, 2], [1, 1])
    with pytest.raises(ValidationError, match=re.escape("`row_lower` must not hold NaN; `row_lower[0]` is nan.")):
        MILPModel([1, 1], [[1, 1]], [np.nan], [1], [0, 0], [1, 1])
    with pytest.raises(ValidationError, match=re.escape("`integrality` entries must be 0 or 1; got [0, 2].")):
        MILPModel([1, 1], [[1, 1]], [0], [1], [0, 0], [1, 1], [0, 2])
    with pytest.raises(ValueError, match=re.escape("`P` has shape (3, 3); expected (2, 2).")):
        MILPModel([1, 1], [[1, 1]], [0], [1], [0, 0], [1, 1], P=np.eye(3))
    with pytest.raises(ValidationError, match=re.escape("`c` must be finite; `c[1]` is not.")):
        MILPModel([1, np.inf], [[1, 1]], [0], [1], [0, 0], [1, 1])


def test_model_relax_and_variants() -> None:
    m = BANK[1].model
    assert m.is_mip and not m.relax().is_mip
    assert solve_milp(m.relax()).objective == pytest.approx(-2.8)
    assert solve_milp(m.with_col_bounds(col_upper=[1, 10])).objective == pytest.approx(-2.0)
    cut = m.with_rows([[1, 1]], [-INF], [1.0])
    assert cut.n_rows == 3 and solve_milp(cut).objective == pytest.approx(-1.0)
    assert m.violation([2.0, 0.0]) == {"rows": 0.0, "bounds": 0.0, "integrality": 0.0}
    assert m.violation([2.5, 0.0])["integrality"] == pytest.approx(0.5)
    assert "MILP" in repr(m) and "MIQP" in repr(BANK[6].model)


# ---------------------------------------------------------------------- MIQP by outer approximation
def test_non_psd_hessian_is_refused() -> None:
    bad = MILPModel(
        [0, 0], **no_rows(2), col_lower=[0, 0], col_upper=[1, 1], integrality=[1, 0], P=[[1.0, 0.0], [0.0, -0.5]]
    )
    msg = (
        "`P` must be positive semidefinite; its block on columns [1] has the eigenvalue -0.5. "
        "The outer approximation (and HiGHS) needs a convex quadratic objective."
    )
    with pytest.raises(ValidationError, match=re.escape(msg)):
        solve_miqp_oa(bad)
    with pytest.raises(ValidationError, match=re.escape("`P` must be positive semidefinite")):
        solve_qp(bad.relax())


def test_factorization_is_blockwise() -> None:
    P = np.zeros((5, 5))
    P[:2, :2] = [[2.0, 1.0], [1.0, 2.0]]
    P[3, 3] = 4.0
    f = factor_quadratic(P)
    assert [b.tolist() for b in f.blocks] == [[0, 1], [3]]
    L = f.L.toarray()
    np.testing.assert_allclose(L.T @ L, P, atol=1e-12)
    assert np.all(L[:, [2, 4]] == 0)


def _enumerate_miqp(model: MILPModel) -> float:
    """Independent optimum: every assignment of the integer columns, each a continuous QP (HiGHS QP)."""
    ints = model.integer_columns
    ranges = [range(int(model.col_lower[j]), int(model.col_upper[j]) + 1) for j in ints]
    best = INF
    for values in itertools.product(*ranges):
        lo, hi = np.array(model.col_lower), np.array(model.col_upper)
        lo[ints] = values
        hi[ints] = values
        sub = model.relax().with_col_bounds(lo, hi)
        res = solve_qp(sub)
        if res.status is SolveStatus.OPTIMAL:
            best = min(best, res.objective)
    return best


def _random_miqp(seed: int) -> MILPModel:
    rng = np.random.default_rng(seed)
    n_int, n_cont = 3, 3
    n = n_int + n_cont
    rank = int(rng.integers(2, n + 1))  # rank-deficient P too
    B = rng.normal(size=(rank, n))
    if seed % 2:  # a block-separable P: two stages
        B[:, :3] *= 0
        B2 = rng.normal(size=(2, n))
        B2[:, 3:] = 0
        B = np.vstack([B, B2])
    P = B.T @ B
    A = rng.normal(size=(2, n))
    x_feas = np.concatenate([rng.integers(-1, 2, size=n_int), rng.uniform(-1, 1, size=n_cont)])
    slack = rng.uniform(0.1, 1.0, size=2)
    return MILPModel(
        rng.normal(size=n) * 3,
        A,
        A @ x_feas - slack,
        A @ x_feas + slack,
        np.full(n, -2.0),
        np.full(n, 2.0),
        np.concatenate([np.ones(n_int), np.zeros(n_cont)]),
        P=P,
        offset=float(rng.normal()),
    )


@settings(derandomize=True, deadline=None, max_examples=8)
@given(st.integers(0, 10_000))
def test_oa_equals_enumeration(seed: int) -> None:
    model = _random_miqp(seed)
    res = solve_miqp_oa(model, tol=1e-7, rel_tol=1e-7)
    want = _enumerate_miqp(model)
    assert res.status is SolveStatus.OPTIMAL
    assert res.objective - res.dual_bound <= max(1e-7, 1e-7 * abs(res.objective)) + 1e-12
    # HiGHS's QP solver is accurate to about 1e-7 relative
    assert res.objective == pytest.approx(want, abs=1e-5, rel=1e-6)
    assert res.dual_bound <= want + 1e-5
    assert model.is_feasible(res.x, tol=1e-6)
    assert res.info["upper_bounds"][-1] == res.objective and res.iterations == len(res.info["lower_bounds"])


@needs_scip
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_oa_equals_scip_native_miqp(seed: int) -> None:
    model = _random_miqp(seed)
    check = check_miqp(model)
    assert check.passed, check.detail
    assert check.data["scip"].status is SolveStatus.OPTIMAL
    assert "agrees" in check.detail


def test_check_miqp_reports_an_open_gap() -> None:
    model = _random_miqp(3)
    stopped = solve_miqp_oa(model, max_iter=1)
    check = check_miqp(model, result=stopped, scip=False)
    assert stopped.status is SolveStatus.ITERATION_LIMIT
    assert not check.passed and "ABOVE tol" in check.detail
    assert stopped.dual_bound <= stopped.objective


def test_miqp_oa_limits_and_infeasible() -> None:
    res = solve_miqp_oa(BANK[7].model, max_iter=1)
    assert res.status is SolveStatus.ITERATION_LIMIT and res.basis == "dual_bound"
    assert res.dual_bound <= 1.16 + 1e-9 <= res.objective + 1e-9  # both bounds bracket the optimum
    infeasible = BANK[4].model.with_objective([0.0, 0.0], P=np.eye(2))
    out = solve_miqp_oa(infeasible)
    assert out.status is SolveStatus.INFEASIBLE and out.x is None and out.dual_bound == INF


def test_miqp_oa_without_an_incumbent_is_never_optimal(monkeypatch: pytest.MonkeyPatch) -> None:
    """Regression: a master stopped by its time limit before any incumbent (upper = inf) passed the
    gap test ``inf - D <= rel_tol * inf`` and came back OPTIMAL with no point (an N = 3 Pendulum step)."""
    model = BANK[7].model
    stopped = solve_milp(model.with_objective(model.c), node_limit=1)

    def no_point(self: HighsSolver, **_: object) -> object:
        return replace(stopped, status=SolveStatus.TIME_LIMIT, x=None, objective=None, dual_bound=-1.0)

    monkeypatch.setattr(HighsSolver, "solve", no_point)
    res = solve_miqp_oa(model, time_limit=10.0)
    assert res.status is SolveStatus.TIME_LIMIT and res.x is None and res.objective is None
    assert res.dual_bound == -1.0 and res.basis == "dual_bound"


def test_miqp_with_unbounded_columns_widens_its_cuts() -> None:
    # min (x - 30)^2 + y, x an unbounded integer: the first tangents (at L x = +-1) leave the
    # OA objective -60 x + t unbounded along x, so the cuts must widen before it converges.
    m = MILPModel(
        [-60.0, 1.0],
        **no_rows(2),
        col_lower=[-INF, 0.0],
        col_upper=[INF, 5.0],
        integrality=[1, 0],
        P=[[1.0, 0.0], [0.0, 0.0]],
        offset=900.0,
    )
    res = solve_miqp_oa(m)
    assert res.status is SolveStatus.OPTIMAL and res.objective == pytest.approx(0.0, abs=1e-6)
    assert res.x[0] == pytest.approx(30.0)


def test_solve_miqp_dispatches() -> None:
    qp, miqp = BANK[5].model, BANK[6].model
    assert solve_miqp(qp).backend == "highs"  # a continuous QP goes to HiGHS's QP solver
    assert solve_miqp(miqp).backend == "highs-oa"
    with pytest.raises(TypeError, match=re.escape("got unexpected keyword argument(s): max_iter.")):
        solve_miqp(qp, max_iter=3)


# ---------------------------------------------------------------------- optional SCIP
def test_missing_scip_names_the_extra(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "pyscipopt", None)  # import now fails
    msg = "the SCIP backend needs pyscipopt, which is not installed; install the extra: pip install 'milpreach[scip]'."
    with pytest.raises(MissingDependencyError, match=re.escape(msg)):
        solve_scip(BANK[0].model)
    assert not has_pyscipopt()


def test_cvxpy_backend_reports_no_dual_bound_on_limits() -> None:
    res = solve_cvxpy(BANK[2].model)
    assert res.status is SolveStatus.OPTIMAL and res.dual_bound == res.objective


@pytest.mark.parametrize("backend", ["highs", "scipy", "cvxpy", "scip"])
def test_lp_relaxation_bound_is_below_the_milp(backend: str) -> None:
    if backend == "scip" and not HAS_SCIP:
        pytest.skip("pyscipopt not installed")
    m = BANK[2].model
    assert BACKENDS[backend](m.relax()).objective <= solve(m, backend).objective + 1e-9


@needs_scip
def test_scip_params_are_validated() -> None:
    msg = "`params` holds 'limits/tme' = 1.0, which SCIP refuses:"
    with pytest.raises(ValidationError, match=re.escape(msg)):
        solve_scip(BANK[0].model, params={"limits/tme": 1.0})
    assert solve_scip(BANK[2].model, params={"limits/gap": 0.0}).objective == pytest.approx(-23.0)


def test_error_status_proves_no_bound(monkeypatch: pytest.MonkeyPatch) -> None:
    """Regression: HiGHS ended a DubinsCar MILP with kSolveError and mip_dual_bound = 0,
    which was taken as a proven bound and gave an exact-reach box a trajectory left."""
    model = next(ref.model for ref in BANK if ref.model.is_mip and ref.optimum is not None)
    solver = HighsSolver(model)
    assert solver.solve().status is SolveStatus.OPTIMAL
    monkeypatch.setattr(solver._h, "getModelStatus", lambda: highspy.HighsModelStatus.kSolveError)
    res = solver._result(0.0, node_limit_set=False, mip=True)
    assert res.status is SolveStatus.ERROR
    assert res.dual_bound == -INF  # minimization: nothing is proven
    assert res.basis == "dual_bound"
    with pytest.raises(SolverError):
        _ = res.value
