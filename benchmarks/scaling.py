"""Scaling section: CROWN time vs network width and depth, reach time vs horizon, CROWN
throughput vs batch size; each as a table and a PNG in the output directory.
"""

from __future__ import annotations

from collections.abc import Callable
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks._config import Config
from benchmarks._models import random_network
from benchmarks._report import Section, Table
from benchmarks._timing import Timing, interleaved
from milpreach.bounds import crown
from milpreach.bounds.reach import REACH_METHODS, reach
from milpreach.core.nndm import NNDM
from milpreach.core.sets import Box

__all__ = ["run"]

_BATCH = 200  # boxes per call in the per-box curves of the width and depth sweeps


def _boxes(n_in: int, batch: int, seed: int) -> Box:
    rng = np.random.default_rng(seed)
    c = rng.uniform(-1, 1, (batch, n_in))
    return Box(c - 0.25, c + 0.25)


def _sweep_net(cfg: Config, nets: list[tuple[int, Any]], label: str) -> tuple[list[tuple[Any, ...]], dict[str, list]]:
    from benchmarks._torch_crown import TorchCROWN

    rows: list[tuple[Any, ...]] = []
    curves: dict[str, list[float]] = {
        "single (µs)": [],
        "per box in a batch of 200 (µs)": [],
        "torch per box (µs)": [],
    }
    for x, net in nets:
        one = Box.linf(np.zeros(net.n_in), 0.25)
        batch = _boxes(net.n_in, _BATCH, cfg.seed)
        tc = TorchCROWN(net)
        lo, hi = batch.lower.copy(), batch.upper.copy()
        t = interleaved(
            {
                "single": partial(crown, net, one),
                "batch": partial(crown, net, batch),
                "torch": partial(tc.crown, lo, hi),
            },
            max(3, cfg.repeats // 5),
            cfg.budget_s,
        )
        s, b, tt = t["single"].median * 1e6, t["batch"].median * 1e6 / _BATCH, t["torch"].median * 1e6 / _BATCH
        curves["single (µs)"].append(s)
        curves["per box in a batch of 200 (µs)"].append(b)
        curves["torch per box (µs)"].append(tt)
        rows.append(
            (label, x, "-".join(map(str, net.widths)), s, t["single"].q1 * 1e6, t["single"].q3 * 1e6, b, tt, tt / b)
        )
    return rows, curves


def _plot(
    path: Path, xs: list[Any], curves: dict[str, list[float]], xlabel: str, ylabel: str, title: str, logx: bool = False
) -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 3.8), dpi=110)
    for name, ys in curves.items():
        ax.plot(xs, ys, marker="o", label=name)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.set_yscale("log")
    if logx:
        ax.set_xscale("log")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path.name


def run(cfg: Config) -> Section:
    """Four sweeps; the full grid with ``cfg.scaling``, a short one otherwise."""
    full = cfg.scaling
    widths = [8, 16, 32, 64, 128, 256] if full else [8, 32, 128]
    depths = [1, 2, 3, 4, 6, 8] if full else [1, 2, 4]
    horizons = [1, 2, 5, 10, 20, 40] if full else [1, 5, 10]
    batches = [1, 10, 100, 1_000, 10_000, 100_000] if full else [1, 100, 10_000]
    if cfg.mode == "tiny":
        widths, depths, horizons, batches = [8, 16], [1, 2], [1, 2], [1, 10]
    out = Path(cfg.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    plots, tables = [], []
    cols = (
        "sweep",
        "x",
        "widths",
        "single (µs)",
        "single q1",
        "single q3",
        "per box, batch 200 (µs)",
        "torch per box (µs)",
        "torch / ours (batch)",
    )

    # width: 3 -> w -> w -> 2
    rows_w, curves_w = _sweep_net(cfg, [(w, random_network((3, w, w, 2), cfg.seed)) for w in widths], "width")
    plots.append(
        _plot(
            out / "scaling_width.png",
            widths,
            curves_w,
            "hidden width (2 hidden layers)",
            "µs",
            "CROWN time vs width",
            logx=True,
        )
    )
    # depth: 3 -> 32 x d -> 2
    rows_d, curves_d = _sweep_net(cfg, [(d, random_network((3, *([32] * d), 2), cfg.seed)) for d in depths], "depth")
    plots.append(
        _plot(out / "scaling_depth.png", depths, curves_d, "hidden layers (width 32)", "µs", "CROWN time vs depth")
    )
    tables.append(
        Table(
            "CROWN time vs network width and depth",
            cols,
            tuple(rows_w + rows_d),
            "Baseline: the same CROWN math in torch, per box in the same batch of 200 boxes.",
        )
    )

    # horizon: reach on the 3-32-32-2 NNDM
    dyn = NNDM(random_network((3, 32, 32, 2), cfg.seed), state_dim=2, dt=0.1)
    rng = np.random.default_rng(cfg.seed)
    x0 = Box.linf(rng.uniform(-0.5, 0.5, 2), 0.05)
    methods: list[str] = [m for m in ("ibp", "per-step", "recursion", "unrolled") if m in REACH_METHODS]
    curves_h: dict[str, list[float]] = {m: [] for m in methods}
    rows_h = []
    for k in horizons:
        us = rng.uniform(-0.5, 0.5, (k, 1))
        try:
            fns: dict[str, Callable[[], Any]] = {m: partial(reach, dyn, x0, us, 0.1, method=m) for m in methods}
            times: dict[str, Timing] = interleaved(fns, max(3, cfg.repeats // 3), cfg.budget_s)
        except ImportError:  # a lazily registered method whose module is not written yet
            methods = [m for m in methods if m != "unrolled"]
            curves_h.pop("unrolled", None)
            fns = {m: partial(reach, dyn, x0, us, 0.1, method=m) for m in methods}
            times = interleaved(fns, max(3, cfg.repeats // 3), cfg.budget_s)
        base = times["per-step"].median
        for m in methods:
            curves_h[m].append(times[m].median * 1e3)
            rows_h.append(
                (
                    k,
                    m,
                    times[m].median * 1e3,
                    times[m].q1 * 1e3,
                    times[m].q3 * 1e3,
                    times[m].median / base,
                    times[m].median * 1e3 / k,
                )
            )
    plots.append(
        _plot(
            out / "scaling_horizon.png",
            horizons,
            curves_h,
            "horizon k (steps)",
            "ms per call",
            "reach time vs horizon (3-32-32-2 NNDM)",
            logx=True,
        )
    )
    tables.append(
        Table(
            "reach time vs horizon (ms per call)",
            ("k", "method", "median", "q1", "q3", "time / per-step", "ms per step"),
            tuple(rows_h),
            "Baseline: per-step reach at the same horizon.",
        )
    )

    # batch size: crown throughput, ours and torch
    from benchmarks._torch_crown import TorchCROWN

    net = random_network((3, 32, 32, 2), cfg.seed)
    tc = TorchCROWN(net)
    rows_b = []
    curves_b: dict[str, list[float]] = {"milpreach crown": [], "torch CROWN": []}
    torch_cap = 10_000  # torch is ~10x slower per box: cap its largest batch to keep the run short
    for n in batches:
        boxes = _boxes(3, n, cfg.seed)
        lo, hi = boxes.lower.copy(), boxes.upper.copy()
        batch_fns: dict[str, Callable[[], Any]] = {"milpreach crown": partial(crown, net, boxes)}
        if n <= torch_cap:
            batch_fns["torch CROWN"] = partial(tc.crown, lo, hi)
        reps = max(3, cfg.repeats // 3) if n <= 10_000 else max(2, cfg.slow_repeats // 2)
        t = interleaved(batch_fns, reps, cfg.budget_s)
        ours = n / t["milpreach crown"].median
        theirs = n / t["torch CROWN"].median if "torch CROWN" in t else None
        curves_b["milpreach crown"].append(ours)
        curves_b["torch CROWN"].append(theirs if theirs is not None else float("nan"))
        rows_b.append(
            (
                n,
                ours,
                n / t["milpreach crown"].q3,
                n / t["milpreach crown"].q1,
                theirs,
                None if theirs is None else ours / theirs,
            )
        )
    plots.append(
        _plot(
            out / "scaling_batch.png",
            batches,
            curves_b,
            "boxes per call",
            "boxes/s",
            "CROWN throughput vs batch size (3-32-32-2)",
            logx=True,
        )
    )
    tables.append(
        Table(
            "CROWN throughput vs batch size (boxes/s)",
            ("batch", "milpreach", "milpreach q1", "milpreach q3", "torch", "milpreach / torch"),
            tuple(rows_b),
            "q1/q3 of the throughput (from q3/q1 of the time). torch capped at 10,000.",
        )
    )
    return Section("scaling", "Scaling", tables=tuple(tables), plots=tuple(plots))
