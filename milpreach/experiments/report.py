"""Tables (Markdown and CSV, beside the paper's numbers), ``runs.json``, figures and the claim checks.

Everything here reads finished results; nothing runs a controller.
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass, is_dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from milpreach.experiments.feedback import FeedbackReach
from milpreach.experiments.metrics import AreaCurve, Row, area_curves
from milpreach.experiments.runner import EpisodeResult

__all__ = [
    "BASE_COLUMNS",
    "Check",
    "check_qualitative",
    "growth_acceleration",
    "load_paper_tables",
    "summary_table",
    "table_rows",
    "write_figures",
    "write_runs_json",
    "write_table",
]

#: Columns every table CSV starts with.
BASE_COLUMNS = (
    "env",
    "eps",
    "method",
    "solver",
    "horizon",
    "cost",
    "error",
    "violations",
    "infeasible_steps",
    "set_time",
    "solve_time",
)

PaperKey = tuple[int, str, float, str, str]


def load_paper_tables(path: str | Path | None = None) -> dict[PaperKey, float]:
    """The paper's Tables 1-3 as ``{(table, env, eps, method, metric): value}``.

    Parameters
    ----------
    path : path, optional
        A CSV with columns ``table, env, eps, method, metric, value``; default: the copy
        shipped with the package (times are in seconds, from the paper's Julia runs).
    """
    if path is None:
        text = resources.files("milpreach.experiments").joinpath("paper_tables.csv").read_text()
    else:
        text = Path(path).read_text()
    out: dict[PaperKey, float] = {}
    for rec in csv.DictReader(text.splitlines()):
        key = (int(rec["table"]), rec["env"], float(rec["eps"]), rec["method"], rec["metric"])
        out[key] = float(rec["value"])
    return out


# ---------------------------------------------------------------------- tables
def _paper(paper: Mapping[PaperKey, float], table: int, row: Row, metric: str) -> float:
    # The paper ran N = 1 on the NNDM itself; other horizons and plants have no paper number.
    if row.horizon != 1 or row.plant != "nndm":
        return float("nan")
    return paper.get((table, row.env, row.eps, row.method, metric), float("nan"))


def table_rows(table: str, rows: Sequence[Row], paper: Mapping[PaperKey, float]) -> list[dict[str, Any]]:
    """The records of one output table, each a dict whose keys are the CSV columns.

    Parameters
    ----------
    table : {"table1", "table2", "table3", "horizon", "mismatch"}
        ``table1``: sweeps ``table1-*``; ``table2``: the same sweeps at the timing eps
        (pass only those rows); ``table3``: sweep ``table3``; ``horizon``/``mismatch``:
        the extension sweeps.
    rows : sequence of Row
        The aggregated cells belonging to the table.
    paper : mapping
        From :func:`load_paper_tables`.
    """
    out = []
    number = {"table1": 1, "table2": 2, "table3": 3}.get(table)
    for r in rows:
        rec: dict[str, Any] = {
            "env": r.env,
            "eps": r.eps,
            "method": r.method,
            "solver": r.solver,
            "horizon": r.horizon,
            "cost": r.cost,
            "error": r.error,
            "violations": r.violations,
            "infeasible_steps": r.infeasible_steps,
            "set_time": r.set_time,
            "solve_time": r.solve_time,
        }
        rec.update(
            {
                "plant": r.plant,
                "episodes": r.episodes,
                "failed_episodes": r.failed_episodes,
                "fallback_steps": r.fallback_steps,
                "violating_episodes": r.violating_episodes,
                "cost_std": r.cost_std,
                "error_std": r.error_std,
                "set_time_std": r.set_time_std,
                "solve_time_std": r.solve_time_std,
                "set_area": r.set_area,
                "sweep": r.sweep,
                "solve_time_median": r.solve_time_median,
                "iterations": r.iterations,
                "iteration_limit_steps": r.iteration_limit_steps,
                "boundary_margin": r.boundary_margin,
            }
        )
        if number in (1, 3):
            rec["paper_cost"] = _paper(paper, number, r, "cost")
            rec["paper_error"] = _paper(paper, number, r, "error")
        elif number == 2:
            # the sets of reach are evaluated inside its solve; the sum compares like with like
            rec["step_time"] = r.set_time + r.solve_time
            for metric in ("set_time_mean", "set_time_std", "solve_time_mean", "solve_time_std"):
                rec[f"paper_{metric}"] = _paper(paper, 2, r, metric)
        out.append(rec)
    return out


def _fmt(value: Any, digits: int = 3) -> str:
    if isinstance(value, float):
        if not math.isfinite(value):
            return "—"
        if value != 0 and abs(value) < 10 ** (-digits):
            return f"{value:.2e}"
        return f"{value:.{digits}f}"
    return str(value)


_MD_COLUMNS: dict[str, tuple[tuple[str, str, int], ...]] = {
    "table1": (
        ("env", "env", 0),
        ("eps", "eps", 3),
        ("method", "method", 0),
        ("solver", "solver", 0),
        ("episodes", "episodes", 0),
        ("cost", "cost", 3),
        ("paper_cost", "paper cost", 2),
        ("error", "error", 3),
        ("paper_error", "paper error", 2),
        ("violations", "violations", 0),
        ("infeasible_steps", "infeasible steps", 0),
        ("fallback_steps", "fallback steps", 0),
        ("set_area", "mean set area", 4),
    ),
    "table2": (
        ("env", "env", 0),
        ("method", "method", 0),
        ("solver", "solver", 0),
        ("set_time", "set time mean (s)", 4),
        ("set_time_std", "set time std", 4),
        ("paper_set_time_mean", "paper set mean", 3),
        ("paper_set_time_std", "paper set std", 3),
        ("solve_time", "solve time mean (s)", 4),
        ("solve_time_std", "solve time std", 4),
        ("paper_solve_time_mean", "paper solve mean", 3),
        ("paper_solve_time_std", "paper solve std", 3),
        ("solve_time_median", "solve time median (s)", 4),
        ("iterations", "solver iterations per step", 2),
        ("iteration_limit_steps", "steps at IPOPT's iteration limit", 0),
        ("step_time", "set + solve mean (s)", 4),
    ),
    "table3": (
        ("sweep", "tasks", 0),
        ("eps", "eps", 3),
        ("method", "method", 0),
        ("solver", "solver", 0),
        ("episodes", "episodes", 0),
        ("cost", "cost", 3),
        ("paper_cost", "paper cost", 3),
        ("error", "error", 3),
        ("paper_error", "paper error", 2),
        ("violations", "violations", 0),
        ("violating_episodes", "episodes with violations", 0),
        ("infeasible_steps", "infeasible steps", 0),
        ("fallback_steps", "fallback steps", 0),
        ("boundary_margin", "closest approach to the boundary of X", 4),
    ),
    "horizon": (
        ("env", "env", 0),
        ("eps", "eps", 3),
        ("method", "method", 0),
        ("solver", "solver", 0),
        ("horizon", "N", 0),
        ("episodes", "episodes", 0),
        ("cost", "cost", 3),
        ("error", "error", 3),
        ("violations", "violations", 0),
        ("infeasible_steps", "infeasible steps", 0),
        ("fallback_steps", "fallback steps", 0),
        ("solve_time", "solve time (s)", 4),
    ),
    "mismatch": (
        ("env", "env", 0),
        ("eps", "eps", 3),
        ("method", "method", 0),
        ("solver", "solver", 0),
        ("plant", "plant", 0),
        ("episodes", "episodes", 0),
        ("cost", "cost", 3),
        ("error", "error", 3),
        ("violations", "violations", 0),
        ("infeasible_steps", "infeasible steps", 0),
        ("fallback_steps", "fallback steps", 0),
    ),
}

_TITLES = {
    "table1": "Table 1: average per-step cost and error, tube vs reach (+ exact), N = 1",
    "table2": "Table 2: time per step for the sets and the solver",
    "table3": "Table 3: DubinsCar near the constraint p_y <= 1, naive vs reach (+ exact)",
    "horizon": "Horizon study: reach (IPOPT) and exact (HiGHS) for N = 1, 3, 5",
    "mismatch": "Model mismatch: the same controllers on the RobotZoo ODE (RK4) instead of the NNDM",
}

_NOTES = {
    "table1": (
        "Averages over episodes of each episode's per-step average; the paper's numbers beside ours. "
        "Fallback steps applied the controller's documented fallback control (the solver gave no checked "
        "solution); infeasible steps are the subset proven infeasible."
    ),
    "table2": (
        "Seconds per step on this machine (Python, CasADi/IPOPT, HiGHS); the paper's times are from its Julia "
        "implementation. Tube set time: linearization, LQR gain and the mRPI set; reach set time: one evaluation "
        "of the recursion at the solution (the solver evaluates the same sets, as CasADi expressions, inside "
        "its solve time). Both are wall-clock `time.perf_counter` around the same calls. A step that runs "
        "to IPOPT's iteration limit costs about 50 ordinary steps, so the mean follows how many such steps "
        "a sweep hit (last column); the median does not."
    ),
    "table3": (
        "Violations: visited states outside X, summed over episodes. The paper reports no violation counts. "
        "Closest approach: the smallest distance of a visited state x_1..x_T to the boundary of X over the "
        "episodes (negative: outside). Tasks `table3` are the reading of the paper's task (start and target "
        "p_y in [0.85, 0.95]); `table3-edge` (ours) are the same starts, target p_x and perturbations with "
        "every target moved onto the boundary p_y = 1."
    ),
    "horizon": "Not in the paper (its N = 1); the same tasks and seeds for every N.",
    "mismatch": (
        "Not in the paper; plant 'true' integrates the ground-truth ODE with RK4 while the controller keeps "
        "the NNDM. Same tasks and perturbation seeds on both plants."
    ),
}


#: Significant digits of the floats in the CSV tables. Costs and errors are averages of
#: closed loops whose every step IPOPT or HiGHS solved to a relative tolerance of about
#: 1e-8; digits beyond these are solver noise, not a difference between methods
#: (``runs.json`` keeps every per-step value at full precision).
CSV_DIGITS = 6


def _csv_value(v: Any) -> Any:
    if isinstance(v, float):
        return f"{v:.{CSV_DIGITS}g}" if math.isfinite(v) else ""
    return v


def write_table(out_dir: Path, table: str, records: Sequence[Mapping[str, Any]]) -> tuple[Path, Path]:
    """Write ``<table>.csv`` (every column) and ``<table>.md`` (the readable subset).

    CSV floats carry :data:`CSV_DIGITS` significant digits.

    Returns
    -------
    (csv_path, md_path)
    """
    out_dir.mkdir(parents=True, exist_ok=True)
    csv_path, md_path = out_dir / f"{table}.csv", out_dir / f"{table}.md"
    columns = list(BASE_COLUMNS)
    for rec in records:
        columns.extend(k for k in rec if k not in columns)
    with csv_path.open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=columns)
        writer.writeheader()
        for rec in records:
            writer.writerow({k: _csv_value(v) for k, v in rec.items()})
    md_cols = _MD_COLUMNS[table]
    lines = [f"# {_TITLES[table]}", "", _NOTES[table], ""]
    lines.append("| " + " | ".join(title for _, title, _ in md_cols) + " |")
    lines.append("|" + "|".join("---" for _ in md_cols) + "|")
    for rec in records:
        lines.append("| " + " | ".join(_fmt(rec.get(key, float("nan")), d) for key, _, d in md_cols) + " |")
    if not records:
        lines.append("| " + " | ".join("—" for _ in md_cols) + " |")
    md_path.write_text("\n".join(lines) + "\n")
    return csv_path, md_path


# ---------------------------------------------------------------------- claims
@dataclass(frozen=True)
class Check:
    """One of the paper's qualitative claims, evaluated on our numbers.

    Attributes
    ----------
    name : str
        What is claimed, e.g. ``"table1/pendulum/eps=0.1: reach cost <= tube cost"``.
    passed : bool
        Whether our results support the claim (False also when a needed result is missing).
    detail : str
        The numbers the verdict rests on.
    """

    name: str
    passed: bool
    detail: str


def _find(rows: Sequence[Row], sweep_prefix: str, env: str | None, eps: float, method: str) -> Row | None:
    for r in rows:
        if (
            r.sweep.startswith(sweep_prefix)
            and (env is None or r.env == env)
            and r.eps == eps
            and r.method == method
            and r.horizon == 1
            and r.plant == "nndm"
        ):
            return r
    return None


def _valid(r: Row | None) -> bool:
    return r is not None and r.episodes > r.failed_episodes


#: Relative tolerance of "<=" between two methods. When no constraint binds, two
#: formulations solve the same step problem and differ only where IPOPT stopped at a limit
#: (status "feasible") at slightly different points: averages then agree to ~1e-5. Closer
#: than this is reported as a tie, which the paper's "<=" claims include.
TIE_RTOL = 1e-4


def _describe(r: Row, attr: str, label: str) -> str:
    value = getattr(r, attr)
    text = f"{label} {value:.4g}"
    if r.fallback_steps:
        text += f" ({r.fallback_steps}/{r.steps} steps fell back)"
    return text


def _compare(name: str, ours: Row | None, base: Row | None, attr: str, ours_label: str, base_label: str) -> Check:
    if not (_valid(ours) and _valid(base)):
        return Check(name, False, f"missing result: {ours_label}={ours is not None}, {base_label}={base is not None}")
    assert ours is not None and base is not None
    a, b = float(getattr(ours, attr)), float(getattr(base, attr))
    detail = f"{_describe(ours, attr, ours_label)} vs {_describe(base, attr, base_label)}"
    if not (math.isfinite(a) and math.isfinite(b)):
        return Check(name, False, detail + " (no value to compare)")
    tie = math.isclose(a, b, rel_tol=TIE_RTOL, abs_tol=1e-12)
    if tie:
        rel = (a - b) / max(abs(a), abs(b)) if a != b else 0.0
        detail += f" (tie: relative difference {rel:+.1e})"
    return Check(name, bool(a <= b or tie), detail)


def growth_acceleration(areas: np.ndarray) -> float:
    """Per-step area growth over the last third of the horizon divided by that over the middle third.

    Below 1 the growth decelerates (the set converges, as for a stable closed loop); above 1
    it accelerates (the paper's "grows exponentially"). Needs at least 6 steps.
    """
    a = np.asarray(areas, dtype=np.float64)
    n = a.size
    if n < 6:
        return float("nan")
    i1, i2 = n // 3, (2 * n) // 3
    middle = (a[i2] - a[i1]) / (i2 - i1)
    last = (a[-1] - a[i2]) / (n - 1 - i2)
    if middle <= 0:
        return float("inf") if last > 0 else 0.0
    return float(last / middle)


def _table3_checks(rows: Sequence[Row], sweep: str) -> list[Check]:
    """Table 3's claims on one task set: no reach violation, some naive ones, reach cost <= naive."""
    checks: list[Check] = []
    for eps in sorted({r.eps for r in rows}, reverse=True):
        reach, naive = _find(rows, sweep, None, eps, "reach"), _find(rows, sweep, None, eps, "naive")
        tag = f"{sweep}/eps={eps:g}"
        if _valid(reach):
            assert reach is not None
            checks.append(
                Check(
                    f"{tag}: reach has no violation",
                    reach.violations == 0,
                    f"{reach.violations} violations in {reach.episodes} episodes",
                )
            )
        else:
            checks.append(Check(f"{tag}: reach has no violation", False, "missing result"))
        if _valid(naive):
            assert naive is not None
            checks.append(
                Check(
                    f"{tag}: naive violates the constraint",
                    naive.violations > 0,
                    f"{naive.violations} violations in {naive.episodes} episodes; closest approach to the "
                    f"boundary of X {naive.boundary_margin:.3g}",
                )
            )
        else:
            checks.append(Check(f"{tag}: naive violates the constraint", False, "missing result"))
        checks.append(_compare(f"{tag}: reach cost <= naive cost", reach, naive, "cost", "reach", "naive"))
    return checks


def check_qualitative(results: Any, feedback: tuple[FeedbackReach, FeedbackReach] | None = None) -> tuple[Check, ...]:
    r"""Evaluate the paper's qualitative claims on our results, each passed or failed with its numbers.

    Claims: reach cost and error <= tube in every Table 1 cell; reach set area below the
    tube set area (Fig. 4); reach faster than tube for sets and solver (Table 2); no
    violation with reach, some with naive, and a reach cost no higher than naive's near
    the constraint (Table 3, on the paper's task set ``table3`` and on ``table3-edge``, whose
    targets lie on the boundary; a task set that was not run gives no check); the reachable
    set bounded with feedback and growing without (Fig. 6). "Bounded" is read as: both
    linear-bound systems :math:`\overline W_x + \overline W_u G_k` and
    :math:`\underline W_x + \underline W_u G_k` are Schur stable (the Remark's condition)
    and the area growth decelerates (:func:`growth_acceleration` < 1); "grows" as: the growth accelerates (> 1) and ends
    above the feedback set.

    Parameters
    ----------
    results : ReproductionResult or sequence of Row
        Anything with ``.rows`` (and ``.feedback``), or the rows themselves.
    feedback : (with_feedback, without_feedback), optional
        Taken from ``results.feedback`` when omitted.

    Returns
    -------
    tuple of Check
        A claim whose result is missing is reported as failed, never skipped silently.
    """
    rows: Sequence[Row] = tuple(results.rows) if hasattr(results, "rows") else tuple(results)
    if feedback is None:
        feedback = getattr(results, "feedback", None)
    checks: list[Check] = []
    t1 = [r for r in rows if r.sweep.startswith("table1") and r.horizon == 1 and r.plant == "nndm"]
    cells = sorted({(r.env, r.eps) for r in t1}, key=lambda c: (c[0], -c[1]))
    for env, eps in cells:
        tube, reach = _find(rows, "table1", env, eps, "tube"), _find(rows, "table1", env, eps, "reach")
        tag = f"table1/{env}/eps={eps:g}"
        checks.append(_compare(f"{tag}: reach cost <= tube cost", reach, tube, "cost", "reach", "tube"))
        checks.append(_compare(f"{tag}: reach error <= tube error", reach, tube, "error", "reach", "tube"))
        checks.append(_compare(f"{tag}: reach set area <= tube set area", reach, tube, "set_area", "reach", "tube"))
    timing = sorted({(r.env, r.eps) for r in t1 if math.isclose(r.eps, 0.1)})
    for env, eps in timing:
        tube, reach = _find(rows, "table1", env, eps, "tube"), _find(rows, "table1", env, eps, "reach")
        tag = f"table2/{env}/eps={eps:g}"
        checks.append(_compare(f"{tag}: reach set time <= tube set time", reach, tube, "set_time", "reach", "tube"))
        checks.append(
            _compare(f"{tag}: reach solve time <= tube solve time", reach, tube, "solve_time", "reach", "tube")
        )
    for sweep in ("table3", "table3-edge"):
        checks.extend(_table3_checks([r for r in rows if r.sweep == sweep], sweep))
    if feedback is not None:
        with_fb, without = feedback
        a_fb, a_no = with_fb.areas(), without.areas()
        acc_fb, acc_no = growth_acceleration(a_fb), growth_acceleration(a_no)
        rho = float(np.nanmax(np.maximum(with_fb.spectral_radius_upper, with_fb.spectral_radius_lower)))
        checks.append(
            Check(
                f"feedback: reachable set bounded with G_k over {with_fb.steps} steps",
                bool(acc_fb < 1.0 and rho < 1.0),
                f"growth rate last/middle third {acc_fb:.3g} (< 1: decelerating); both bound systems stable, "
                f"max spectral radius {rho:.4f} (< 1); area {a_fb[0]:.3g} -> {a_fb[-1]:.3g}",
            )
        )
        checks.append(
            Check(
                f"feedback: reachable set grows without G_k over {without.steps} steps",
                bool(acc_no > 1.0 and a_no[-1] > a_fb[-1]),
                f"growth rate last/middle third {acc_no:.3g} (> 1: accelerating); final area {a_no[-1]:.3g} "
                f"without vs {a_fb[-1]:.3g} with feedback (x{a_no[-1] / a_fb[-1]:.3g})",
            )
        )
    else:
        checks.append(Check("feedback: reachable set bounded with G_k, growing without", False, "missing result"))
    return tuple(checks)


# ---------------------------------------------------------------------- summary
def summary_table(rows: Sequence[Row], checks: Sequence[Check] = ()) -> str:
    """A plain-text table of every cell, then the claim checks (for the CLI)."""
    head = (
        f"{'sweep':<18} {'env':<9} {'eps':>6} {'method':<13} {'N':>2} {'plant':<5} {'ep':>3} {'cost':>8} "
        f"{'error':>7} {'viol':>5} {'infeas':>6} {'fallbk':>6} {'set s':>8} {'solve s':>8}"
    )
    lines = [head, "-" * len(head)]
    for r in rows:
        lines.append(
            f"{r.sweep:<18} {r.env:<9} {r.eps:>6g} {r.label:<13} {r.horizon:>2} {r.plant:<5} {r.episodes:>3} "
            f"{_fmt(r.cost, 3):>8} {_fmt(r.error, 3):>7} {r.violations:>5} {r.infeasible_steps:>6} "
            f"{r.fallback_steps:>6} {_fmt(r.set_time, 4):>8} {_fmt(r.solve_time, 4):>8}"
            + (f"  ({r.failed_episodes} failed)" if r.failed_episodes else "")
        )
    if checks:
        passed = sum(c.passed for c in checks)
        lines += ["", f"paper's qualitative claims: {passed}/{len(checks)} hold on our results"]
        lines += [f"  [{'pass' if c.passed else 'FAIL'}] {c.name}: {c.detail}" for c in checks]
    return "\n".join(lines)


# ---------------------------------------------------------------------- runs.json
def _jsonable(value: Any) -> Any:
    """Plain JSON values: arrays to lists, NaN and infinities to null, dataclasses to dicts."""
    if isinstance(value, np.ndarray):
        return _jsonable(value.tolist())
    if isinstance(value, (float, np.floating)):
        v = float(value)
        return v if math.isfinite(v) else None
    if isinstance(value, (np.integer,)):
        return int(value)
    if isinstance(value, (np.bool_,)):
        return bool(value)
    if is_dataclass(value) and not isinstance(value, type):
        return _jsonable(asdict(value))
    if isinstance(value, Mapping):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    return value


def episode_record(r: EpisodeResult) -> dict[str, Any]:
    """One episode for ``runs.json``: its settings, summary and per-step arrays."""
    return {
        "job": asdict(r.job),
        "ok": r.ok,
        "error": r.error,
        "cost": r.cost,
        "tracking_error": r.tracking_error,
        "violations": r.violations,
        "infeasible_steps": r.infeasible_steps,
        "fallback_steps": r.fallback_steps,
        "wall_time": r.wall_time,
        "cpu_time": r.cpu_time,
        "boundary_margin": r.boundary_margin,
        "iteration_limit_steps": r.iteration_limit_steps,
        "per_step": {
            "states": r.states,
            "controls": r.controls,
            "references": r.references,
            "stage_cost": r.stage_cost,
            "stage_error": r.stage_error,
            "set_time": r.set_time,
            "solve_time": r.solve_time,
            "set_area": r.set_area,
            "set_lower": r.set_lower,
            "set_upper": r.set_upper,
            "status": list(r.status),
            "fallback_reason": list(r.fallback_reason),
            "solver_iterations": r.solver_iterations,
        },
    }


def feedback_record(reach: FeedbackReach) -> dict[str, Any]:
    """The feedback experiment's arrays for ``runs.json``."""
    return {
        "eps": reach.eps,
        "feedback": reach.feedback,
        "nominal_states": reach.nominal_states,
        "nominal_controls": reach.nominal_controls,
        "gains": reach.gains,
        "lower": reach.lower,
        "upper": reach.upper,
        "areas": reach.areas(),
        "spectral_radius_upper": reach.spectral_radius_upper,
        "spectral_radius_lower": reach.spectral_radius_lower,
    }


def write_runs_json(path: Path, payload: Mapping[str, Any]) -> Path:
    """Write ``payload`` as strict JSON (NaN as null) to ``path``."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(_jsonable(payload), allow_nan=False, separators=(",", ":")))
    return path


# ---------------------------------------------------------------------- figures
_COLORS = {"tube": "tab:orange", "reach": "tab:blue", "exact": "tab:green", "naive": "tab:red"}
# Methods often apply the same controls (no constraint binds); distinct dashes keep both visible.
_STYLES = {"tube": "--", "reach": "-", "exact": ":", "naive": "-."}
_STATE_NAMES = {"pendulum": ("θ (rad)", "θ̇ (rad/s)"), "dubins": ("p_x", "p_y")}


def _figure(rows: int, cols: int, width: float = 4.0, height: float = 3.2) -> Any:
    # A bare Figure renders with the Agg canvas and never touches pyplot's global state.
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width * cols, height * rows), layout="constrained")
    axes = fig.subplots(rows, cols, squeeze=False)
    return fig, axes


def _episode(
    results: Iterable[EpisodeResult], sweep: str, eps: float, method: str, episode: int
) -> EpisodeResult | None:
    for r in results:
        j = r.job
        if j.sweep == sweep and j.eps == eps and j.formulation == method and j.episode == episode and j.horizon == 1:
            return r if r.ok else None
    return None


def _methods(results: Iterable[EpisodeResult], sweep: str) -> list[str]:
    seen: list[str] = []
    for r in results:
        if r.job.sweep == sweep and r.job.formulation not in seen:
            seen.append(r.job.formulation)
    return seen


def figure_set_areas(path: Path, curves: Sequence[AreaCurve]) -> Path | None:
    """Mean ± std set area per step, reach vs tube, one panel per (env, eps) of Table 1."""
    cells = sorted({(c.key[1], c.key[2]) for c in curves if c.key[0].startswith("table1")}, key=lambda c: (c[0], -c[1]))
    if not cells:
        return None
    envs = sorted({e for e, _ in cells})
    cols = max(sum(1 for e, _ in cells if e == env) for env in envs)
    fig, axes = _figure(len(envs), cols)
    for i, env in enumerate(envs):
        eps_values = [eps for e, eps in cells if e == env]
        for j in range(cols):
            ax = axes[i][j]
            if j >= len(eps_values):
                ax.set_visible(False)
                continue
            eps = eps_values[j]
            for c in curves:
                if c.key[0].startswith("table1") and c.key[1] == env and c.key[2] == eps and c.key[5] == 1:
                    t = np.arange(1, c.mean.size + 1)
                    color = _COLORS.get(c.key[3])
                    ax.plot(t, c.mean, color=color, ls=_STYLES.get(c.key[3], "-"), label=f"{c.key[3]}/{c.key[4]}")
                    lo = np.maximum(c.mean - c.std, c.mean * 1e-3)
                    ax.fill_between(t, lo, c.mean + c.std, color=color, alpha=0.25)
            ax.set_yscale("log")
            ax.set_title(f"{env}, eps = {eps:g}")
            ax.set_xlabel("step k")
            ax.set_ylabel("set area (first two states)")
            ax.legend(fontsize=8)
    fig.savefig(path, dpi=120)
    return path


def figure_pendulum(
    path: Path, results: Sequence[EpisodeResult], sweep: str, eps: float, episode: int = 0
) -> Path | None:
    """θ, θ̇ and τ of one pendulum episode for every method, with the reference (the paper's Fig. 5)."""
    found = {m: _episode(results, sweep, eps, m, episode) for m in _methods(results, sweep)}
    runs = {m: r for m, r in found.items() if r is not None}
    if not runs:
        return None
    fig, axes = _figure(1, 3)
    ref = next(iter(runs.values()))
    t = np.arange(ref.states.shape[0])
    for m, r in runs.items():
        style = {"color": _COLORS.get(m), "ls": _STYLES.get(m, "-"), "label": m}
        axes[0][0].plot(t, r.states[:, 0], **style)
        axes[0][1].plot(t, r.states[:, 1], **style)
        axes[0][2].step(np.arange(r.controls.shape[0]), r.controls[:, 0], where="post", **style)
    axes[0][0].plot(t[1:], ref.references[:, 0], "k--", label="reference")
    axes[0][1].plot(t[1:], ref.references[:, 1], "k--", label="reference")
    for ax, name in zip(axes[0], ("θ (rad)", "θ̇ (rad/s)", "τ (applied, before w)"), strict=True):
        ax.set_xlabel("step k")
        ax.set_ylabel(name)
        ax.legend(fontsize=8)
    fig.suptitle(f"Pendulum, eps = {eps:g}, episode {episode}")
    fig.savefig(path, dpi=120)
    return path


def figure_dubins(
    path: Path,
    results: Sequence[EpisodeResult],
    sweep: str,
    eps: float,
    episodes: Sequence[int] = (0, 1, 2),
    title: str = "DubinsCar",
    ylim: tuple[float, float] = (-1.1, 1.1),
) -> Path | None:
    """Car paths in the plane, one panel per method, colored by time (the paper's Figs. 7-8).

    ``ylim`` zooms on a band of ``p_y`` (the near-constraint tasks run along ``p_y = 1``).
    """
    methods = _methods(results, sweep)
    if not methods:
        return None
    square = ylim == (-1.1, 1.1)
    fig, axes = _figure(1, len(methods), width=4.0, height=4.0 if square else 2.6)
    drawn = False
    for ax, m in zip(axes[0], methods, strict=True):
        for ep in episodes:
            r = _episode(results, sweep, eps, m, ep)
            if r is None:
                continue
            drawn = True
            xy = r.states[:, :2]
            ax.plot(xy[:, 0], xy[:, 1], color="0.6", lw=0.8)
            sc = ax.scatter(xy[:, 0], xy[:, 1], c=np.arange(xy.shape[0]), cmap="viridis", s=12)
            ax.plot(*xy[0], "ko", ms=5)
            if r.job.target is not None:
                ax.plot(r.job.target[0], r.job.target[1], "r*", ms=10)
        ax.plot([-1, 1, 1, -1, -1], [-1, -1, 1, 1, -1], "k-", lw=1)
        ax.set_xlim(-1.1, 1.1)
        ax.set_ylim(*ylim)
        if square:
            ax.set_aspect("equal")
        ax.set_title(f"{m}")
        ax.set_xlabel("p_x")
        ax.set_ylabel("p_y")
    if not drawn:
        return None
    fig.colorbar(sc, ax=axes[0].tolist(), label="step k")
    fig.suptitle(f"{title}, eps = {eps:g} (o start, * target)")
    fig.savefig(path, dpi=120)
    return path


def figure_sets(
    path: Path, results: Sequence[EpisodeResult], panels: Sequence[tuple[str, float]], episode: int = 0
) -> Path | None:
    """Reach boxes and tube sets along one trajectory, on the first two states (the paper's Fig. 3)."""
    from matplotlib.patches import Rectangle

    fig, axes = _figure(1, len(panels), width=4.5, height=4.0)
    drawn = False
    for ax, (sweep, eps) in zip(axes[0], panels, strict=True):
        for m in ("tube", "reach"):
            r = _episode(results, sweep, eps, m, episode)
            if r is None:
                continue
            drawn = True
            color = _COLORS[m]
            ax.plot(r.states[:, 0], r.states[:, 1], _STYLES[m], color=color, lw=1, label=f"{m} trajectory")
            names = _STATE_NAMES.get(r.job.env, ("x_1", "x_2"))
            ax.set_xlabel(names[0])
            ax.set_ylabel(names[1])
            for lo, hi in zip(r.set_lower, r.set_upper, strict=True):
                if np.all(np.isfinite(lo[:2])):
                    ax.add_patch(Rectangle(lo[:2], *(hi[:2] - lo[:2]), fill=False, ec=color, lw=0.6, alpha=0.7))
        ax.set_title(f"{sweep}, eps = {eps:g}")
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=8)
        ax.autoscale_view()
    if not drawn:
        return None
    fig.suptitle("sets bounding the next state: reach box R_{k+1} vs tube x̂_{k+1} + Z_k (interval hull)")
    fig.savefig(path, dpi=120)
    return path


def figure_feedback(path: Path, feedback: tuple[FeedbackReach, FeedbackReach], dt: float = 0.1) -> Path:
    """p_x, p_y bounds over time with and without G_k, and the set area (the paper's Fig. 6)."""
    with_fb, without = feedback
    fig, axes = _figure(1, 3)
    t = dt * np.arange(1, with_fb.steps + 1)
    for reach, color, label in ((without, "tab:red", "without feedback"), (with_fb, "tab:blue", "with feedback G_k")):
        for d, ax in enumerate(axes[0][:2]):
            ax.fill_between(
                t,
                reach.lower[:, d] - reach.nominal_states[1:, d],
                reach.upper[:, d] - reach.nominal_states[1:, d],
                color=color,
                alpha=0.3,
                label=label,
            )
        axes[0][2].plot(t, reach.areas(), color=color, label=label)
    for d, ax in enumerate(axes[0][:2]):
        ax.set_xlabel("time (s)")
        ax.set_ylabel(f"{('p_x', 'p_y')[d]} - nominal")
        ax.legend(fontsize=8)
    axes[0][2].set_yscale("log")
    axes[0][2].set_xlabel("time (s)")
    axes[0][2].set_ylabel("area of the (p_x, p_y) box")
    axes[0][2].legend(fontsize=8)
    fig.suptitle(f"DubinsCar reachable sets, eps = {with_fb.eps:g}, {with_fb.steps} steps")
    fig.savefig(path, dpi=120)
    return path


def figure_horizon(path: Path, rows: Sequence[Row]) -> Path | None:
    """Cost, error and solver time against the horizon N, per env and method."""
    hz = [r for r in rows if r.sweep.startswith("horizon")]
    if not hz:
        return None
    envs = sorted({r.env for r in hz})
    fig, axes = _figure(len(envs), 3)
    for i, env in enumerate(envs):
        for m in sorted({r.method for r in hz if r.env == env}):
            sel = sorted((r for r in hz if r.env == env and r.method == m), key=lambda r: r.horizon)
            N = [r.horizon for r in sel]
            for ax, attr in zip(axes[i], ("cost", "error", "solve_time"), strict=True):
                ax.plot(
                    N,
                    [getattr(r, attr) for r in sel],
                    marker="o",
                    ls=_STYLES.get(m, "-"),
                    color=_COLORS.get(m),
                    label=m,
                )
                ax.set_xlabel("horizon N")
                ax.set_ylabel(attr.replace("_", " ") + (" (s)" if attr == "solve_time" else ""))
                ax.set_title(env)
                ax.legend(fontsize=8)
        axes[i][2].set_yscale("log")
    fig.savefig(path, dpi=120)
    return path


def write_figures(
    out_dir: Path,
    results: Sequence[EpisodeResult],
    rows: Sequence[Row],
    feedback: tuple[FeedbackReach, FeedbackReach] | None,
    trajectory_eps: float = 0.1,
    set_panels: Sequence[tuple[str, float]] = (("table1-pendulum", 0.01), ("table1-dubins", 0.1)),
) -> tuple[Path, ...]:
    """Every figure whose results exist; returns the files written."""
    out_dir.mkdir(parents=True, exist_ok=True)
    written = [
        figure_set_areas(out_dir / "set_areas.png", area_curves(results)),
        figure_pendulum(out_dir / "trajectories_pendulum.png", results, "table1-pendulum", trajectory_eps),
        figure_dubins(out_dir / "trajectories_dubins.png", results, "table1-dubins", trajectory_eps),
        figure_dubins(
            out_dir / "trajectories_near_constraint.png",
            results,
            "table3",
            trajectory_eps,
            title="DubinsCar near the constraint p_y <= 1",
            ylim=(0.7, 1.05),
        ),
        figure_dubins(
            out_dir / "trajectories_near_constraint_edge.png",
            results,
            "table3-edge",
            trajectory_eps,
            title="DubinsCar, targets on the constraint p_y = 1",
            ylim=(0.7, 1.05),
        ),
        figure_sets(out_dir / "sets_along_trajectory.png", results, set_panels),
        figure_horizon(out_dir / "horizon.png", rows),
    ]
    if feedback is not None:
        written.append(figure_feedback(out_dir / "feedback_reach.png", feedback))
    return tuple(p for p in written if p is not None)
