"""The values a benchmark section returns, and the Markdown and JSON they are written to.

A section is a list of tables (named columns, one row per measured case), the issue's
targets checked against the measurements, notes, plots, and a status: ``ok``, ``skipped``
(a dependency is missing; the reason says which) or ``failed`` (the error is kept).
"""

from __future__ import annotations

import json
import math
import os
import platform
import subprocess
import sys
from dataclasses import dataclass, field
from datetime import datetime, timezone
from importlib import metadata
from pathlib import Path
from typing import Any

__all__ = [
    "TIMING_COLUMNS",
    "Section",
    "Skipped",
    "Table",
    "Target",
    "fmt",
    "machine_info",
    "read_json",
    "render_markdown",
    "timing_cells",
    "versions",
    "write_results",
]

Cell = str | int | float | bool | None


class Skipped(Exception):
    """Raised by a section whose dependency is missing; the message is the reason."""


@dataclass(frozen=True)
class Table:
    """A results table: ``rows[i][j]`` is the value of ``columns[j]`` in case ``i``."""

    title: str
    columns: tuple[str, ...]
    rows: tuple[tuple[Cell, ...], ...]
    note: str = ""

    def __post_init__(self) -> None:
        for i, row in enumerate(self.rows):
            if len(row) != len(self.columns):
                raise ValueError(
                    f"table {self.title!r}: row {i} has {len(row)} cells; expected {len(self.columns)} "
                    f"(columns {self.columns})."
                )

    def as_dict(self) -> dict[str, Any]:
        """JSON form: title, columns, note and each row as a column -> value mapping."""
        return {
            "title": self.title,
            "columns": list(self.columns),
            "note": self.note,
            "rows": [dict(zip(self.columns, row, strict=True)) for row in self.rows],
        }


@dataclass(frozen=True)
class Target:
    """One target of the issue checked against its measurement.

    ``kind`` is ``"max"`` (the value must be at most ``limit``, e.g. a time) or ``"min"``
    (at least, e.g. a throughput or a speedup). ``off_by`` is how far the value is from the
    limit as a factor (> 1 means missed by that factor); ``profile`` lists the functions
    dominating the time when a target is missed.
    """

    name: str
    value: float | None
    limit: float
    unit: str
    kind: str = "max"
    note: str = ""
    profile: tuple[dict[str, Any], ...] = ()

    @property
    def met(self) -> bool | None:
        """True or False; None when there is no (countable) measurement."""
        if self.value is None or not math.isfinite(self.value):
            return None
        return self.value <= self.limit if self.kind == "max" else self.value >= self.limit

    @property
    def off_by(self) -> float | None:
        """The factor between value and limit, oriented so that > 1 is a miss."""
        if self.value is None or not math.isfinite(self.value) or self.value <= 0:
            return None
        return self.value / self.limit if self.kind == "max" else self.limit / self.value

    def as_dict(self) -> dict[str, Any]:
        """JSON form, with ``met`` and ``off_by`` evaluated."""
        return {
            "name": self.name,
            "value": self.value,
            "limit": self.limit,
            "unit": self.unit,
            "kind": self.kind,
            "met": self.met,
            "off_by": self.off_by,
            "note": self.note,
            "profile": list(self.profile),
        }


@dataclass(frozen=True)
class Section:
    """What one benchmark section found."""

    name: str
    title: str
    status: str = "ok"
    reason: str = ""
    tables: tuple[Table, ...] = ()
    targets: tuple[Target, ...] = ()
    notes: tuple[str, ...] = ()
    plots: tuple[str, ...] = ()
    seconds: float = 0.0
    load: float | None = None
    started: str = field(default_factory=lambda: datetime.now(timezone.utc).isoformat(timespec="seconds"))

    def as_dict(self) -> dict[str, Any]:
        """JSON form."""
        return {
            "name": self.name,
            "title": self.title,
            "status": self.status,
            "reason": self.reason,
            "started": self.started,
            "seconds": self.seconds,
            "load": self.load,
            "notes": list(self.notes),
            "plots": list(self.plots),
            "targets": [t.as_dict() for t in self.targets],
            "tables": [t.as_dict() for t in self.tables],
        }


TIMING_COLUMNS = ("median", "q1", "q3", "min", "max", "repeats×calls")


def timing_cells(t: Any, scale: float = 1e6) -> tuple[Cell, ...]:
    """The cells of :data:`TIMING_COLUMNS` for a :class:`~benchmarks._timing.Timing`.

    ``scale`` converts seconds to the table's unit (1e6: µs, 1e3: ms, 1: s).
    """
    return (t.median * scale, t.q1 * scale, t.q3 * scale, t.min * scale, t.max * scale, f"{t.repeats}×{t.number}")


# ---------------------------------------------------------------------- environment
def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _git_commit() -> str | None:
    try:
        out = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"],
            capture_output=True,
            text=True,
            check=True,
            cwd=Path(__file__).resolve().parent,
        )
    except (OSError, subprocess.CalledProcessError):
        return None
    return out.stdout.strip() or None


def _git_dirty() -> list[str] | None:
    """Package files with uncommitted changes when the run started (the code measured is not HEAD's)."""
    try:
        out = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=all", "--", "milpreach"],
            capture_output=True,
            text=True,
            check=True,
            cwd=Path(__file__).resolve().parent,
        )
    except (OSError, subprocess.CalledProcessError):
        return None
    return [line[3:] for line in out.stdout.splitlines() if line.strip()]


def machine_info() -> dict[str, Any]:
    """CPU model, logical cores (total and usable by this process), OS, Python, threads."""
    try:
        usable: int | None = len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        usable = os.cpu_count()
    info: dict[str, Any] = {
        "cpu": _cpu_model(),
        "cores": os.cpu_count(),
        "cores_usable": usable,
        "platform": platform.platform(),
        "python": sys.version.split()[0],
        "git_commit": _git_commit(),
        "git_dirty": _git_dirty(),
    }
    from benchmarks._torch_crown import THREADS

    info["torch_threads"] = THREADS  # what the torch baselines are run with
    return info


_PACKAGES = ("milpreach", "numpy", "scipy", "torch", "highspy", "pyomo", "omlt", "casadi", "cvxpy", "auto_LiRPA")


def versions() -> dict[str, str | None]:
    """Installed versions of the packages the benchmarks touch (None when not installed)."""
    out: dict[str, str | None] = {}
    for name in _PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    return out


# ---------------------------------------------------------------------- rendering
def fmt(value: Cell) -> str:
    """A table cell: floats with 3-4 significant digits, None as an em dash."""
    if value is None:
        return "—"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, float):
        if not math.isfinite(value):
            return str(value)
        if value == 0.0:
            return "0"
        mag = abs(value)
        if mag >= 1e5 or mag < 1e-3:
            return f"{value:.3g}"
        if mag >= 100:
            return f"{value:.0f}"
        return f"{value:.3g}"
    return str(value).replace("|", "\\|")


def _md_table(table: Table) -> list[str]:
    lines = [f"**{table.title}**", ""]
    lines.append("| " + " | ".join(table.columns) + " |")
    lines.append("|" + "|".join("---" for _ in table.columns) + "|")
    lines.extend("| " + " | ".join(fmt(c) for c in row) + " |" for row in table.rows)
    if table.note:
        lines.extend(["", table.note])
    lines.append("")
    return lines


def _target_line(t: Target) -> str:
    rel = "<=" if t.kind == "max" else ">="
    if t.met is None:
        verdict = "not measured"
    elif t.met:
        verdict = "**met**"
    else:
        verdict = f"**missed by {t.off_by:.2f}×**"
    value = "—" if t.value is None else fmt(float(t.value))
    line = f"- {t.name}: {value} {t.unit} (target {rel} {fmt(t.limit)} {t.unit}) — {verdict}"
    if t.note:
        line += f". {t.note}"
    if t.met is False and t.profile:
        top = t.profile[0]
        line += f". Most own time: `{top['function']}`, {top['tottime_s'] * 1e3:.3g} ms per call (profile below)"
    return line


def _md_profile(t: Target) -> list[str]:
    lines = [
        "",
        f"  Profile of *{t.name}* (per call; top functions by own time):",
        "",
        "  | function | calls | own time (µs) | cumulative (µs) |",
        "  |---|---|---|---|",
    ]
    for row in t.profile:
        lines.append(
            f"  | `{row['function']}` | {row['ncalls']:.0f} | {row['tottime_s'] * 1e6:.1f} | "
            f"{row['cumtime_s'] * 1e6:.1f} |"
        )
    lines.append("")
    return lines


def render_markdown(meta: dict[str, Any], sections: list[dict[str, Any]]) -> str:
    """The results page from the JSON form of a run (``meta`` and its sections)."""
    m = meta["machine"]
    lines = [
        "# milpreach benchmarks",
        "",
        f"Generated by `python -m benchmarks{' --quick' if meta.get('quick') else ''}` on {meta['finished']}"
        f" ({meta['mode']} mode, {meta['seconds']:.0f} s).",
        "",
        f"- machine: {m['cpu']}, {m['cores']} logical cores ({m['cores_usable']} usable), {m['platform']}",
        f"- python {m['python']}, git commit {m.get('git_commit') or 'unknown'}"
        + (f" (uncommitted changes in {', '.join(m['git_dirty'])})" if m.get("git_dirty") else "")
        + ", "
        f"torch baselines on {m.get('torch_threads', '—')} thread(s)",
        "- versions: " + ", ".join(f"{k} {v or 'not installed'}" for k, v in meta["versions"].items()),
        "",
        "The machine is shared and noisy. Every time is the median of repeated runs with its spread "
        "(IQR = first–third quartile, and min/max); compare the **ratios**, which are measured against "
        "a baseline timed round-robin with the figure in the same run.",
        "",
    ]
    summary = [t for s in sections for t in s["targets"]]
    if summary:
        lines.extend(["## Targets", ""])
        for t in summary:
            fields = {k: t[k] for k in ("name", "value", "limit", "unit", "kind", "note")}
            lines.append(_target_line(Target(**fields, profile=tuple(t["profile"]))))
        lines.append("")
    for s in sections:
        lines.extend([f"## {s['title']}", ""])
        load = "" if s.get("load") is None else f", load average {s['load']:.1f} at start"
        lines.append(f"Section `{s['name']}`: {s['status']}, {s['seconds']:.1f} s, started {s['started']}{load}.")
        if s["reason"]:
            lines.append(f"{'Skipped' if s['status'] == 'skipped' else 'Reason'}: {s['reason']}")
        lines.append("")
        for note in s["notes"]:
            lines.append(f"- {note}")
        if s["notes"]:
            lines.append("")
        for t in s["tables"]:
            lines.extend(
                _md_table(
                    Table(t["title"], tuple(t["columns"]), tuple(tuple(r.values()) for r in t["rows"]), t["note"])
                )
            )
        for t in s["targets"]:
            if t["met"] is False and t["profile"]:
                target = Target(
                    **{k: t[k] for k in ("name", "value", "limit", "unit", "kind", "note")}, profile=tuple(t["profile"])
                )
                lines.extend(_md_profile(target))
        for plot in s["plots"]:
            lines.extend([f"![{plot}]({plot})", ""])
    return "\n".join(lines).rstrip() + "\n"


def read_json(path: Path) -> dict[str, Any] | None:
    """A previous results.json, or None when there is none (or it cannot be read)."""
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def write_results(out_dir: Path, meta: dict[str, Any], sections: list[Section], merge: bool) -> tuple[Path, Path]:
    """Write ``results.json`` and ``results.md`` in ``out_dir``.

    With ``merge``, sections of a previous ``results.json`` that were not rerun are kept
    (each keeps its own start time), so ``--only SECTION`` updates one section in place.
    """
    out_dir.mkdir(parents=True, exist_ok=True)
    json_path, md_path = out_dir / "results.json", out_dir / "results.md"
    new = [s.as_dict() for s in sections]
    merged = new
    if merge:
        old = read_json(json_path)
        if old is not None:
            rerun = {s["name"] for s in new}
            order = [s["name"] for s in old.get("sections", [])]
            by_name = {s["name"]: s for s in old.get("sections", [])} | {s["name"]: s for s in new}
            merged = [by_name[n] for n in order if n in by_name]
            merged += [s for s in new if s["name"] not in order]
            if rerun != set(by_name):
                meta = {**meta, "merged_from": old.get("meta", {}).get("finished")}
    payload = {"meta": meta, "sections": merged}
    json_path.write_text(json.dumps(payload, indent=1, default=float) + "\n")
    md_path.write_text(render_markdown(meta, merged))
    return json_path, md_path
