"""``run_all``: every experiment of the paper's Section 5 from one call, and its result.

Runs the sweeps through an executor, the feedback experiment in-process, then writes the
tables, figures and ``runs.json`` and checks the paper's qualitative claims.
"""

from __future__ import annotations

import time
from concurrent.futures import Executor
from dataclasses import asdict, dataclass, field
from os import PathLike
from pathlib import Path
from typing import Any

from milpreach import systems
from milpreach.control.mpc import MPC
from milpreach.control.problem import RobustTracking
from milpreach.core.errors import ValidationError
from milpreach.experiments.config import EXACT, ReproductionConfig, full_config, quick_config
from milpreach.experiments.feedback import FeedbackReach, feedback_experiment
from milpreach.experiments.metrics import Row, aggregate
from milpreach.experiments.report import (
    Check,
    check_qualitative,
    episode_record,
    feedback_record,
    load_paper_tables,
    summary_table,
    table_rows,
    write_figures,
    write_runs_json,
    write_table,
)
from milpreach.experiments.runner import EpisodeResult, default_executor, machine_info, make_jobs, run_jobs

__all__ = ["ReproductionResult", "exact_available", "run_all", "run_feedback"]


@dataclass(frozen=True, eq=False)
class ReproductionResult:
    """Everything one reproduction produced.

    Attributes
    ----------
    config : ReproductionConfig
        The settings actually run (``exact`` removed when it was not available).
    episodes : tuple of EpisodeResult
        Every episode, in job order.
    rows : tuple of Row
        The aggregated table cells.
    feedback : (FeedbackReach, FeedbackReach) or None
        The feedback experiment, with and without ``G_k``.
    checks : tuple of Check
        The paper's qualitative claims evaluated on our numbers.
    files : tuple of Path
        Everything written under ``out_dir``.
    out_dir : Path
    wall_time : float
        Seconds for the whole reproduction.
    exact : str or None
        Why the ``exact`` controller was left out, or None when it ran.
    machine : dict
        Versions and machine facts (also in ``runs.json``).
    """

    config: ReproductionConfig
    episodes: tuple[EpisodeResult, ...]
    rows: tuple[Row, ...]
    feedback: tuple[FeedbackReach, FeedbackReach] | None
    checks: tuple[Check, ...]
    files: tuple[Path, ...]
    out_dir: Path
    wall_time: float
    exact: str | None = None
    machine: dict[str, Any] = field(default_factory=dict)

    @property
    def passed(self) -> bool:
        """True when every qualitative claim holds on our results."""
        return all(c.passed for c in self.checks)

    @property
    def failed_episodes(self) -> int:
        """Episodes that raised (reported in the tables and ``runs.json``)."""
        return sum(not e.ok for e in self.episodes)

    def summary(self) -> str:
        """A text report for the terminal: every table cell, the claim checks, the files and the time."""
        head = [
            f"milpreach reproduction ({self.config.name}): {len(self.episodes)} episodes in {self.wall_time:.1f} s"
            + (f", {self.failed_episodes} failed" if self.failed_episodes else ""),
        ]
        if self.exact is not None:
            head.append(f"exact/highs left out: {self.exact}")
        tail = ["", f"wrote {len(self.files)} files to {self.out_dir}"]
        return "\n".join([*head, "", summary_table(self.rows, self.checks), *tail])


def exact_available() -> str | None:
    """None when ``MPC(prob, "exact", "highs")`` constructs on the pendulum; otherwise why not."""
    try:
        pend = systems.pendulum()
        prob = RobustTracking(pend.dyn, Q=pend.Q, R=pend.R, Qf=pend.Qf, X=pend.X, U=pend.U, eps=0.1, horizon=1)
        MPC(prob, formulation=EXACT.formulation, solver=EXACT.solver)
    except Exception as exc:  # any failure means "not available": report it, run the rest
        return f"{type(exc).__name__}: {exc}"
    return None


def run_feedback(config: ReproductionConfig) -> tuple[FeedbackReach, FeedbackReach]:
    """The DubinsCar feedback experiment of ``config.feedback`` on the shipped NNDM."""
    fb = config.feedback
    car = systems.dubins_car()
    return feedback_experiment(car.dyn, fb.x0, fb.nominal_control, fb.steps, fb.eps, fb.lqr_q, fb.lqr_r)


def _tables(out_dir: Path, config: ReproductionConfig, rows: tuple[Row, ...]) -> list[Path]:
    paper = load_paper_tables()
    t1 = [r for r in rows if r.sweep.startswith("table1")]
    selections = {
        "table1": t1,
        "table2": [r for r in t1 if r.eps == config.timing_eps],
        "table3": [r for r in rows if r.sweep in ("table3", "table3-edge")],
        "horizon": [r for r in rows if r.sweep.startswith("horizon")],
        "mismatch": [r for r in rows if r.sweep.startswith("mismatch")],
    }
    files: list[Path] = []
    for name, sel in selections.items():
        files.extend(write_table(out_dir, name, table_rows(name, sel, paper)))
    return files


def run_all(
    out_dir: str | PathLike[str],
    quick: bool = False,
    workers: int | None = None,
    executor: Executor | None = None,
    progress: bool = True,
    config: ReproductionConfig | None = None,
) -> ReproductionResult:
    """Run every experiment of the paper's Section 5 and write the results to ``out_dir``.

    Parameters
    ----------
    out_dir : path
        Created if needed. Receives ``table1/2/3.{md,csv}``, ``horizon.{md,csv}``,
        ``mismatch.{md,csv}``, ``runs.json`` and the ``*.png`` figures.
    quick : bool
        :func:`~milpreach.experiments.config.quick_config` (a few episodes per setting,
        the same code path) instead of the paper's protocol.
    workers : int, optional
        Processes of the default process pool (all cores when None; 1 runs serially).
        Ignored when ``executor`` is given.
    executor : concurrent.futures.Executor, optional
        Where episodes run, e.g. a Dask ``client.get_executor()``; the numbers do not
        depend on it.
    progress : bool
        tqdm progress bars, one per sweep.
    config : ReproductionConfig, optional
        Explicit settings (overrides ``quick``).

    Returns
    -------
    ReproductionResult
    """
    start = time.perf_counter()
    if config is None:
        config = quick_config() if quick else full_config()
    elif not isinstance(config, ReproductionConfig):
        raise ValidationError(f"`config` must be a ReproductionConfig or None; got {type(config).__name__}.")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    uses_exact = any(EXACT in s.methods for s in config.sweeps)
    exact_reason = exact_available() if uses_exact else None
    if exact_reason is not None:
        config = config.without(EXACT)
    jobs = [job for sweep in config.sweeps for job in make_jobs(sweep)]
    feedback = run_feedback(config)
    if executor is None:
        with default_executor(workers) as pool:
            episodes = run_jobs(jobs, pool, progress=progress)
    else:
        episodes = run_jobs(jobs, executor, progress=progress)
    rows = aggregate(episodes)
    checks = check_qualitative(rows, feedback)
    files = _tables(out, config, rows)
    files.extend(write_figures(out, episodes, rows, feedback, trajectory_eps=config.trajectory_eps))
    wall = time.perf_counter() - start
    machine = machine_info()
    payload = {
        "config": asdict(config),
        "exact_left_out": exact_reason,
        "wall_time": wall,
        "machine": machine,
        "rows": [asdict(r) for r in rows],
        "checks": [asdict(c) for c in checks],
        "feedback": {"with_feedback": feedback_record(feedback[0]), "without_feedback": feedback_record(feedback[1])},
        "episodes": [episode_record(e) for e in episodes],
    }
    files.append(write_runs_json(out / "runs.json", payload))
    return ReproductionResult(
        config=config,
        episodes=tuple(episodes),
        rows=rows,
        feedback=feedback,
        checks=checks,
        files=tuple(files),
        out_dir=out,
        wall_time=time.perf_counter() - start,
        exact=exact_reason,
        machine=machine,
    )
