"""Bounds section: the speed of CROWN (single, batched) and of the 10-step recursion.

Baselines timed round-robin in the same run: the same CROWN math written in pure torch,
IBP, a loop of single calls, per-step reach, and auto_LiRPA's ``method="CROWN"`` when it
can be imported. A baseline's time only counts if its bounds are identical to ours.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any

import numpy as np

from benchmarks._config import Config
from benchmarks._models import random_network
from benchmarks._report import TIMING_COLUMNS, Section, Table, Target, timing_cells
from benchmarks._timing import Timing, interleaved, profile_top
from milpreach.bounds import crown, ibp
from milpreach.bounds.reach import reach
from milpreach.core.network import ReLUNetwork
from milpreach.core.nndm import NNDM
from milpreach.core.sets import Box

__all__ = ["auto_lirpa_status", "max_gap", "run"]

WIDTHS = (3, 32, 32, 2)
HORIZON = 10
# Two bounds are "identical" when they agree to rounding, relative to their magnitude.
IDENTICAL_RTOL = 1e-9


def max_gap(ours: tuple[np.ndarray, ...], theirs: tuple[Any, ...]) -> float:
    """Largest entrywise difference between two tuples of arrays, relative to the largest entry."""
    gap, scale = 0.0, 1.0
    for a, b in zip(ours, theirs, strict=True):
        b = np.asarray(b.numpy() if hasattr(b, "numpy") else b)
        a = np.asarray(a)
        if a.shape != b.shape:
            return float("inf")
        gap = max(gap, float(np.max(np.abs(a - b))))
        scale = max(scale, float(np.max(np.abs(a))))
    return gap / scale


def auto_lirpa_status() -> tuple[Any | None, str]:
    """The ``auto_LiRPA`` module and "", or None and why it is not importable."""
    try:
        import auto_LiRPA
    except Exception as exc:  # ImportError, or a crash importing it against current torch
        return None, f"`import auto_LiRPA` failed ({type(exc).__name__}: {exc}); its comparison is skipped"
    return auto_LiRPA, ""


def _lirpa_bounds(mod: Any, net: ReLUNetwork, lower: np.ndarray, upper: np.ndarray) -> Any:
    """A zero-argument callable computing auto_LiRPA CROWN output bounds over the boxes."""
    import torch

    model = net.to_torch().double()
    center = torch.from_numpy((lower + upper) / 2)
    bounded = mod.BoundedModule(model, center, device="cpu")
    ptb = mod.PerturbationLpNorm(norm=np.inf, x_L=torch.from_numpy(lower), x_U=torch.from_numpy(upper))
    x = mod.BoundedTensor(center, ptb)

    def call() -> tuple[Any, Any]:
        with torch.no_grad():
            return bounded.compute_bounds(x=(x,), method="CROWN")

    return call


def _row(name: str, t: Timing, base: Timing, gap: float | None, scale: float = 1e6) -> tuple[Any, ...]:
    counted = gap is None or gap <= IDENTICAL_RTOL
    ratio = t.median / base.median if counted else None
    return (name, *timing_cells(t, scale), ratio, None if gap is None else gap, counted)


_COLS = ("implementation", *TIMING_COLUMNS, "time / baseline", "bound gap vs ours", "counted")


def _single(cfg: Config, net: ReLUNetwork, lirpa: Any) -> tuple[Table, Timing, list[str], Any]:
    rng = np.random.default_rng(cfg.seed)
    c = rng.uniform(-1, 1, WIDTHS[0])
    box = Box.linf(c, 0.5)
    from benchmarks._torch_crown import TorchCROWN

    tc = TorchCROWN(net)
    lo, hi = box.lower[None].copy(), box.upper[None].copy()
    ours = crown(net, box)
    ours_t = (ours.lower_A[None], ours.lower_b[None], ours.upper_A[None], ours.upper_b[None])
    fns = {
        "milpreach crown": lambda: crown(net, box),
        "torch CROWN (textbook, float64)": lambda: tc.crown(lo, hi),
        "milpreach ibp": lambda: ibp(net, box),
        "torch IBP": lambda: tc.ibp(lo, hi),
    }
    gaps: dict[str, float | None] = {"torch CROWN (textbook, float64)": max_gap(ours_t, tc.crown(lo, hi))}
    notes = []
    if lirpa is not None:
        call = _lirpa_bounds(lirpa, net, lo, hi)
        lb, ub = call()
        box_out = ours.box()
        gaps["auto_LiRPA CROWN"] = max_gap((box_out.lower[None], box_out.upper[None]), (lb, ub))
        fns["auto_LiRPA CROWN"] = call
    times = interleaved(fns, cfg.repeats, cfg.budget_s)
    base = times["torch CROWN (textbook, float64)"]
    rows = [_row(n, t, base, gaps.get(n)) for n, t in times.items()]
    notes.append(
        f"single CROWN call: milpreach is {base.median / times['milpreach crown'].median:.2f}× faster than the "
        "same math in torch (a single small box is dominated by per-operation overhead)"
    )
    table = Table(
        f"CROWN, one box, {'-'.join(map(str, WIDTHS))} network (µs per call)",
        _COLS,
        tuple(rows),
        "Baseline: torch CROWN. IBP rows are looser bounds, shown for scale (no gap check).",
    )
    return table, times["milpreach crown"], notes, fns["milpreach crown"]


def _batched(cfg: Config, net: ReLUNetwork) -> tuple[Table, float, list[str], Any]:
    from benchmarks._torch_crown import TorchCROWN

    rng = np.random.default_rng(cfg.seed + 1)
    c = rng.uniform(-1, 1, (cfg.batch, WIDTHS[0]))
    r = rng.uniform(0.01, 0.5, (cfg.batch, WIDTHS[0]))
    boxes = Box(c - r, c + r)
    singles = [Box(c[i] - r[i], c[i] + r[i]) for i in range(cfg.loop_boxes)]
    tc = TorchCROWN(net)
    lo, hi = boxes.lower.copy(), boxes.upper.copy()

    ours = crown(net, boxes)
    ours_t = (ours.lower_A, ours.lower_b, ours.upper_A, ours.upper_b)
    loop = [crown(net, b) for b in singles]
    loop_t = tuple(np.stack([getattr(lb, f) for lb in loop]) for f in ("lower_A", "lower_b", "upper_A", "upper_b"))
    gaps = {
        "torch CROWN batched": max_gap(ours_t, tc.crown(lo, hi)),
        f"loop of single crown calls ({cfg.loop_boxes} boxes)": max_gap(
            tuple(a[: cfg.loop_boxes] for a in ours_t), loop_t
        ),
    }
    fns = {
        "milpreach crown batched": lambda: crown(net, boxes),
        f"loop of single crown calls ({cfg.loop_boxes} boxes)": lambda: [crown(net, b) for b in singles],
        "torch CROWN batched": lambda: tc.crown(lo, hi),
        "milpreach ibp batched": lambda: ibp(net, boxes),
    }
    times = interleaved(fns, cfg.slow_repeats, number=1)
    n_boxes = {name: (cfg.loop_boxes if name.startswith("loop") else cfg.batch) for name in fns}
    rate = {name: n_boxes[name] / t.median for name, t in times.items()}
    loop_name = f"loop of single crown calls ({cfg.loop_boxes} boxes)"
    rows = []
    for name, t in times.items():
        gap = gaps.get(name)
        counted = gap is None or gap <= IDENTICAL_RTOL
        rows.append(
            (
                name,
                n_boxes[name],
                rate[name],
                n_boxes[name] / t.q3,
                n_boxes[name] / t.q1,
                t.median * 1e6 / n_boxes[name],
                f"{t.repeats}×{t.number}",
                rate[name] / rate[loop_name] if counted else None,
                gap,
                counted,
            )
        )
    table = Table(
        f"CROWN over a batch of {cfg.batch} boxes, {'-'.join(map(str, WIDTHS))} network",
        (
            "implementation",
            "boxes",
            "boxes/s (median)",
            "boxes/s (q3 time)",
            "boxes/s (q1 time)",
            "µs per box",
            "repeats×calls",
            "throughput / loop",
            "bound gap vs ours",
            "counted",
        ),
        tuple(rows),
        "Baseline: a Python loop of single `crown` calls (per-box rate over the boxes shown).",
    )
    notes = [
        f"batched CROWN: {rate['milpreach crown batched'] / rate[loop_name]:.1f}× the throughput of a loop of single "
        f"calls, {rate['milpreach crown batched'] / rate['torch CROWN batched']:.2f}× torch batched"
    ]
    return table, rate["milpreach crown batched"], notes, fns["milpreach crown batched"]


def _sampled_inside(dyn: NNDM, x0: Box, us: np.ndarray, eps: float, boxes: tuple[Box, ...], seed: int) -> bool:
    rng = np.random.default_rng(seed)
    n = 2_000
    x = x0.sample(n, rng)
    for k, R in enumerate(boxes):
        w = rng.uniform(-eps, eps, (n, dyn.control_dim))
        x = dyn.step(x, np.broadcast_to(us[k], (n, dyn.control_dim)), w)
        if not np.all(R.contains(x, tol=1e-9)):
            return False
    return True


def _reach(cfg: Config, net: ReLUNetwork) -> tuple[Table, Timing, list[str], Any]:
    dyn = NNDM(net, state_dim=WIDTHS[-1], dt=0.1)
    rng = np.random.default_rng(cfg.seed + 2)
    x0 = Box.linf(rng.uniform(-0.5, 0.5, dyn.state_dim), 0.05)
    us = rng.uniform(-0.5, 0.5, (HORIZON, dyn.control_dim))
    eps = 0.1
    fns = {
        f"reach recursion ({HORIZON} steps)": lambda: reach(dyn, x0, us, eps, method="recursion"),
        f"reach per-step ({HORIZON} steps)": lambda: reach(dyn, x0, us, eps, method="per-step"),
        f"reach ibp ({HORIZON} steps)": lambda: reach(dyn, x0, us, eps, method="ibp"),
    }
    sound = {name.split(" (")[0]: _sampled_inside(dyn, x0, us, eps, fn().boxes, cfg.seed) for name, fn in fns.items()}
    times = interleaved(fns, cfg.repeats, cfg.budget_s)
    base = times[f"reach per-step ({HORIZON} steps)"]
    rows = [
        (name, *timing_cells(t, 1e3), t.median / base.median, sound[name.split(" (")[0]]) for name, t in times.items()
    ]
    table = Table(
        f"reach over {HORIZON} steps, NNDM on the {'-'.join(map(str, WIDTHS))} network (ms per call)",
        ("method", *TIMING_COLUMNS, "time / baseline", "2,000 sampled trajectories inside"),
        tuple(rows),
        "Baseline: per-step reach (the same ten one-step CROWN calls, concretized every step).",
    )
    rec = fns[f"reach recursion ({HORIZON} steps)"]
    return table, times[f"reach recursion ({HORIZON} steps)"], [], rec


def run(cfg: Config) -> Section:
    """Time CROWN (single and batched) and the 10-step recursion against their baselines."""
    net = random_network(WIDTHS, seed=cfg.seed)
    lirpa, why = auto_lirpa_status()
    notes = [f"network: random {'-'.join(map(str, WIDTHS))} (seed {cfg.seed}); the weights do not change the cost"]
    if lirpa is None:
        notes.append(why + " (the PyPI release auto-lirpa 0.3 does not install on current torch/numpy)")
    t1, single, n1, single_fn = _single(cfg, net, lirpa)
    t2, rate, n2, batch_fn = _batched(cfg, net)
    t3, rec, n3, rec_fn = _reach(cfg, net)
    targets = [
        Target("crown single call, 3-32-32-2", single.median * 1e6, 100.0, "µs"),
        Target(f"crown batched over {cfg.batch} boxes", rate, 50_000.0, "boxes/s", kind="min"),
        Target(f"reach recursion, {HORIZON} steps", rec.median * 1e3, 2.0, "ms"),
    ]
    profiles = [single_fn, batch_fn, rec_fn]
    calls = [200, 3, 50]
    checked = []
    for t, fn, n in zip(targets, profiles, calls, strict=True):
        if t.met is False:
            t = replace(t, profile=tuple(profile_top(fn, calls=n)))
        checked.append(t)
    return Section(
        "bounds",
        "Bounds: CROWN and the recursion",
        tables=(t1, t2, t3),
        targets=tuple(checked),
        notes=tuple(notes + n1 + n2 + n3),
    )
