"""Aggregation of episodes into table cells and per-step curves.

Pure functions of :class:`~milpreach.experiments.runner.EpisodeResult` values: no solver,
no file, so they are tested on synthetic episodes.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np

from milpreach.core.validation import FloatArray, readonly
from milpreach.experiments.runner import EpisodeResult

__all__ = ["AreaCurve", "Row", "aggregate", "area_curves", "group"]


@dataclass(frozen=True)
class Row:
    """One table cell: every episode of one (sweep, eps, method, solver, horizon, plant).

    Averages are over episodes (each episode's per-step average first, as in the paper's
    "average per-step cost"); times are over every step of every episode.

    Attributes
    ----------
    sweep, env, method, solver, plant : str
    eps : float
    horizon : int
    episodes : int
        Episodes run.
    failed_episodes : int
        Episodes that raised (their message is in ``runs.json``); excluded from the averages.
    steps : int
        Steps of the successful episodes, summed.
    cost, cost_std, error, error_std : float
        Mean and standard deviation over episodes of the per-step averages.
    violations : int
        Visited states outside ``X``, summed over episodes.
    violating_episodes : int
        Episodes with at least one violation.
    infeasible_steps : int
        Steps whose optimization was infeasible, summed over episodes.
    fallback_steps : int
        Steps that applied the fallback control for any reason (infeasible included).
    set_time, set_time_std, solve_time, solve_time_std : float
        Seconds per step: mean and standard deviation.
    set_area : float
        Mean set area per step (NaN for methods without sets).
    solve_time_median : float
        Median seconds per step in the solver (robust to the rare step that runs to the
        solver's iteration limit, which dominates a 20-step mean).
    iterations : float
        Mean solver iterations per step (NaN when the solver reports none).
    iteration_limit_steps : int
        Steps whose IPOPT solve stopped at its iteration limit, summed over episodes.
    boundary_margin : float
        Closest approach of any visited state to the boundary of ``X`` (the smallest
        :attr:`EpisodeResult.boundary_margin`; negative once a state left ``X``).
    """

    sweep: str
    env: str
    eps: float
    method: str
    solver: str
    horizon: int
    plant: str
    episodes: int
    failed_episodes: int
    steps: int
    cost: float
    cost_std: float
    error: float
    error_std: float
    violations: int
    violating_episodes: int
    infeasible_steps: int
    fallback_steps: int
    set_time: float
    set_time_std: float
    solve_time: float
    solve_time_std: float
    set_area: float
    solve_time_median: float = float("nan")
    iterations: float = float("nan")
    iteration_limit_steps: int = 0
    boundary_margin: float = float("nan")

    @property
    def label(self) -> str:
        """``"formulation/solver"``."""
        return f"{self.method}/{self.solver}"


def _key(r: EpisodeResult) -> tuple[str, str, float, str, str, int, str]:
    return r.job.key


def group(results: Iterable[EpisodeResult]) -> dict[tuple[str, str, float, str, str, int, str], list[EpisodeResult]]:
    """Episodes by table cell ``(sweep, env, eps, formulation, solver, horizon, plant)``, in first-seen order."""
    cells: dict[tuple[str, str, float, str, str, int, str], list[EpisodeResult]] = {}
    for r in results:
        cells.setdefault(_key(r), []).append(r)
    return cells


def _mean_std(values: Sequence[float] | FloatArray) -> tuple[float, float]:
    a = np.asarray(values, dtype=np.float64)
    a = a[np.isfinite(a)]
    if a.size == 0:
        return float("nan"), float("nan")
    return float(a.mean()), float(a.std())


def _concat(parts: list[FloatArray]) -> FloatArray:
    return np.concatenate(parts) if parts else np.zeros(0)


def aggregate(results: Iterable[EpisodeResult]) -> tuple[Row, ...]:
    """One :class:`Row` per table cell, in the order the cells first appear."""
    rows = []
    for (sweep, env, eps, method, solver, horizon, plant), eps_results in group(results).items():
        good = [r for r in eps_results if r.ok]
        cost = _mean_std([r.cost for r in good])
        error = _mean_std([r.tracking_error for r in good])
        set_time = _mean_std(_concat([r.set_time for r in good]))
        solve_time = _mean_std(_concat([r.solve_time for r in good]))
        area = _mean_std(_concat([r.set_area for r in good]))
        solve_all = _concat([r.solve_time for r in good])
        solve_all = solve_all[np.isfinite(solve_all)]
        iterations = _mean_std(_concat([r.solver_iterations for r in good]))
        margins = np.array([r.boundary_margin for r in good], dtype=np.float64)
        margins = margins[np.isfinite(margins)]
        rows.append(
            Row(
                sweep=sweep,
                env=env,
                eps=eps,
                method=method,
                solver=solver,
                horizon=horizon,
                plant=plant,
                episodes=len(eps_results),
                failed_episodes=len(eps_results) - len(good),
                steps=int(sum(r.stage_cost.size for r in good)),
                cost=cost[0],
                cost_std=cost[1],
                error=error[0],
                error_std=error[1],
                violations=int(sum(r.violations for r in eps_results)),
                violating_episodes=int(sum(r.violations > 0 for r in eps_results)),
                infeasible_steps=int(sum(r.infeasible_steps for r in eps_results)),
                fallback_steps=int(sum(r.fallback_steps for r in eps_results)),
                set_time=set_time[0],
                set_time_std=set_time[1],
                solve_time=solve_time[0],
                solve_time_std=solve_time[1],
                set_area=area[0],
                solve_time_median=float(np.median(solve_all)) if solve_all.size else float("nan"),
                iterations=iterations[0],
                iteration_limit_steps=int(sum(r.iteration_limit_steps for r in good)),
                boundary_margin=float(margins.min()) if margins.size else float("nan"),
            )
        )
    return tuple(rows)


@dataclass(frozen=True, eq=False)
class AreaCurve:
    """Set area per step of one table cell: mean and standard deviation over episodes.

    Attributes
    ----------
    key : tuple
        The cell ``(sweep, env, eps, formulation, solver, horizon, plant)``.
    mean, std : ndarray, shape ``(steps,)``
        Over the episodes that reached each step (NaN where none had a set).
    """

    key: tuple[str, str, float, str, str, int, str]
    mean: FloatArray
    std: FloatArray


def area_curves(results: Iterable[EpisodeResult]) -> tuple[AreaCurve, ...]:
    """Per-step set-area curves of every cell whose method has sets."""
    curves = []
    for key, cell in group(results).items():
        good = [r.set_area for r in cell if r.ok and r.set_area.size and np.isfinite(r.set_area).any()]
        if not good:
            continue
        n = max(a.size for a in good)
        A = np.full((len(good), n), np.nan)
        for i, a in enumerate(good):
            A[i, : a.size] = a
        counts = np.isfinite(A).sum(axis=0)
        filled = np.where(np.isfinite(A), A, 0.0)
        mean = np.where(counts > 0, filled.sum(axis=0) / np.maximum(counts, 1), np.nan)
        sq = np.where(np.isfinite(A), (A - mean) ** 2, 0.0)
        std = np.where(counts > 0, np.sqrt(sq.sum(axis=0) / np.maximum(counts, 1)), np.nan)
        curves.append(AreaCurve(key, readonly(mean), readonly(std)))
    return tuple(curves)
