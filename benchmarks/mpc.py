"""MPC section: time per closed-loop step of every registered (formulation, solver) pair.

For N = 1, 3, 5 on the shipped Pendulum and DubinsCar (eps = 0.1, the paper's Table 2),
the controller runs ``cfg.mpc_steps`` closed-loop steps on the NNDM; each step's
``set_time`` and ``solve_time`` (from its StepResult) and its wall-clock time are kept. The
first step (CasADi/HiGHS warm-up) is reported apart and left out of the statistics. The
paper's Table 2 (its Julia runs, N = 1) is shown beside.
"""

from __future__ import annotations

import csv
import importlib.util
import time
from dataclasses import replace
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks._config import Config
from benchmarks._report import Section, Skipped, Table, Target
from benchmarks._timing import profile_top

__all__ = ["EPS", "HORIZONS", "TARGETS", "paper_table2", "run"]

EPS = 0.1
HORIZONS = (1, 3, 5)
#: In full mode, a row predicted over its budget by at most this factor still runs one step.
_ONE_STEP_CAP = 8.0
#: (system, formulation, solver) -> target seconds per step at N = 1 (sets + solve, wall clock).
TARGETS: dict[tuple[str, str, str], float] = {
    ("pendulum", "reach", "ipopt"): 0.002,
    ("dubins_car", "reach", "ipopt"): 0.005,
    ("pendulum", "exact", "highs"): 0.100,
    ("dubins_car", "exact", "highs"): 0.300,
    ("pendulum", "tube", "ipopt"): 0.005,
    ("dubins_car", "tube", "ipopt"): 0.005,
    ("pendulum", "tube", "highs"): 0.005,
    ("dubins_car", "tube", "highs"): 0.005,
}
_PAPER_ENV = {"pendulum": "pendulum", "dubins_car": "dubins"}
_PAPER_CANDIDATES = (
    Path("/work/shared/paper_tables.csv"),
    Path(__file__).resolve().parents[1] / "milpreach" / "experiments" / "paper_tables.csv",
)


def paper_table2() -> dict[tuple[str, str, str], float]:
    """The paper's Table 2: (env, method, metric) -> seconds, from ``paper_tables.csv``.

    ``metric`` is ``set_time_mean``, ``set_time_std``, ``solve_time_mean`` or ``solve_time_std``;
    empty when no copy of the CSV is found.
    """
    for path in _PAPER_CANDIDATES:
        if path.exists():
            with path.open() as fh:
                return {
                    (r["env"], r["method"], r["metric"]): float(r["value"])
                    for r in csv.DictReader(fh)
                    if r["table"] == "2"
                }
    return {}


def _system(name: str, seed: int) -> tuple[Any, np.ndarray, Any]:
    import milpreach.systems as systems

    if name == "pendulum":
        sysm = systems.pendulum()
        x0 = systems.pendulum_initial_states(1, seed)[0]
        return sysm, x0, lambda N: sysm.planner(horizon=N)
    sysm = systems.dubins_car()
    starts, targets = systems.dubins_tasks(1, seed)
    return sysm, starts[0], lambda N: sysm.planner(targets[0], horizon=N)


def _episode(
    sysm: Any,
    x0: np.ndarray,
    planner: Any,
    formulation: str,
    solver: str,
    N: int,
    steps: int,
    seed: int,
    budget_s: float = float("inf"),
) -> dict[str, Any]:
    """One warm-up step then up to ``steps`` timed steps, stopping early once ``budget_s`` is spent."""
    from milpreach.control.mpc import MPC
    from milpreach.control.problem import RobustTracking

    prob = RobustTracking(sysm.dyn, Q=sysm.Q, R=sysm.R, Qf=sysm.Qf, X=sysm.X, U=sysm.U, eps=EPS, horizon=N)
    t = time.perf_counter()
    ctl = MPC(prob, formulation=formulation, solver=solver)
    setup = time.perf_counter() - t
    refs_of = planner(N)
    rng = np.random.default_rng(seed)
    x = np.array(x0, dtype=float)
    wall: list[float] = []
    sets: list[float] = []
    solves: list[float] = []
    statuses: list[str] = []
    fallbacks: list[bool] = []
    last: tuple[np.ndarray, np.ndarray] = (x, refs_of(0, x))
    begin = time.perf_counter()
    for k in range(steps + 1):
        if k >= 1 and time.perf_counter() - begin > budget_s:
            break  # the budget is spent (a warm-up over budget is then the only sample)
        refs = refs_of(k, x)
        last = (x.copy(), refs)
        t = time.perf_counter()
        step = ctl.solve(x, refs)
        wall.append(time.perf_counter() - t)
        sets.append(step.set_time)
        solves.append(step.solve_time)
        statuses.append(str(step.status))
        fallbacks.append(step.fallback is not None)
        w = rng.uniform(-EPS, EPS, sysm.dyn.control_dim)
        x = sysm.dyn.step(x, step.u, w)
    skip = 1 if len(wall) > 1 else 0  # the warm-up step, unless it is all there is
    return {
        "setup": setup,
        "first": wall[0],
        "timed": len(wall) - skip,
        "wall": wall[skip:],
        "set": sets[skip:],
        "solve": solves[skip:],
        "statuses": statuses[skip:],
        "fallbacks": sum(fallbacks[skip:]),
        "ctl": ctl,
        "last": last,
    }


def _predict(walls: list[float], horizons: tuple[int, ...], N: int) -> float:
    """Seconds per step at horizon ``N``, extrapolated from the steps at the smaller horizons (0 if unknown)."""
    if not walls:
        return 0.0
    if len(walls) == 1:
        return walls[0]
    n0, n1 = horizons[len(walls) - 2], horizons[len(walls) - 1]
    growth = (walls[-1] / max(walls[-2], 1e-9)) ** ((N - n1) / (n1 - n0))  # geometric in N
    return walls[-1] * max(growth, 1.0)


def _q(values: list[float], p: float) -> float:
    return float(np.percentile(values, p)) if values else float("nan")


def _ms(values: list[float]) -> str:
    """``median [q1–q3]`` in milliseconds."""
    return f"{np.median(values) * 1e3:.3g} [{_q(values, 25) * 1e3:.3g}–{_q(values, 75) * 1e3:.3g}]"


def run(cfg: Config) -> Section:
    """Closed-loop step times for every registered (formulation, solver) pair and N in HORIZONS."""
    if importlib.util.find_spec("milpreach.control.mpc") is None:
        raise Skipped("milpreach.control.mpc is not written yet")
    from milpreach.control.mpc import available_formulations

    pairs = available_formulations()
    if not pairs:
        raise Skipped("no (formulation, solver) pair is registered in milpreach.control")
    paper = paper_table2()
    horizons = HORIZONS if cfg.mode == "full" else HORIZONS[:2] if cfg.mode == "quick" else HORIZONS[:1]
    notes = [
        f"eps = {EPS}; up to {cfg.mpc_steps} timed closed-loop steps per row on the NNDM plant (w ~ U[-eps, eps]) "
        "after one warm-up step (fewer when a row's time budget is spent); times per step in ms: median [q1–q3]; "
        "infeasible and fallback counts are over the timed steps; a row with 0 timed steps shows its warm-up step",
        "set = StepResult.set_time (reach: one evaluation of R_1..R_N at the solution; tube: linearization, LQR and "
        "mRPI set); solve = StepResult.solve_time (reach: every IPOPT iteration evaluates the sets too); "
        "wall = the whole MPC.solve call. setup = building the controller (CasADi graph, HiGHS model), once",
        "registered pairs: " + ", ".join(f"{f}/{s}" for f, s in pairs),
    ]
    missing = sorted({(f, s) for (_, f, s) in TARGETS} - set(pairs))
    if missing:
        notes.append("not registered yet (no row, target not measured): " + ", ".join(f"{f}/{s}" for f, s in missing))
    rows: list[tuple[Any, ...]] = []
    targets = []
    # seconds one (system, pair, N) row may take; slower rows time fewer steps, larger N are skipped
    row_budget = {"full": 15.0, "quick": 4.0}.get(cfg.mode, 1.0)
    for name in ("pendulum", "dubins_car"):
        try:
            sysm, x0, planner = _system(name, cfg.seed)
        except Exception as exc:
            notes.append(f"{name}: shipped system unavailable ({type(exc).__name__}: {exc}); skipped")
            continue
        for formulation, solver in pairs:
            walls: list[float] = []  # median step time of each horizon run so far
            for N in horizons:
                predicted = _predict(walls, horizons, N)
                steps = cfg.mpc_steps
                if predicted > row_budget:
                    if cfg.mode != "full" or predicted > _ONE_STEP_CAP * row_budget:
                        notes.append(
                            f"{name} {formulation}/{solver} N={N}: not run (a step is predicted to take "
                            f"{predicted:.3g} s from the smaller horizons, over the {row_budget:g} s budget of a row)"
                        )
                        break
                    # the issue asks for N = 1, 3, 5: one step measured beats a prediction
                    notes.append(
                        f"{name} {formulation}/{solver} N={N}: one step only (predicted {predicted:.3g} s per step, "
                        f"over the {row_budget:g} s budget of a row); its row shows that step"
                    )
                    steps = 0
                try:
                    ep = _episode(sysm, x0, planner, formulation, solver, N, steps, cfg.seed, row_budget)
                except Exception as exc:
                    notes.append(f"{name} {formulation}/{solver} N={N}: failed ({type(exc).__name__}: {exc})")
                    continue
                env = _PAPER_ENV[name]
                paper_set = paper.get((env, formulation, "set_time_mean")) if N == 1 else None
                paper_solve = paper.get((env, formulation, "solve_time_mean")) if N == 1 else None
                wall = float(np.median(ep["wall"]))
                walls.append(wall)
                infeasible = sum("infeasible" in s for s in ep["statuses"])
                rows.append(
                    (
                        name,
                        formulation,
                        solver,
                        N,
                        ep["timed"],
                        _ms(ep["set"]),
                        _ms(ep["solve"]),
                        wall * 1e3,
                        _q(ep["wall"], 25) * 1e3,
                        _q(ep["wall"], 75) * 1e3,
                        ep["first"] * 1e3,
                        ep["setup"] * 1e3,
                        infeasible,
                        ep["fallbacks"],
                        None if paper_set is None else paper_set * 1e3,
                        None if paper_solve is None else paper_solve * 1e3,
                        None if paper_set is None or paper_solve is None else (paper_set + paper_solve) / wall,
                    )
                )
                limit = TARGETS.get((name, formulation, solver))
                if N == 1 and limit is not None:
                    t = Target(
                        f"MPC step {formulation}/{solver}, {name}, N = 1",
                        wall * 1e3,
                        limit * 1e3,
                        "ms",
                        note="median wall-clock of MPC.solve (sets + solve)",
                    )
                    if t.met is False:
                        ctl, (xl, rl) = ep["ctl"], ep["last"]
                        calls = int(min(20, max(3, 0.5 / max(wall, 1e-6))))
                        prof = profile_top(partial(ctl.solve, xl, rl), calls=calls)
                        t = replace(t, profile=tuple(prof))
                    targets.append(t)
    # baseline: the non-robust `naive` formulation with the same solver and horizon
    naive = {(r[0], r[2], r[3]): r[7] for r in rows if r[1] == "naive"}
    rows = [(*r, None if (r[0], r[2], r[3]) not in naive else r[7] / naive[(r[0], r[2], r[3])]) for r in rows]
    table = Table(
        "MPC step time (ms per step)",
        (
            "system",
            "formulation",
            "solver",
            "N",
            "timed steps",
            "set",
            "solve",
            "wall median",
            "wall q1",
            "wall q3",
            "first step",
            "setup",
            "infeasible steps",
            "fallback steps",
            "paper set (mean)",
            "paper solve (mean)",
            "paper total / ours wall",
            "wall / naive",
        ),
        tuple(rows),
        "Paper: Table 2 of Cheng, Hu, Liu (Julia, N = 1, eps = 0.1, their machine); shown for scale only — a "
        "different machine and language, so that column is indicative, not a same-run ratio. Baseline: the naive "
        "formulation (disturbance ignored) with the same solver and N, timed in the same run.",
    )
    return Section("mpc", "MPC step time", tables=(table,), targets=tuple(targets), notes=tuple(notes))
