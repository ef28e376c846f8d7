"""Exact hulls section: ``reach(method="exact")`` against OMLT big-M + Pyomo + HiGHS.

Both compute the box hull of ``x_1..x_N`` (min and max of every coordinate by MILP), model
build included, with the same HiGHS tolerances; a time counts only when every MILP of both
closed and the optima agree to 1e-6. milpreach is run with each bound method for its big-M
constants (ibp / crown / unrolled / obbt); OMLT derives its own by interval arithmetic.
"""

from __future__ import annotations

import importlib.util
import inspect
from dataclasses import replace
from functools import partial
from typing import Any

import numpy as np

from benchmarks._config import Config
from benchmarks._models import Case, cases, remember_exact
from benchmarks._omlt import OmltHull, omlt_available, omlt_hull
from benchmarks._report import Section, Skipped, Table, Target
from benchmarks._timing import profile_top, timed_once
from milpreach.bounds.reach import ReachResult, control_boxes, reach

__all__ = ["EPS", "HIGHS_OPTIONS", "ours_exact", "run"]

#: Perturbation radius of the issue's target (one-step hull at eps = 1.0).
EPS = 1.0
#: HiGHS settings shared by both sides, so only the formulation and the pipeline differ.
GAP = 1e-9
HIGHS_OPTIONS = {"mip_feasibility_tolerance": 1e-9, "primal_feasibility_tolerance": 1e-9}
#: Two optima are the same when they agree to this, scaled by max(1, |x|).
SAME_TOL = 1e-6
BOUNDS = ("ibp", "crown", "unrolled", "obbt")
#: The row that solves every MILP with HiGHS's own MIP solver instead of milpreach's default.
MIP_VARIANT = "crown, HiGHS MIP"


def _variant(label: str) -> dict[str, Any]:
    """reach(method="exact") options of a row label: a bound method, or :data:`MIP_VARIANT`."""
    if label == MIP_VARIANT:
        return {"bounds": "crown", "milp_method": "mip"}
    return {"bounds": label}


def ours_exact(case: Case, horizon: int, label: str, time_limit: float) -> ReachResult:
    """milpreach's exact hull of ``x_1..x_horizon`` for ``case`` at :data:`EPS` (``label``: see :func:`_variant`)."""
    return reach(
        case.dyn,
        case.x0,
        case.controls(horizon),
        EPS,
        method="exact",
        time_limit=time_limit,
        mip_rel_gap=GAP,
        mip_abs_gap=GAP,
        options=HIGHS_OPTIONS,
        **_variant(label),
    )


def _has_milp_method() -> bool:
    from milpreach.analysis.exact import reach_exact

    return "milp_method" in inspect.signature(reach_exact).parameters


def _omlt(case: Case, horizon: int, time_limit: float) -> OmltHull:
    ctrl = control_boxes(case.dyn, case.controls(horizon), EPS)
    return omlt_hull(case.dyn, case.x0_box(), ctrl, time_limit=time_limit, gap=GAP, options=HIGHS_OPTIONS)


def _hull(r: ReachResult) -> tuple[np.ndarray, np.ndarray]:
    return np.stack([b.lower for b in r.boxes]), np.stack([b.upper for b in r.boxes])


def _gap(r: ReachResult, o: OmltHull) -> float:
    lo, hi = _hull(r)
    scale = np.maximum(1.0, np.maximum(np.abs(lo), np.abs(hi)))
    return float(max(np.max(np.abs(lo - o.lower) / scale), np.max(np.abs(hi - o.upper) / scale)))


def _sampled_gap(case: Case, r: ReachResult, seed: int, n: int = 20_000) -> float:
    """How far sampled trajectories come outside the hull (<= 0: all inside), scaled."""
    rng = np.random.default_rng(seed)
    dyn = case.dyn
    x = np.tile(case.x0, (n, 1))
    worst = -np.inf
    for k, R in enumerate(r.boxes):
        w = rng.uniform(-EPS, EPS, (n, dyn.control_dim))
        # extreme perturbations reach the hull's faces more often than uniform ones
        w[: n // 2] = np.sign(w[: n // 2]) * EPS
        x = dyn.step(x, np.tile(case.u, (n, 1)), w)
        worst = max(worst, float(np.max(np.maximum(R.lower - x, x - R.upper))))
        _ = k
    return worst


def _closed(r: ReachResult) -> bool:
    return bool(r.info.get("exact", False))


def _statuses(r: ReachResult) -> str:
    values, counts = np.unique(np.array([str(s) for s in r.info["status"].flat]), return_counts=True)
    return ", ".join(f"{c}×{v.split('.')[-1]}" for v, c in zip(values, counts, strict=True))


_COLS = (
    "system",
    "N",
    "implementation",
    "big-M bounds",
    "binaries",
    "B&B nodes",
    "build (s)",
    "solve (s)",
    "per MILP (ms)",
    "total (s)",
    "runs",
    "spread (s)",
    "all MILPs closed",
    "max |Δ| vs OMLT",
    "same optimum",
    "OMLT time / this",
)


def _row(
    case: Case,
    h: int,
    name: str,
    bounds: str,
    binaries: int,
    nodes: int,
    build: float,
    solve: float,
    n_milps: int,
    times: list[float],
    closed: bool,
    gap: float | None,
    omlt_total: float | None,
) -> tuple[Any, ...]:
    med = float(np.median(times))
    same = None if gap is None else gap <= SAME_TOL
    counted = closed and same is not False
    speed = omlt_total / med if (omlt_total is not None and counted) else None
    spread = f"{min(times):.3g}–{max(times):.3g}" if len(times) > 1 else "—"
    return (
        case.name,
        h,
        name,
        bounds,
        binaries,
        nodes,
        build,
        solve,
        1e3 * solve / n_milps,
        med,
        len(times),
        spread,
        closed,
        gap,
        same,
        speed,
    )


def run(cfg: Config) -> Section:
    """Exact hulls at horizons ``cfg.horizons``: milpreach (each bound method) vs OMLT."""
    if importlib.util.find_spec("milpreach.analysis.exact") is None:
        raise Skipped("milpreach.analysis.exact (reach(method='exact')) is not written yet")
    ok, why = omlt_available()
    systems, notes = cases()
    notes = list(notes)
    if not ok:
        notes.append(f"OMLT baseline unavailable ({why}); only milpreach is timed")
    notes.append(
        f"eps = {EPS}; x0 a point, nominal u fixed; both sides: HiGHS mip_rel_gap = mip_abs_gap = {GAP:g}, "
        f"feasibility tolerances {HIGHS_OPTIONS['mip_feasibility_tolerance']:g}, per-MILP time limit "
        f"{cfg.milp_time_limit:g} s; same optimum = agree to {SAME_TOL:g} (scaled by max(1, |x|))"
    )
    notes.append(
        "OMLT side: the unrolled model has one OMLT block per step; x_k is optimized over the first k blocks "
        "(later ones deactivated); its big-M constants come from OMLT's interval arithmetic. milpreach builds one "
        "encoding and relaxes the binaries of steps >= k while optimizing x_k"
    )
    notes.append(
        "HiGHS runs in this one process for both sides, so both use the same thread pool (HiGHS's scheduler is "
        "initialized once per process)"
    )
    rows: list[tuple[Any, ...]] = []
    targets: list[Target] = []
    # Per system and side: seconds spent on horizons > 1, so that the slow tail stops in time.
    budget = {"ours": 240.0 if cfg.mode == "full" else 40.0, "omlt": 120.0 if cfg.mode == "full" else 20.0}
    # The other bound methods (and HiGHS's MIP) run at every horizon within a budget each,
    # so the table compares binaries, nodes and time per MILP for horizons 1-5 (the issue).
    variant_budget = 30.0 if cfg.mode == "full" else 8.0
    extra = (MIP_VARIANT,) if _has_milp_method() else ()
    for case in systems:
        spent = {"ours": 0.0, "omlt": 0.0}
        last: dict[str, list[float]] = {"ours": [], "omlt": []}
        v_spent = dict.fromkeys((*BOUNDS, *extra), 0.0)
        v_last: dict[str, list[float]] = {b: [] for b in (*BOUNDS, *extra)}
        for h in cfg.horizons:
            repeats = cfg.slow_repeats if h == 1 else 1
            if h > 1 and not _affordable(last["ours"], spent["ours"], budget["ours"]):
                notes.append(f"{case.name} N={h}+: milpreach not run (its budget of {budget['ours']:.0f} s is spent)")
                break
            methods = tuple(
                b
                for b in (*BOUNDS, *extra)
                if b == "crown" or h == 1 or _affordable(v_last[b], v_spent[b], variant_budget)
            )
            if h > 1 and len(methods) < len(BOUNDS) + len(extra):
                dropped = sorted(set(BOUNDS + extra) - set(methods))
                notes.append(
                    f"{case.name} N={h}: not run with {', '.join(dropped)} (predicted past its budget of "
                    f"{variant_budget:.0f} s)"
                )
            run_omlt = ok and h <= cfg.omlt_horizons
            if run_omlt and h > 1 and not _affordable(last["omlt"], spent["omlt"], budget["omlt"]):
                notes.append(f"{case.name} N={h}: OMLT not run (its budget of {budget['omlt']:.0f} s is spent)")
                run_omlt = False
            o_runs: list[tuple[float, OmltHull]] = []
            ours: dict[str, list[tuple[float, ReachResult]]] = {b: [] for b in methods}
            for _ in range(repeats):  # round-robin: OMLT, then each bound method
                if run_omlt:
                    o_runs.append(timed_once(partial(_omlt, case, h, cfg.milp_time_limit)))
                for b in methods:
                    ours[b].append(timed_once(partial(ours_exact, case, h, b, cfg.milp_time_limit)))
            crown_time = float(np.median([t for t, _ in ours["crown"]]))
            if h > 1:
                spent["ours"] += crown_time
                last["ours"].append(crown_time)
                for b in methods:
                    t_b = float(np.median([t for t, _ in ours[b]]))
                    v_spent[b] += t_b
                    v_last[b].append(t_b)
            remember_exact(case, h, EPS, ours["crown"][-1][1])
            o_res = o_runs[-1][1] if o_runs else None
            o_total = None
            if o_res is not None:
                o_time = float(np.median([t for t, _ in o_runs]))
                if h > 1:
                    spent["omlt"] += o_time
                    last["omlt"].append(o_time)
                rows.append(
                    _row(
                        case,
                        h,
                        "OMLT big-M + Pyomo + appsi_highs",
                        "OMLT (interval)",
                        o_res.binaries,
                        o_res.nodes,
                        _med([o.build for _, o in o_runs]),
                        _med([o.solve for _, o in o_runs]),
                        len(o_res.statuses),
                        [t for t, _ in o_runs],
                        o_res.closed,
                        None,
                        None,
                    )
                )
                if o_res.closed:
                    o_total = o_time
                else:
                    notes.append(f"{case.name} N={h}: OMLT did not close every MILP ({sorted(set(o_res.statuses))})")
            for b, runs in ours.items():
                r = runs[-1][1]
                gap = _gap(r, o_res) if o_res is not None and o_res.closed else None
                rows.append(
                    _row(
                        case,
                        h,
                        "milpreach reach(method='exact')",
                        b,
                        r.info["encoding"].n_binaries,
                        int(r.info["nodes"].sum()),
                        _med([x.info["build_time"] for _, x in runs]),
                        _med([x.info["solve_time"] for _, x in runs]),
                        int(r.info["n_milps"]),
                        [t for t, _ in runs],
                        _closed(r),
                        gap,
                        o_total,
                    )
                )
                if not _closed(r):
                    notes.append(
                        f"{case.name} N={h} bounds={b}: milpreach MILP statuses {_statuses(r)} — not every MILP "
                        "closed, so the box rests on dual bounds and its time does not count"
                    )
                outside = _sampled_gap(case, r, cfg.seed)
                if outside > 1e-7:
                    notes.append(
                        f"**{case.name} N={h} bounds={b}: a sampled trajectory lies {outside:.3g} outside the "
                        "milpreach box — the box is NOT sound**"
                    )
            if h == 1:
                r = ours["crown"][-1][1]
                counted = o_total is not None and o_res is not None and _closed(r) and _gap(r, o_res) <= SAME_TOL
                value = o_total / crown_time if counted and o_total is not None else None
                target = Target(
                    f"one-step exact hull, {case.name}, eps = {EPS}: speedup over OMLT",
                    value,
                    20.0,
                    "×",
                    kind="min",
                    note=f"{case.source}; crown big-M bounds",
                )
                if target.met is False:
                    prof = profile_top(partial(ours_exact, case, 1, "crown", cfg.milp_time_limit), calls=3)
                    target = replace(target, profile=tuple(prof))
                targets.append(target)
    table = Table(
        "Exact hull of x_1..x_N (2·n_x·N MILPs), model build included",
        _COLS,
        tuple(rows),
        "binaries: milpreach counts only unstable neurons; OMLT creates one per ReLU (HiGHS presolve removes the "
        "stable ones). milpreach solves its condensed encoding (equality rows and stable neurons substituted; "
        "ideal-formulation rows for neurons with <= 6 input columns). build, solve, total: medians over the runs "
        "(N = 1 repeated, N > 1 once); per MILP: solve / (2 n_x N). "
        "OMLT time / this > 1: milpreach is faster. B&B nodes: the LPs of milpreach's own branch and bound (its "
        "default), or HiGHS's nodes where a MILP goes on to HiGHS's MIP solver. "
        f"'{MIP_VARIANT}': every MILP handed to HiGHS's MIP solver (milp_method='mip').",
    )
    return Section(
        "exact", "Exact hulls: milpreach vs OMLT + Pyomo", tables=(table,), targets=tuple(targets), notes=tuple(notes)
    )


def _med(values: list[float]) -> float:
    return float(np.median(values))


def _affordable(times: list[float], spent: float, budget: float) -> bool:
    """Whether the next horizon fits the budget, predicting its time from the growth so far."""
    if not times:
        return spent < budget
    growth = times[-1] / times[-2] if len(times) >= 2 and times[-2] > 0 else 4.0
    return spent + times[-1] * max(growth, 1.0) <= budget
