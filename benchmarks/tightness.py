"""Tightness section: how much larger each relaxed reach box is than the exact hull, per step.

For k = 1..N the volume ratio ``vol(R_k) / vol(exact hull of x_k)`` (1 is exact) of the
ibp, per-step, recursion and unrolled boxes, on the shipped models (eps = 1.0, as in the
exact section, whose hulls are reused when it ran first) and on random networks of the
same shapes (eps = 0.1). The per-coordinate mean width ratio ``ratio^(1/n_x)`` is shown too.
"""

from __future__ import annotations

import importlib.util
from typing import Any

from benchmarks._config import Config
from benchmarks._models import Case, cached_exact, cases, remember_exact
from benchmarks._report import Section, Skipped, Table
from milpreach.bounds.reach import REACH_METHODS, reach

__all__ = ["RELAXED", "run", "volume_ratios"]

RELAXED = ("ibp", "per-step", "recursion", "unrolled")
EPS_SHIPPED = 1.0
EPS_RANDOM = 0.1


def volume_ratios(relaxed: Any, exact: Any) -> list[float | None]:
    """``vol(relaxed.boxes[k]) / vol(exact.boxes[k])`` per step; None where the hull is flat."""
    out: list[float | None] = []
    for R, E in zip(relaxed.boxes, exact.boxes, strict=False):
        v = E.volume()
        out.append(R.volume() / v if v > 0 else None)
    return out


def _exact(case: Case, horizon: int, eps: float, time_limit: float) -> Any:
    hit = cached_exact(case, horizon, eps)
    if hit is not None:
        return hit, True
    r = reach(case.dyn, case.x0, case.controls(horizon), eps, method="exact", bounds="crown", time_limit=time_limit)
    remember_exact(case, horizon, eps, r)
    return r, False


def _available() -> list[str]:
    found = []
    for m in RELAXED:
        if m == "unrolled" and importlib.util.find_spec("milpreach.bounds.unrolled") is None:
            continue
        if m in REACH_METHODS:
            found.append(m)
    return found


def run(cfg: Config) -> Section:
    """Volume ratios relaxed / exact for k = 1..max(cfg.horizons)."""
    if importlib.util.find_spec("milpreach.analysis.exact") is None:
        raise Skipped("milpreach.analysis.exact (reach(method='exact')) is not written yet")
    methods = _available()
    N = max(cfg.horizons)
    shipped, notes = cases()
    randoms, _ = cases(random_only=True)
    notes = list(notes)
    missing = sorted(set(RELAXED) - set(methods))
    if missing:
        notes.append(f"not available yet: {', '.join(missing)}")
    runs = [(c, EPS_SHIPPED) for c in shipped if c.source == "shipped"] + [(c, EPS_RANDOM) for c in randoms]
    rows = []
    for case, eps in runs:
        ex, reused = _exact(case, N, eps, cfg.milp_time_limit)
        closed = bool(ex.info.get("exact", False))
        if not closed:
            notes.append(
                f"{case.name} ({case.source}) eps={eps}: not every exact MILP closed; its boxes are dual-bound outer "
                "boxes, so the ratios below are lower bounds on the true ratios"
            )
        if reused:
            notes.append(f"{case.name} ({case.source}) eps={eps}: exact hull reused from the exact section")
        relaxed = {m: reach(case.dyn, case.x0, case.controls(N), eps, method=m) for m in methods}
        ratios = {m: volume_ratios(r, ex) for m, r in relaxed.items()}
        for m, r in relaxed.items():
            # invariant 1 of the design: the exact hull lies inside every relaxed box
            bad = [k + 1 for k, (R, E) in enumerate(zip(r.boxes, ex.boxes, strict=True)) if not R.contains_box(E, 1e-7)]
            if bad:
                notes.append(f"{case.name} ({case.source}): the {m} box does NOT contain the exact hull at k={bad}")
        n = case.dyn.state_dim
        for k in range(N):
            cells = []
            for m in methods:
                ratio = ratios[m][k]
                cells += [ratio, None if ratio is None else ratio ** (1.0 / n)]
            rows.append((case.name, case.source, eps, k + 1, closed, *cells))
    cols: tuple[str, ...] = ("system", "network", "eps", "k", "exact closed")
    for m in methods:
        cols += (f"{m} vol ratio", f"{m} width ratio")
    table = Table(
        "Volume of each relaxed box R_k over the exact hull of x_k (1 = exact)",
        cols,
        tuple(rows),
        "width ratio = vol ratio^(1/n_x), the mean factor per coordinate. x0 is a point, u_k = nominal ± eps.",
    )
    summary = []
    for case, eps in runs:
        sel = [r for r in rows if r[0] == case.name and r[1] == case.source]
        last = sel[-1]
        parts = []
        for i, m in enumerate(methods):
            v = last[5 + 2 * i]
            parts.append(f"{m} {v:.3g}" if v is not None else f"{m} —")
        summary.append(f"{case.name} ({case.source}, eps={eps}) at k={N}: " + ", ".join(parts))
    return Section(
        "tightness",
        "Tightness: relaxed boxes vs the exact hull",
        tables=(table,),
        notes=tuple(notes + summary),
    )
