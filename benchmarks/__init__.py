"""milpreach benchmarks: speed and tightness against peers, measured side by side in one run.

``python -m benchmarks [--quick] [--only SECTION]`` runs the sections below and writes
``results.md`` and ``results.json`` (and the scaling PNGs) in this directory.
"""

from __future__ import annotations

import importlib
import os
import time
import traceback
from collections.abc import Callable, Sequence
from dataclasses import replace
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from benchmarks._config import Config
from benchmarks._report import Section, Skipped, machine_info, versions, write_results

__all__ = ["SECTIONS", "Config", "Section", "Skipped", "main_run", "run_section", "run_sections"]


#: section name -> (module, title). Each module has ``run(cfg: Config) -> Section``.
SECTIONS: dict[str, tuple[str, str]] = {
    "bounds": ("benchmarks.bounds", "Bounds: CROWN and the recursion"),
    "exact": ("benchmarks.exact", "Exact hulls: milpreach vs OMLT + Pyomo"),
    "tightness": ("benchmarks.tightness", "Tightness: relaxed boxes vs the exact hull"),
    "mpc": ("benchmarks.mpc", "MPC step time"),
    "scaling": ("benchmarks.scaling", "Scaling"),
    "reach_step": ("benchmarks.reach_step", "Reach step scaling"),
    "qp": ("benchmarks.qp", "Small dense QPs: hand-written paths vs DAQP, HiGHS, Clarabel"),
    "bab": ("benchmarks.bab", "Branch and bound on plain networks"),
    "vnnlib": ("benchmarks.vnnlib", "VNN-LIB properties: bab vs MILP"),
    "step_peers": ("benchmarks.step_peers", "MPC step: cell search vs MIQP solvers"),
}


def run_section(name: str, cfg: Config) -> Section:
    """Run one section; a missing dependency gives ``skipped``, a crash ``failed`` (with the error).

    Parameters
    ----------
    name : str
        A key of :data:`SECTIONS`.
    cfg : Config
    """
    if name not in SECTIONS:
        raise ValueError(f"`name` must be one of {sorted(SECTIONS)}; got {name!r}.")
    module, title = SECTIONS[name]
    load = _load()
    started = datetime.now(timezone.utc).isoformat(timespec="seconds")
    start = time.perf_counter()
    try:
        fn: Callable[[Config], Section] = importlib.import_module(module).run
        section = fn(cfg)
    except Skipped as why:
        section = Section(name, title, status="skipped", reason=str(why))
    except Exception as exc:
        # Keep going with the other sections, and keep the evidence: a failed benchmark is a result.
        # the innermost frames of the project's own code say where it broke
        frames = [
            f
            for f in traceback.extract_tb(exc.__traceback__)
            if "/milpreach/" in f.filename or "/benchmarks/" in f.filename
        ]
        where = " <- ".join(
            f"{f.filename.rsplit('/', 2)[-2]}/{f.filename.rsplit('/', 1)[-1]}:{f.lineno} {f.name}"
            for f in reversed(frames[-4:])
        )
        tb = [where] if where else traceback.format_exception(exc)[-3:]
        section = Section(
            name,
            title,
            status="failed",
            reason=f"{type(exc).__name__}: {exc}",
            notes=("where (innermost first): " + " | ".join(t.strip() for t in tb),),
        )
    return replace(section, seconds=time.perf_counter() - start, load=load, started=started)


def _load() -> float | None:
    """The 1-minute load average: how busy the shared machine was when a section started."""
    try:
        return os.getloadavg()[0]
    except OSError:
        return None


def run_sections(names: Sequence[str], cfg: Config, progress: Callable[[str], Any] | None = None) -> list[Section]:
    """Run the named sections in order (see :func:`run_section`)."""
    out = []
    for name in names:
        if progress is not None:
            progress(f"[benchmarks] {name} ...")
        section = run_section(name, cfg)
        if progress is not None:
            progress(
                f"[benchmarks] {name}: {section.status} in {section.seconds:.1f} s"
                + (f" ({section.reason})" if section.reason else "")
            )
        out.append(section)
    return out


def main_run(cfg: Config, only: Sequence[str] | None = None, progress: Callable[[str], Any] | None = print) -> Path:
    """Run the sections (all, or ``only``), write the results in ``cfg.out_dir``; return results.md's path.

    With ``only``, the other sections of an existing ``results.json`` are kept.
    """
    names = list(only) if only else list(SECTIONS)
    machine = machine_info()  # at the start: the code state measured, not the one after the run
    start = time.perf_counter()
    sections = run_sections(names, cfg, progress)
    meta = {
        "mode": cfg.mode,
        "quick": cfg.mode == "quick",
        "finished": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "seconds": time.perf_counter() - start,
        "machine": machine,
        "versions": versions(),
        "config": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(cfg).items()},
    }
    _, md = write_results(Path(cfg.out_dir), meta, sections, merge=bool(only))
    return md
