"""cross_validate: invariants 2-5 on shipped and random models, the report, broken solvers, bad input."""

from __future__ import annotations

import dataclasses
import re
from typing import Any

import numpy as np
import pytest
from conftest import seeded_nndm

from milpreach.control import crossval
from milpreach.control.crossval import CheckRecord, CrossValidation, adversary, cross_validate
from milpreach.control.highs.steps import ExactHighs, NaiveHighs
from milpreach.control.mpc import FORMULATIONS, StepContext
from milpreach.control.problem import RobustTracking
from milpreach.control.results import StepResult, StepStatus
from milpreach.core.errors import ShapeError, ValidationError
from milpreach.core.nndm import NNDM
from milpreach.core.sets import Box
from milpreach.systems import dubins_car, pendulum

DT = 0.1


def random_nndm(seed: int, nx: int = 2, nu: int = 1, hidden: tuple[int, ...] = (8, 8), scale: float = 1.5) -> NNDM:
    return seeded_nndm(seed, nx, nu, hidden, scale, DT)


def small_problem(seed: int = 0, horizon: int = 1, eps: float = 0.2) -> RobustTracking:
    # X tight enough that the robust constraint binds for references outside it
    return RobustTracking(
        random_nndm(seed),
        Q=np.eye(2),
        R=0.01,
        X=Box([-0.8, -0.8], [0.8, 0.8]),
        U=Box([-3], [3]),
        eps=eps,
        horizon=horizon,
    )


def assert_ok(cv: CrossValidation) -> None:
    assert cv.ok, cv.table()


# ====================================================================== the invariants hold
@pytest.mark.parametrize(
    ("seed", "horizon"),
    [(0, 1), (1, 1), (1, 3), pytest.param(0, 3, marks=pytest.mark.slow)],  # (0, 3): ~2000 cells per HiGHS pair
)
def test_invariants_hold_on_random_small_networks(seed: int, horizon: int) -> None:
    prob = small_problem(seed, horizon)
    rng = np.random.default_rng(seed)
    x = rng.uniform(-0.5, 0.5, 2)
    refs = np.tile(rng.uniform(0.7, 1.2, 2), (horizon + 1, 1))
    cv = cross_validate(prob, x, refs)
    assert_ok(cv)
    names = [c.name for c in cv.checks]
    for prefix in ("2: highs <= ipopt", "2: cross-feasible", "3: adversary certifies", "4: re-simulation"):
        assert any(n.startswith(prefix) for n in names), prefix
    assert ("exact", "highs") in cv.results and ("reach", "ipopt") in cv.results
    exact, reach = cv.results[("exact", "highs")], cv.results[("reach", "ipopt")]
    if reach.status.solved:
        assert "3: exact <= reach/ipopt" in names
        assert exact.cost <= reach.cost + cv.cost_tol * (1 + abs(reach.cost))


@pytest.mark.parametrize("system", ["pendulum", "dubins"])
def test_invariants_hold_on_the_shipped_models(system: str) -> None:
    sysm = pendulum() if system == "pendulum" else dubins_car()
    prob = RobustTracking(sysm.dyn, Q=sysm.Q, R=sysm.R, X=sysm.X, U=sysm.U, eps=0.1, horizon=1)
    rng = np.random.default_rng(3)
    x = sysm.X.sample(1, rng)[0] * 0.5
    refs = np.tile(x + 0.2, (2, 1))
    assert_ok(cross_validate(prob, x, refs))


def test_invariants_hold_on_the_pendulum_near_its_bound_over_three_steps() -> None:
    pend = pendulum()
    prob = RobustTracking(
        pend.dyn, Q=pend.Q, R=pend.R, X=Box([-np.pi, -1.0], [np.pi, 1.0]), U=pend.U, eps=0.5, horizon=3
    )
    cv = cross_validate(prob, [0.2, 0.8], np.tile([0.5, 2.0], (4, 1)))
    assert_ok(cv)
    # the robust constraint binds: exact is strictly better than reach's conservative answer
    # or equal to it, never worse, and certified by the adversary row by row
    rep = cv.adversary["exact/highs"]
    assert rep.certified and rep.milps == len(rep.rows)
    assert rep.bound_violation > -1e-6  # some row is active


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 1])
def test_invariants_hold_on_the_dubins_car_over_three_steps(seed: int) -> None:
    car = dubins_car()
    prob = RobustTracking(car.dyn, Q=car.Q, R=car.R, X=car.X, U=car.U, eps=0.1, horizon=3)
    rng = np.random.default_rng(seed)
    x = car.X.sample(1, rng)[0] * 0.5
    assert_ok(cross_validate(prob, x, np.tile(x + 0.1, (4, 1))))


@pytest.mark.slow
@pytest.mark.parametrize("horizon", [1, 3])
def test_invariants_hold_on_a_deeper_network_with_more_states(horizon: int) -> None:
    dyn = random_nndm(5, nx=4, nu=1, hidden=(16, 16, 16), scale=1.0)
    prob = RobustTracking(
        dyn, Q=np.eye(4), R=0.01, X=Box.linf(np.zeros(4), 1.5), U=Box([-3], [3]), eps=0.1, horizon=horizon
    )
    rng = np.random.default_rng(horizon)
    x = rng.uniform(-1, 1, 4)
    assert_ok(cross_validate(prob, x, np.tile(x + 0.4, (horizon + 1, 1))))


# ====================================================================== the report
def test_report_structure_and_table() -> None:
    prob = small_problem()
    cv = cross_validate(prob, [0.1, 0.1], np.tile([1.0, 1.0], (2, 1)), pairs=[("naive", "highs"), ("naive", "ipopt")])
    assert set(cv.results) == {("naive", "highs"), ("naive", "ipopt")}
    assert all(isinstance(c, CheckRecord) and isinstance(c.passed, bool) for c in cv.checks)
    assert {c.name for c in cv.checks} == {
        "2: highs <= ipopt (naive)",
        "2: cross-feasible (naive)",
        "4: re-simulation naive/highs",
        "5: certified gap naive/highs",
    }
    name, passed, detail = cv.checks[0]
    assert name == "2: highs <= ipopt (naive)" and passed and "ipopt" in detail
    text = cv.table()
    assert "naive/highs" in text and "naive/ipopt" in text
    assert f"OK: {len(cv.checks)}/{len(cv.checks)} checks passed" in text
    assert all(line.startswith(("PASS", "FAIL")) for line in text.splitlines() if "highs <=" in line)
    assert repr(cv) == f"CrossValidation(ok=True, pairs=2, checks={len(cv.checks)}, failed=0)"
    assert cv.failures == ()
    with pytest.raises(dataclasses.FrozenInstanceError):
        cv.checks = ()  # type: ignore[misc]
    assert not cv.x.flags.writeable and cv.refs.shape == (2, 2)
    assert cv.time > 0


def test_adversary_is_public_here() -> None:
    assert adversary is crossval.adversary
    rep = adversary(small_problem(), [0.0, 0.0], [[0.0]])
    assert rep.rows and rep.tol > 0


# ====================================================================== broken solvers are caught
class _WorseNaive(NaiveHighs):
    """Claims optimality for the zero control, whatever the cost (a broken global solver)."""

    def solve(self, x: np.ndarray, refs: np.ndarray, context: StepContext) -> StepResult:
        step = super().solve(x, refs, context)
        u = np.zeros_like(step.u_nominal)
        xs = self.prob.dyn.rollout(x, u)
        cost = self.prob.objective(xs, u, refs)
        return dataclasses.replace(
            step, u=u[0], u_nominal=u, x_nominal=xs, cost=cost, lower_bound=cost, upper_bound=cost
        )


class _OverboundExact(ExactHighs):
    """Reports a lower bound above its own optimum (an unsound bound)."""

    def solve(self, x: np.ndarray, refs: np.ndarray, context: StepContext) -> StepResult:
        step = super().solve(x, refs, context)
        assert step.lower_bound is not None
        return dataclasses.replace(step, lower_bound=step.lower_bound + 1.0)


def test_a_wrong_global_optimum_fails_invariant_2(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(FORMULATIONS, ("naive", "highs"), _WorseNaive)
    prob = small_problem()
    cv = cross_validate(prob, [0.1, 0.1], np.tile([1.0, 1.0], (2, 1)), pairs=[("naive", "highs"), ("naive", "ipopt")])
    assert not cv.ok
    assert [c.name for c in cv.failures] == ["2: highs <= ipopt (naive)"]
    assert "FAIL  2: highs <= ipopt (naive)" in cv.table()


def test_an_unsound_exact_bound_fails_invariants_3_and_5(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(FORMULATIONS, ("exact", "highs"), _OverboundExact)
    prob = small_problem()
    cv = cross_validate(prob, [0.1, 0.1], np.tile([1.0, 1.0], (2, 1)), pairs=[("exact", "highs"), ("reach", "ipopt")])
    failed = {c.name for c in cv.failures}
    assert "5: certified gap exact/highs" in failed
    reach = cv.results[("reach", "ipopt")]
    if reach.status.solved:
        assert "3: exact <= reach/ipopt" in failed


class _Raising(NaiveHighs):
    def solve(self, x: np.ndarray, refs: np.ndarray, context: StepContext) -> StepResult:
        raise RuntimeError("boom")


def test_a_solver_that_raises_is_reported(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(FORMULATIONS, ("naive", "highs"), _Raising)
    cv = cross_validate(small_problem(), [0.1, 0.1], np.tile([1.0, 1.0], (2, 1)), pairs=[("naive", "highs")])
    assert not cv.ok
    (failure,) = cv.failures
    assert failure.name == "solve: naive/highs" and failure.detail == "RuntimeError: boom"
    assert ("naive", "highs") not in cv.results


def test_options_reach_the_controllers() -> None:
    cv = cross_validate(
        small_problem(horizon=3),
        [0.1, 0.1],
        np.tile([1.0, 1.0], (4, 1)),
        pairs=[("naive", "highs")],
        options={("naive", "highs"): {"node_limit": 1}},
    )
    step = cv.results[("naive", "highs")]
    assert "node limit (1) reached" in step.info["message"]
    assert cv.ok  # a step that did not close makes no optimality claim to check


# ====================================================================== bad input
BAD_CALLS: list[tuple[dict[str, Any], type[Exception], str]] = [
    ({"prob": "p"}, TypeError, "`prob` must be a RobustTracking; got str."),
    ({"x": [0.0]}, ShapeError, "`x` has length 1; expected 2."),
    ({"refs": np.zeros((3, 2))}, ShapeError, "`refs` has shape (3, 2); expected (2, 2): the reference states"),
    (
        {"pairs": [("exact", "ipopt")]},
        ValidationError,
        "`pairs` holds ('exact', 'ipopt'), which is not a registered pair",
    ),
    ({"pairs": ["naive"]}, ValidationError, "`pairs` holds 'naive', which is not a registered pair"),
    ({"tol": 0.0}, ValidationError, "`tol` must be a finite number > 0; got 0.0."),
    (
        {"pairs": [("naive", "highs")], "options": {("exact", "highs"): {}}},
        ValidationError,
        "`options` has an entry for ('exact', 'highs'), which is not among the pairs run.",
    ),
]


@pytest.mark.parametrize(("change", "error", "message"), BAD_CALLS)
def test_bad_input_is_rejected(change: dict[str, Any], error: type[Exception], message: str) -> None:
    args: dict[str, Any] = {"prob": small_problem(), "x": [0.0, 0.0], "refs": np.zeros((2, 2)), **change}
    with pytest.raises(error, match=re.escape(message)):
        cross_validate(**args)


# ====================================================================== warm starts and tolerances
def test_each_highs_pair_starts_from_its_ipopt_partner() -> None:
    cv = cross_validate(small_problem(1), [0.1, 0.1], np.tile([1.0, 1.0], (2, 1)))
    assert_ok(cv)
    for f, partner in (("exact", "reach"), ("naive", "naive")):
        hi, ip = cv.results[(f, "highs")], cv.results[(partner, "ipopt")]
        assert ip.status.solved
        if hi.info["warm_started"] == ("previous",):
            # the partner's point was the first incumbent: no gap tolerance between the costs
            assert hi.cost <= ip.cost
        else:  # not feasible at the HiGHS tolerance, or not better: compared up to cv's tolerance
            assert hi.cost <= ip.cost + cv.cost_tol * (1 + abs(ip.cost))


class _InfeasibleNaive(NaiveHighs):
    """Claims the step infeasible (a proof at the HiGHS tolerance)."""

    def solve(self, x: np.ndarray, refs: np.ndarray, context: StepContext) -> StepResult:
        step = super().solve(x, refs, context)
        return dataclasses.replace(step, status=StepStatus.INFEASIBLE, lower_bound=np.inf, upper_bound=None)


@pytest.mark.parametrize(("violation", "contradiction"), [(0.0, True), (5e-8, False)])
def test_an_infeasibility_proof_is_contradicted_only_at_the_highs_tolerance(
    monkeypatch: pytest.MonkeyPatch, violation: float, contradiction: bool
) -> None:
    # an IPOPT point 5e-8 outside its rows passes IPOPT's re-check (1e-7) but lies outside
    # what the HiGHS proof (1e-9 of the scale of X) speaks about
    monkeypatch.setitem(FORMULATIONS, ("naive", "highs"), _InfeasibleNaive)
    monkeypatch.setattr(crossval, "formulation_violation", lambda *args, **kwargs: violation)
    cv = cross_validate(
        small_problem(), [0.1, 0.1], np.tile([1.0, 1.0], (2, 1)), pairs=[("naive", "highs"), ("naive", "ipopt")]
    )
    (check,) = [c for c in cv.checks if c.name == "2: highs <= ipopt (naive)"]
    assert check.passed is not contradiction
    assert check.detail.endswith(": contradiction") is contradiction
