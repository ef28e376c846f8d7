"""The paper's Section 5 reproduced: Tables 1-3, the set-area, trajectory and feedback figures, and extensions.

``run_all(out_dir, quick=False, workers=None, executor=None)`` runs everything (episodes
through any ``concurrent.futures.Executor``) and writes tables, figures and ``runs.json``.
"""

from milpreach.experiments.config import (
    EXACT,
    NAIVE,
    REACH,
    TUBE,
    FeedbackConfig,
    Method,
    ReproductionConfig,
    SweepConfig,
    full_config,
    quick_config,
)
from milpreach.experiments.feedback import FeedbackReach, closed_loop_reach, closed_loop_step, lqr_gain
from milpreach.experiments.metrics import Row, aggregate
from milpreach.experiments.report import Check, check_qualitative, load_paper_tables
from milpreach.experiments.reproduce import ReproductionResult, exact_available, run_all
from milpreach.experiments.runner import (
    EpisodeResult,
    Job,
    SerialExecutor,
    boundary_margin,
    episode_tasks,
    make_jobs,
    run_episode,
    run_jobs,
)

__all__ = [
    "EXACT",
    "NAIVE",
    "REACH",
    "TUBE",
    "Check",
    "EpisodeResult",
    "FeedbackConfig",
    "FeedbackReach",
    "Job",
    "Method",
    "ReproductionConfig",
    "ReproductionResult",
    "Row",
    "SerialExecutor",
    "SweepConfig",
    "aggregate",
    "boundary_margin",
    "check_qualitative",
    "closed_loop_reach",
    "closed_loop_step",
    "episode_tasks",
    "exact_available",
    "full_config",
    "load_paper_tables",
    "lqr_gain",
    "make_jobs",
    "quick_config",
    "run_all",
    "run_episode",
    "run_jobs",
]
