"""Step peers section: the exact MPC step of the cell search against MIQP solvers on the same big-M MIQP.

The step problem is the ``naive`` formulation at one state, solved globally:

    min_u  sum_{i<N} (x_i - r_i)' Q (x_i - r_i) + u_i' R u_i + (x_N - r_N)' Qf (x_N - r_N)
    s.t.   x_{i+1} = x_i + dt f(x_i, u_i) (every ReLU exact), x_i in X (i = 1..N), u_i in U ⊖ W.

milpreach solves it by its branch and bound over control cells
(:class:`~milpreach.control.highs.cells.CellSearch`); the peers get the big-M MIQP of the
same data (:func:`~milpreach.encoders.encoding.encode` with CROWN big-M constants, the
state rows of ``X`` and the quadratic cost as ``P``): HiGHS's MIP through outer
approximation (:func:`~milpreach.solvers.quadratic.solve_miqp_oa`; HiGHS refuses an MIQP),
SCIP natively (:func:`~milpreach.solvers.backends.solve_scip`) and, when ``import gurobipy``
works, Gurobi (translated here). Every optimum is compared with the cell search's and every
peer's controls are re-simulated with ``NNDM.rollout``.
"""

from __future__ import annotations

import contextlib
import importlib.util
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.sparse as sp

from benchmarks._config import Config
from benchmarks._models import random_tracking
from benchmarks._report import Section, Table
from benchmarks._timing import timed_once
from milpreach.control.highs.cell_problem import CellProblem, StateRows
from milpreach.control.highs.cells import CellSearch
from milpreach.control.highs.search_types import CellOptions
from milpreach.control.highs.steps import _resolve_qp
from milpreach.control.problem import RobustTracking, state_constraint_blocks
from milpreach.control.simulate import violation_tolerance
from milpreach.core.nndm import NNDM
from milpreach.core.sets import Box
from milpreach.encoders.encoding import Encoding, encode
from milpreach.milp.model import MILPModel
from milpreach.milp.status import SolveStatus
from milpreach.solvers.highs import EXACT_MILP_OPTIONS

__all__ = ["PeerCase", "peer_cases", "run", "step_miqp"]

#: Gap tolerances on every side (absolute and relative).
GAP = 1e-6
#: A peer's optimum agrees with the cell search's within this, relative to ``max(1, |optimum|)``.
AGREE = 1e-5
#: Feasibility and integrality tolerances of the peers: the binaries must not bend a ReLU
#: more than the cell search's re-check allows (HiGHS runs at EXACT_MILP_OPTIONS' 1e-9).
PEER_FEAS = 1e-9


@dataclass(frozen=True)
class PeerCase:
    """One step problem: the tracking problem, the state and the references ``(N + 1, n_x)``."""

    name: str
    prob: RobustTracking
    x0: np.ndarray
    refs: np.ndarray

    @property
    def horizon(self) -> int:
        """``N``."""
        return self.prob.horizon

    def controls(self) -> Box:
        """``U ⊖ W``, the box of every ``u_i``."""
        box = self.prob.tightened_controls()
        assert box is not None
        return box

    def cell_problem(self) -> CellProblem:
        """The step as the cell search takes it (as ``HighsStep._search`` builds it for ``naive``)."""
        p, N, box = self.prob, self.horizon, self.controls()
        rows = tuple(StateRows(np.asarray(P.H), np.asarray(P.h), i) for P, i in state_constraint_blocks(p))
        return CellProblem(
            dyn=p.dyn,
            x=self.x0,
            refs=self.refs,
            Q=np.asarray(p.Q),
            Qf=np.asarray(p.Qf),
            R=np.asarray(p.R),
            lower=np.tile(box.lower, (N, 1)),
            upper=np.tile(box.upper, (N, 1)),
            nominal_rows=rows,
            feas_tol=violation_tolerance(p),
        )


def _tracking(dyn: NNDM, sysm: Any, eps: float, N: int) -> RobustTracking:
    return RobustTracking(dyn, Q=sysm.Q, R=sysm.R, Qf=sysm.Qf, X=sysm.X, U=sysm.U, eps=eps, horizon=N)


def _random_case(N: int, seed: int = 0) -> PeerCase:
    """The random 3x24 tracking task (:func:`benchmarks._models.random_tracking`) at eps 0.1."""
    prob, x0, ref = random_tracking(seed, N, 0.1)
    return PeerCase(f"random 4-24x3-4 (seed {seed})", prob, x0, np.tile(ref, (N + 1, 1)))


def peer_cases(mode: str) -> list[PeerCase]:
    """Shipped Pendulum (N = 1, 3, 5), DubinsCar (1, 3), unicycle 2x32 (3) and a random 3x24 NNDM (3)."""
    from milpreach import systems

    out = []
    pend = systems.pendulum()
    x = systems.pendulum_initial_states(1, 0)[0]
    for N in (1, 3, 5):
        out.append(PeerCase("pendulum", _tracking(pend.dyn, pend, 1.0, N), x, pend.planner(horizon=N)(0, x)))
    car = systems.dubins_car()
    starts, targets = systems.dubins_tasks(1, 0)
    for N in (1, 3):
        refs = car.planner(targets[0], horizon=N)(0, starts[0])
        out.append(PeerCase("dubins_car", _tracking(car.dyn, car, 1.0, N), starts[0], refs))
    s, t = systems.unicycle_tasks(1, 0)
    uni = systems.unicycle("2x32", target=t[0][:2])
    refs = uni.planner(t[0][:2], horizon=3)(0, s[0])
    out.append(PeerCase("unicycle 2x32", _tracking(uni.dyn, uni, 0.1, 3), s[0], refs))
    out.append(_random_case(3))
    if mode == "tiny":
        return out[:1]
    return out


def step_miqp(case: PeerCase) -> tuple[Encoding, MILPModel]:
    """The big-M MIQP of the step: the encoding, the rows ``H x_i <= h`` and the cost as ``x' P x + c' x + offset``."""
    p, N = case.prob, case.horizon
    enc = encode(p.dyn, N, case.x0, [case.controls()] * N, bounds="crown")
    model = enc.model
    n = model.n_cols
    blocks = []
    for P, i in state_constraint_blocks(p):
        A = np.zeros((P.H.shape[0], n))
        A[:, enc.state_columns(i)] = P.H
        blocks.append((A, np.asarray(P.h)))
    A = sp.csr_array(np.vstack([a for a, _ in blocks]))
    h = np.concatenate([b for _, b in blocks])
    model = model.with_rows(A, np.full(h.size, -np.inf), h)
    # (x_i - r_i)' W (x_i - r_i) = x_i' W x_i - 2 r_i' W x_i + r_i' W r_i; x_0 is given, so its term is a constant
    Pm = sp.lil_array((n, n))
    c = np.zeros(n)
    e0 = case.x0 - case.refs[0]
    offset = float(e0 @ np.asarray(p.Q) @ e0)
    for i in range(1, N + 1):
        W = np.asarray(p.Qf if i == N else p.Q)
        cols, r = enc.state_columns(i), case.refs[i]
        Pm[np.ix_(cols, cols)] = W
        c[cols] = -2.0 * W @ r
        offset += float(r @ W @ r)
    for i in range(N):
        cols = enc.map.columns("u", i)
        Pm[np.ix_(cols, cols)] = np.asarray(p.R)
    return enc, model.with_objective(c, Pm.tocsr(), offset)


# ---------------------------------------------------------------------- solvers
@dataclass(frozen=True)
class Outcome:
    """One solve: ``status`` in the solver's words mapped to milpreach's, the incumbent ``x`` (columns or controls)."""

    status: str
    closed: bool
    objective: float | None
    bound: float
    nodes: int
    x: np.ndarray | None
    solver_s: float
    note: str = ""

    @property
    def gap(self) -> float:
        """``(objective - bound) / max(1, |objective|)``; inf without an incumbent."""
        if self.objective is None or not math.isfinite(self.bound):
            return math.inf
        return max(0.0, self.objective - self.bound) / max(1.0, abs(self.objective))


def _cells(case: PeerCase, time_limit: float) -> Outcome:
    opts = CellOptions(gap_abs=GAP, gap_rel=GAP, time_limit=time_limit, qp=_resolve_qp("auto"))
    res = CellSearch(case.cell_problem(), opts).run()
    obj = res.upper if math.isfinite(res.upper) else None
    x = None if res.u is None else np.array(res.u)
    return Outcome(str(res.status), res.closed, obj, res.lower, res.nodes, x, res.time)


def _highs(model: MILPModel, time_limit: float) -> Outcome:
    from milpreach.solvers.quadratic import solve_miqp_oa

    res = solve_miqp_oa(model, tol=GAP, rel_tol=GAP, time_limit=time_limit, options=EXACT_MILP_OPTIONS)
    note = f"{res.iterations} OA iterations, {res.info.get('cuts', 0)} tangents"
    return Outcome(str(res.status), res.closed, res.objective, res.dual_bound, res.nodes, res.x, res.time, note)


def _scip(model: MILPModel, time_limit: float) -> Outcome:
    from milpreach.solvers.backends import solve_scip

    params = {"limits/absgap": GAP, "numerics/feastol": PEER_FEAS}
    res = solve_scip(model, time_limit=time_limit, mip_rel_gap=GAP, params=params)
    # SCIP says "gaplimit" when it stops at limits/gap or limits/absgap: closed at the tolerance
    # asked for, as HiGHS's and Gurobi's "optimal" are
    closed = res.closed or (
        res.status is SolveStatus.GAP_LIMIT
        and res.objective is not None
        and res.objective - res.dual_bound <= max(GAP, GAP * abs(res.objective)) * (1.0 + 1e-9)
    )
    return Outcome(str(res.status), closed, res.objective, res.dual_bound, res.nodes, res.x, res.time)


class SizeLimited(Exception):
    """Gurobi's pip licence refused the model (too many variables or constraints)."""


def _gurobi_env() -> Any:
    """A silent Gurobi environment (started once: the licence check is not part of a solve)."""
    import gurobipy as gp

    env = gp.Env(empty=True)
    env.setParam("OutputFlag", 0)
    env.start()
    return env


def _gurobi(model: MILPModel, time_limit: float, env: Any) -> Outcome:
    """The MILPModel as a gurobipy model (matrix API), solved at the shared tolerances on one thread."""
    import gurobipy as gp
    from gurobipy import GRB

    def finite(v: np.ndarray) -> np.ndarray:
        return np.clip(np.asarray(v, dtype=np.float64), -GRB.INFINITY, GRB.INFINITY)

    m = gp.Model(env=env)
    vtype = np.where(np.asarray(model.integrality) == 1, GRB.INTEGER, GRB.CONTINUOUS)
    x = m.addMVar(model.n_cols, lb=finite(model.col_lower), ub=finite(model.col_upper), vtype=vtype)
    A, lo, hi = model.A, np.asarray(model.row_lower), np.asarray(model.row_upper)
    eq = lo == hi
    for rows, sense, rhs in (
        (np.flatnonzero(eq), "=", lo),
        (np.flatnonzero(~eq & np.isfinite(lo)), ">", lo),
        (np.flatnonzero(~eq & np.isfinite(hi)), "<", hi),
    ):
        if rows.size:
            m.addMConstr(A[rows], x, sense, rhs[rows])
    m.setMObjective(model.P, np.asarray(model.c), float(model.offset), sense=GRB.MINIMIZE)
    for key, value in (
        ("TimeLimit", time_limit),
        ("MIPGap", GAP),
        ("MIPGapAbs", GAP),
        ("FeasibilityTol", PEER_FEAS),
        ("IntFeasTol", PEER_FEAS),
        ("Threads", 1),
    ):
        m.setParam(key, value)
    try:
        m.optimize()
    except gp.GurobiError as exc:
        if "size-limited" in str(exc):
            raise SizeLimited(str(exc)) from None
        raise
    names = {
        GRB.OPTIMAL: SolveStatus.OPTIMAL,
        GRB.TIME_LIMIT: SolveStatus.TIME_LIMIT,
        GRB.INFEASIBLE: SolveStatus.INFEASIBLE,
    }
    status = names.get(m.Status, SolveStatus.UNKNOWN)
    xv = np.array(x.X) if m.SolCount > 0 else None
    obj = None if xv is None else model.objective_value(xv)
    bound = float(m.ObjBound) if m.SolCount > 0 or status is SolveStatus.TIME_LIMIT else -math.inf
    closed = status is SolveStatus.OPTIMAL and xv is not None
    return Outcome(str(status), closed, obj, bound, int(m.NodeCount), xv, float(m.Runtime))


# ---------------------------------------------------------------------- the section
def _repeat(fn: Callable[[], Outcome], repeats: int, budget_s: float) -> tuple[float, Outcome, int]:
    """Median seconds of up to ``repeats`` runs, stopping once ``budget_s`` is spent or a run did not close."""
    times, out = [], None
    for _ in range(repeats):
        t, out = timed_once(fn)
        times.append(t)
        if not out.closed or sum(times) > budget_s:
            break
    assert out is not None
    return float(np.median(times)), out, len(times)


def _recheck(case: PeerCase, enc: Encoding, x: np.ndarray) -> tuple[float, float, float]:
    """A peer's solution against the network: max |encoded - NNDM.rollout| state, true cost, worst violation."""
    _, us, _ = enc.inputs(x)
    problem = case.cell_problem()
    return enc.state_error(x), problem.cost(us), problem.violation(us)


def _agrees(out: Outcome, ref: Outcome, true_cost: float, violation: float) -> bool:
    """Both closed, the reported and the re-simulated cost within AGREE of ``ref``'s, the controls feasible."""
    if not (out.closed and ref.closed and out.objective is not None and ref.objective is not None):
        return False
    scale = AGREE * max(1.0, abs(ref.objective))
    return abs(out.objective - ref.objective) <= scale and abs(true_cost - ref.objective) <= scale and violation <= 1e-6


def run(cfg: Config) -> Section:
    """Per case: the cell search, then each peer; median of repeats, every run time-limited."""
    cases = peer_cases(cfg.mode)
    repeats = {"full": 3, "quick": 1}.get(cfg.mode, 1)
    limit = {"full": 30.0, "quick": 5.0}.get(cfg.mode, 5.0)
    budget = 10.0  # seconds of repeats per (case, solver): a solve of several seconds runs once
    solvers: dict[str, Callable[[MILPModel], Outcome]] = {"highs-oa": lambda m: _highs(m, limit)}
    skips = []
    if importlib.util.find_spec("pyscipopt") is not None:
        solvers["scip"] = lambda m: _scip(m, limit)
    else:
        skips.append("SCIP skipped: pyscipopt is not installed (extra `scip`)")
    if importlib.util.find_spec("gurobipy") is not None:
        env = _gurobi_env()
        solvers["gurobi"] = lambda m: _gurobi(m, limit, env)
    else:
        skips.append(
            "Gurobi skipped: `import gurobipy` fails (`pip install gurobipy`; its pip licence is size-limited)"
        )
    # one untimed run of everything on the first (smallest) case: imports, first allocations, licence
    _, first = step_miqp(cases[0])
    _cells(cases[0], limit)
    for solve in solvers.values():
        with contextlib.suppress(SizeLimited):
            solve(first)
    rows = []
    wins = []
    stuck: dict[tuple[str, str], int] = {}  # (system, solver) -> the horizon where it hit the limit
    for case in cases:
        label = f"{case.name}, N = {case.horizon}"
        t_enc, (enc, model) = timed_once(lambda case=case: step_miqp(case))
        t_cells, cells, n_cells = _repeat(lambda case=case: _cells(case, limit), repeats, budget)
        note = f"MIQP built in {t_enc:.2g} s" + ("" if cells.closed else f"; gap {cells.gap:.2g} at the limit")
        rows.append(
            (label, enc.n_binaries, "cells", cells.status, cells.objective, None, cells.gap, cells.nodes,
             t_cells if cells.closed else None, cells.solver_s, n_cells, 1.0 if cells.closed else None,
             None, None, note)
        )  # fmt: skip
        for name, solve in solvers.items():
            if (case.name, name) in stuck:
                why = f"not run: hit the {limit:g} s limit at N = {stuck[case.name, name]}"
                rows.append((label, enc.n_binaries, name, "skipped", *[None] * 6, 0, None, None, None, why))
                continue
            try:
                t, out, n = _repeat(lambda solve=solve, model=model: solve(model), repeats, budget)
            except SizeLimited as exc:
                why = f"{str(exc).split(';')[0]} ({model.n_cols} columns; the pip licence takes 200 with a quadratic)"
                rows.append((label, enc.n_binaries, name, "skipped", *[None] * 6, 0, None, None, None, why))
                continue
            err, agree = None, False
            if out.x is not None:
                err, true_cost, viol = _recheck(case, enc, out.x)
                agree = _agrees(out, cells, true_cost, viol)
            note = out.note
            if not out.closed:
                stuck[case.name, name] = case.horizon
                note = (f"{note}; " if note else "") + f"{out.status} with gap {out.gap:.2g}"
            ratio = t / t_cells if out.closed and cells.closed else None
            delta = None if out.objective is None or cells.objective is None else out.objective - cells.objective
            if ratio is not None and ratio < 1.0:
                wins.append(f"{name} on {label} ({ratio:.2f}x; {out.nodes} B&B nodes against {cells.nodes} cells)")
            rows.append(
                (label, enc.n_binaries, name, out.status, out.objective, delta, out.gap, out.nodes,
                 t if out.closed else None, out.solver_s, n, ratio, agree, err, note)
            )  # fmt: skip
    table = Table(
        "The naive MPC step: cell search vs HiGHS (OA) / SCIP / Gurobi on the big-M MIQP",
        (
            "case",
            "binaries",
            "solver",
            "status",
            "optimum",
            "Δ optimum",
            "gap",
            "nodes",
            "s (median)",
            "in solver s",
            "runs",
            "s / cells",
            "agree",
            "rollout err",
            "note",
        ),
        tuple(rows),
    )
    notes = [
        "the naive step at one state (no perturbation scenarios), u_i in U ⊖ W (eps = 1 Pendulum and DubinsCar, "
        "0.1 unicycle and random), x_i in X for i = 1..N; binaries: the big-M MIQP's (unstable neurons under "
        "encode's CROWN bounds over the control box); nodes: cells processed (cells), branch-and-bound nodes "
        "summed over the master MILPs (highs-oa), B&B nodes (scip, gurobi)",
        f"every solver stops at a gap of {GAP:g} (absolute and relative) with a {limit:g} s limit per solve; "
        f"median of up to {repeats} run(s), fewer once {budget:g} s are spent; a run at the limit shows its "
        "status and gap, not a time, and the solver is not run at larger N of the same system; peers at "
        f"feasibility and integrality tolerance {PEER_FEAS:g}, Gurobi on one thread (Threads = 1)",
        "cells: CellSearch(CellProblem, CellOptions(gap 1e-6)).run() from nothing (no warm start), its own "
        "CROWN bounds included; peers: the solver call on the prebuilt MIQP (encode + state rows + cost, the "
        "note of the cells row); SCIP's and Gurobi's model building from the arrays is included in s (median), "
        "in solver s is the solver's own clock (cells: CellSearch.run, highs-oa: the OA loop, SCIP optimize, "
        "Gurobi Runtime)",
        f"agree: closed, and both the reported optimum and the cost of the returned controls re-simulated by "
        f"NNDM.rollout within {AGREE:g} of the cell search's optimum (relative to max(1, |optimum|)), "
        "the re-simulated controls feasible to 1e-6; rollout err: max |encoded state - NNDM.rollout| of the "
        "peer's solution; Δ optimum: the solver's optimum minus the cell search's (the cell search stops once "
        "every open cell is within max(gap_abs, gap_rel |optimum|) of its incumbent and drops them: its gap "
        "is that tolerance, and a peer may sit that much below it)",
        "a peer faster than the cell search: " + ("; ".join(wins) if wins else "none"),
        *skips,
    ]
    return Section("step_peers", "MPC step: cell search vs MIQP solvers", tables=(table,), notes=tuple(notes))
