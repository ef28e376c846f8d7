"""Run settings of the benchmarks: the full run, ``--quick``, and a tiny one for the smoke test."""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

__all__ = ["Config"]

HERE = Path(__file__).resolve().parent


@dataclass(frozen=True)
class Config:
    """How hard each section works.

    Attributes
    ----------
    mode : {"full", "quick", "tiny"}
    repeats : int
        Repeats of each fast (sub-second) timing.
    slow_repeats : int
        Repeats of each timing that takes a large fraction of a second.
    budget_s : float
        Target seconds per repeat of a fast call (sets the calls per repeat).
    batch : int
        Boxes in the batched CROWN call (the issue's 10,000).
    loop_boxes : int
        Boxes in the loop of single calls it is compared with (per-box rate).
    horizons : tuple of int
        Horizons of the exact-hull and tightness sections.
    omlt_horizons : int
        Largest horizon run through OMLT + Pyomo.
    milp_time_limit : float
        Seconds per MILP; a solve that hits it is reported, and its time does not count.
    mpc_steps : int
        MPC steps timed per (formulation, solver, horizon).
    scaling : bool
        Whether the scaling section sweeps its full grid.
    seed : int
    out_dir : Path
    """

    mode: str = "full"
    repeats: int = 25
    slow_repeats: int = 7
    budget_s: float = 0.05
    batch: int = 10_000
    loop_boxes: int = 2_000
    horizons: tuple[int, ...] = (1, 2, 3, 4, 5)
    omlt_horizons: int = 5
    milp_time_limit: float = 60.0
    mpc_steps: int = 10
    scaling: bool = True
    seed: int = 0
    out_dir: Path = HERE

    @classmethod
    def preset(cls, mode: str, out_dir: Path | None = None) -> Config:
        """The settings of ``mode``: ``full`` (< ~15 min), ``quick`` (a few minutes), ``tiny``."""
        base = cls() if out_dir is None else cls(out_dir=out_dir)
        if mode == "full":
            return base
        if mode == "quick":
            return replace(
                base,
                mode="quick",
                repeats=9,
                slow_repeats=5,
                budget_s=0.02,
                loop_boxes=500,
                horizons=(1, 2, 3),
                omlt_horizons=2,
                milp_time_limit=20.0,
                mpc_steps=4,
                scaling=False,
            )
        if mode == "tiny":
            return replace(
                base,
                mode="tiny",
                repeats=2,
                slow_repeats=2,
                budget_s=0.001,
                batch=256,
                loop_boxes=16,
                horizons=(1,),
                omlt_horizons=1,
                milp_time_limit=5.0,
                mpc_steps=1,
                scaling=False,
            )
        raise ValueError(f"`mode` must be one of 'full', 'quick', 'tiny'; got {mode!r}.")
