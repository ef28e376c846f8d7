"""LP-based branch and bound (milpreach.solvers.bnb) against HiGHS's MIP solver."""

from __future__ import annotations

import math
import re

import numpy as np
import pytest
from test_solvers import BANK, market_split

from milpreach.bounds.reach import control_boxes
from milpreach.core.errors import ValidationError
from milpreach.core.network import ReLUNetwork
from milpreach.core.nndm import NNDM
from milpreach.core.sets import Box
from milpreach.encoders import encode
from milpreach.solvers import HighsSolver, SolveStatus
from milpreach.solvers.bnb import branch_and_bound
from milpreach.solvers.highs import AUTO_BNB_NODES


def _random_encoding(seed: int):
    rng = np.random.default_rng(seed)
    W = [rng.normal(size=(10, 3)) / 2, rng.normal(size=(10, 10)) / 3, rng.normal(size=(2, 10)) / 3]
    b = [rng.normal(size=10) * 0.3, rng.normal(size=10) * 0.3, np.zeros(2)]
    dyn = NNDM(ReLUNetwork(W, b), state_dim=2, dt=0.1)
    N = int(rng.integers(1, 3))
    x0 = Box.linf(rng.normal(size=2), float(rng.uniform(0.05, 0.5)))
    return encode(dyn, N, x0, control_boxes(dyn, rng.normal(size=(N, 1)), float(rng.uniform(0.1, 0.8))))


@pytest.mark.parametrize("seed", range(12))
def test_equals_highs_mip_on_relu_encodings(seed: int) -> None:
    enc = _random_encoding(seed)
    solver = HighsSolver(enc.model)
    for j in range(2):
        c = np.zeros(enc.model.n_cols)
        c[enc.state_columns(enc.horizon)[j]] = 1.0
        for sense in ("min", "max"):
            mip = solver.solve(c, sense=sense, mip_rel_gap=1e-9, mip_abs_gap=1e-9)
            ours = branch_and_bound(solver, c, sense=sense, mip_rel_gap=1e-9, mip_abs_gap=1e-9)
            assert ours.status is SolveStatus.OPTIMAL and mip.status is SolveStatus.OPTIMAL
            assert ours.objective == pytest.approx(mip.objective, abs=2e-6)
            assert (
                (ours.dual_bound <= ours.objective + 1e-12)
                if sense == "min"
                else (ours.dual_bound >= ours.objective - 1e-12)
            )
            # the incumbent is an exact MILP point: integral, feasible, and it re-simulates
            x = ours.x
            assert x is not None
            ints = np.flatnonzero(enc.model.integrality)
            assert np.all(x[ints] == np.round(x[ints]))
            assert max(enc.model.violation(x).values()) <= 1e-7
            assert enc.state_error(x) <= 1e-6


def test_reference_bank() -> None:
    for ref in BANK:
        if not ref.model.is_mip or ref.model.is_quadratic:
            continue
        res = branch_and_bound(HighsSolver(ref.model))
        if ref.optimum is None:
            assert res.status is SolveStatus.INFEASIBLE and res.x is None
            assert res.dual_bound == math.inf
        else:
            assert res.status is SolveStatus.OPTIMAL
            assert res.objective == pytest.approx(ref.optimum, abs=1e-7), ref.name


def test_node_limit_returns_a_sound_bound() -> None:
    model = market_split()
    solver = HighsSolver(model)
    res = branch_and_bound(solver, node_limit=20)
    assert res.status is SolveStatus.NODE_LIMIT
    assert res.basis == "dual_bound"
    assert res.dual_bound <= 1e-9 + (res.objective if res.objective is not None else math.inf)
    assert res.dual_bound >= -1e-9  # a sum of nonnegative slacks: the root LP bound is >= 0


def test_time_limit_returns_a_sound_bound() -> None:
    res = branch_and_bound(HighsSolver(market_split()), time_limit=0.05)
    assert res.status is SolveStatus.TIME_LIMIT
    assert math.isfinite(res.dual_bound) and res.dual_bound >= -1e-9


def test_model_is_restored_afterwards() -> None:
    enc = _random_encoding(3)
    solver = HighsSolver(enc.model)
    before = (solver.col_lower, solver.col_upper, solver.is_mip)
    branch_and_bound(solver, sense="max")
    assert np.array_equal(solver.col_lower, before[0]) and np.array_equal(solver.col_upper, before[1])
    assert solver.is_mip == before[2]
    again = solver.solve(method="mip")  # HiGHS sees the same MILP as before
    assert again.status is SolveStatus.OPTIMAL


def test_warm_start_gives_the_first_incumbent_and_the_same_optimum() -> None:
    enc = _random_encoding(5)
    solver = HighsSolver(enc.model)
    c = np.zeros(enc.model.n_cols)
    c[enc.state_columns(enc.horizon)[0]] = 1.0
    cold = branch_and_bound(solver, c, sense="max", mip_rel_gap=1e-9, mip_abs_gap=1e-9)
    warm = branch_and_bound(solver, c, sense="max", warm_start=cold.x, mip_rel_gap=1e-9, mip_abs_gap=1e-9)
    assert warm.objective == pytest.approx(cold.objective, abs=1e-9)
    assert warm.nodes <= cold.nodes + 1


def test_auto_falls_back_to_highs_mip_past_its_budget() -> None:
    solver = HighsSolver(market_split(m=2, n=12))
    res = solver.solve(method="auto", time_limit=30)
    mip = solver.solve(method="mip", time_limit=30)
    assert res.status is SolveStatus.OPTIMAL
    assert res.objective == pytest.approx(mip.objective, abs=1e-7)
    if "bnb_nodes" in res.info:  # handed over to HiGHS after the budget
        assert res.info["bnb_nodes"] > AUTO_BNB_NODES


def test_method_is_checked() -> None:
    with pytest.raises(ValidationError, match=re.escape("`method` must be 'mip', 'bnb' or 'auto'; got 'cplex'.")):
        HighsSolver(BANK[1].model).solve(method="cplex")


# ---------------------------------------------------------------------- heuristic and branching hooks
def _forward_heuristic(enc, c: np.ndarray):  # type: ignore[no-untyped-def]
    """The trajectory of an LP point's inputs: a feasible point and its objective value."""
    calls: list[int] = []

    def heuristic(x: np.ndarray) -> tuple[float, np.ndarray]:
        calls.append(1)
        x0, us, ws = enc.inputs(x)
        x0 = np.clip(x0, enc.x0.lower, enc.x0.upper)
        us = np.stack([np.clip(u, b.lower, b.upper) for u, b in zip(us, enc.controls, strict=True)])
        point = enc.assignment(x0, us, ws)
        return float(c @ point), point

    return heuristic, calls


@pytest.mark.parametrize("seed", range(6))
def test_heuristic_and_branching_keep_the_optimum(seed: int) -> None:
    enc = _random_encoding(seed)
    solver = HighsSolver(enc.model)
    c = enc.state_objective(enc.horizon, 1)
    delta = enc.map.of_role("delta")
    for sense in ("min", "max"):
        plain = branch_and_bound(solver, c, sense=sense, mip_rel_gap=1e-9, mip_abs_gap=1e-9)
        heuristic, calls = _forward_heuristic(enc, c)
        picked: list[int] = []

        def last_fractional(x: np.ndarray, duals: np.ndarray) -> np.ndarray:
            # a deliberately odd rule: the highest-index binary; the result must not depend on it
            assert duals.shape == (enc.model.n_rows,)
            score = np.zeros(enc.model.n_cols)
            score[delta] = 1.0 + np.arange(delta.size)
            picked.append(1)
            return score

        hooked = branch_and_bound(
            solver, c, sense=sense, mip_rel_gap=1e-9, mip_abs_gap=1e-9, heuristic=heuristic, branching=last_fractional
        )
        assert hooked.status is SolveStatus.OPTIMAL and plain.status is SolveStatus.OPTIMAL
        assert hooked.objective == pytest.approx(plain.objective, abs=2e-6)
        assert calls, "the heuristic is offered the root LP point"
        # the incumbent is the heuristic's point or an integral LP vertex: feasible either way
        assert hooked.x is not None and max(enc.model.violation(hooked.x).values()) <= 1e-7
        assert enc.state_error(hooked.x) <= 1e-6
        if plain.nodes > 1:
            assert picked, "a branching node asks the rule"


def test_heuristic_replaces_the_warm_start_lp() -> None:
    enc = _random_encoding(5)
    solver = HighsSolver(enc.model)
    c = enc.state_objective(enc.horizon, 0)
    start = enc.assignment(enc.x0.center, np.stack([b.center for b in enc.controls]))
    heuristic, calls = _forward_heuristic(enc, c)
    res = branch_and_bound(solver, c, sense="max", warm_start=start, heuristic=heuristic)
    assert res.status is SolveStatus.OPTIMAL and len(calls) >= 2  # the warm start and the root
    assert res.objective >= float(c @ start) - 1e-12


def test_highs_solver_passes_the_hooks_to_its_branch_and_bound() -> None:
    enc = _random_encoding(2)
    solver = HighsSolver(enc.model)
    c = enc.state_objective(enc.horizon, 0)
    heuristic, calls = _forward_heuristic(enc, c)
    auto = solver.solve(c, sense="min", heuristic=heuristic, mip_rel_gap=1e-9, mip_abs_gap=1e-9)
    mip = solver.solve(c, sense="min", method="mip", mip_rel_gap=1e-9, mip_abs_gap=1e-9)
    assert calls and auto.objective == pytest.approx(mip.objective, abs=2e-6)
