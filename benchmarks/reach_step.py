"""Reach step scaling: closed-loop ``reach``/``ipopt`` step time against width, depth and N, per path.

Each step's wall time is divided by the time of one ``crown`` call on the same network over the
box of the state and the control ± eps, timed right after the step (so load hits both alike);
the table has the median of that ratio, iterations, paths, statuses and closed-loop violations.
"""

from __future__ import annotations

import collections
import time
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks._config import Config
from benchmarks._report import Section, Table, Target
from milpreach.bounds import crown
from milpreach.control.mpc import MPC
from milpreach.control.problem import RobustTracking
from milpreach.core.network import ReLUNetwork
from milpreach.core.nndm import NNDM
from milpreach.core.sets import Box

__all__ = ["BUDGET", "random_problem", "run"]

#: The target: a median step at most this many CROWN calls per horizon step.
BUDGET = 20.0
EPS = 0.1
_SHAPES = {"2x32": (32, 32), "3x64": (64, 64, 64), "3x128": (128, 128, 128)}


def random_problem(hidden: tuple[int, ...], horizon: int, seed: int = 0) -> RobustTracking:
    """Issue 14's random problem: 4 states, 2 controls, dt 0.1, Q = I, R = 0.01 I, X = ±2, U = ±3, eps 0.1.

    Weights N(0, 1) / sqrt(fan_in), biases 0.1 N(0, 1).
    """
    rng = np.random.default_rng(seed)
    widths = [6, *hidden, 4]
    weights = [rng.normal(size=(widths[i + 1], widths[i])) / np.sqrt(widths[i]) for i in range(len(widths) - 1)]
    biases = [0.1 * rng.normal(size=widths[i + 1]) for i in range(len(widths) - 1)]
    dyn = NNDM(ReLUNetwork(weights, biases), 4, 0.1)
    return RobustTracking(
        dyn,
        Q=np.eye(4),
        R=0.01 * np.eye(2),
        X=Box.linf(np.zeros(4), 2.0),
        U=Box.linf(np.zeros(2), 3.0),
        eps=EPS,
        horizon=horizon,
    )


def _cases() -> list[tuple[str, Any]]:
    """(name, horizon -> (prob, x0, refs_of)) for the random networks and the unicycle family when present."""
    out: list[tuple[str, Any]] = []
    ref = np.array([1.8, -1.0, 0.5, 1.9])  # near the edge of X: the reach rows bind at times
    for name, hidden in _SHAPES.items():
        out.append(
            (
                f"random {name}",
                lambda N, h=hidden: (random_problem(h, N), np.zeros(4), lambda k, x: np.tile(ref, (N + 1, 1))),
            )
        )
    try:
        import milpreach.systems as systems

        make = systems.unicycle  # type: ignore[attr-defined]
    except (ImportError, AttributeError):
        return out
    for size in ("2x32", "2x64", "3x128", "4x256"):

        def case(N: int, size: str = size) -> Any:
            sysm = make(size=size)
            prob = RobustTracking(sysm.dyn, Q=sysm.Q, R=sysm.R, Qf=sysm.Qf, X=sysm.X, U=sysm.U, eps=EPS, horizon=N)
            starts, targets = systems.unicycle_tasks(1, 0)  # type: ignore[attr-defined]
            planner = sysm.planner(targets[0], horizon=N)
            return prob, np.asarray(starts[0], dtype=float), planner

        out.append((f"unicycle {size}", case))
    return out


def _episode(
    prob: RobustTracking, x0: np.ndarray, refs_of: Any, method: str, steps: int, budget_s: float
) -> dict[str, Any]:
    ctl = MPC(prob, "reach", "ipopt", method=method)
    net, eps = prob.dyn.net, prob.eps
    rng = np.random.default_rng(0)
    x = np.array(x0, dtype=float)
    ratios: list[float] = []
    walls: list[float] = []
    iters: list[int] = []
    paths: collections.Counter[str] = collections.Counter()
    statuses: collections.Counter[str] = collections.Counter()
    converged = violations = 0
    X = prob.state_polytope()
    begin = time.perf_counter()
    for k in range(steps + 1):
        if k >= 2 and time.perf_counter() - begin > budget_s:
            break
        refs = refs_of(k, x)
        t = time.perf_counter()
        step = ctl.solve(x, refs)
        wall = time.perf_counter() - t
        box = Box(np.concatenate([x, step.u - eps]), np.concatenate([x, step.u + eps]))
        t = time.perf_counter()
        crown(net, box)
        one = time.perf_counter() - t
        x = prob.dyn.step(x, step.u, rng.uniform(-eps, eps, prob.control_dim))
        violations += int(np.any(X.H @ x > X.h + 1e-9))
        if k == 0:
            continue  # the warm-up step (controller caches, first CasADi call)
        walls.append(wall)
        ratios.append(wall / one)
        path = str(step.info.get("path", "-"))
        paths[path] += 1
        statuses[str(step.status)] += 1
        iters.append(int(step.info.get("iterations", -1)))
        ok = (
            step.info.get("scp_status") == "converged"
            if path == "scp"
            else (step.info.get("return_status") in ("Solve_Succeeded", "Solved_To_Acceptable_Level"))
        )
        converged += int(ok)
    n = max(len(walls), 1)
    return {
        "timed": len(walls),
        "wall": float(np.median(walls)) if walls else float("nan"),
        "ratio": float(np.median(ratios)) if ratios else float("nan"),
        "iters": float(np.median(iters)) if iters else float("nan"),
        "paths": dict(paths),
        "statuses": dict(statuses),
        "converged": converged / n,
        "violations": violations,
    }


def _fmt(counts: dict[str, int]) -> str:
    return ", ".join(f"{k} {v}" for k, v in sorted(counts.items()))


def run(cfg: Config) -> Section:
    """SCP and (where it fits a row's budget) IPOPT, N = 1, 5, 10, on every case."""
    horizons = (1, 5, 10) if cfg.mode != "tiny" else (1,)
    steps = {"full": 30, "quick": 12}.get(cfg.mode, 3)
    budget = {"full": 40.0, "quick": 12.0}.get(cfg.mode, 3.0)
    rows: list[tuple[Any, ...]] = []
    targets: list[Target] = []
    notes: list[str] = []
    curves: dict[str, dict[int, float]] = collections.defaultdict(dict)
    for name, make in _cases():
        if cfg.mode == "tiny" and not name.endswith("2x32"):
            continue
        for method in ("scp", "ipopt"):
            predicted = 0.0
            for N in horizons:
                if method == "ipopt" and predicted * (N / max(N - 4, 1)) ** 1.5 > budget / 2:
                    notes.append(f"{name} ipopt N={N}: not run (the smaller horizon took {predicted:.3g} s a step)")
                    break
                try:
                    prob, x0, refs_of = make(N)
                    ep = _episode(prob, x0, refs_of, method, steps, budget)
                except Exception as exc:  # a system of another branch with another interface
                    notes.append(f"{name} {method} N={N}: failed ({type(exc).__name__}: {exc})")
                    break
                predicted = ep["wall"]
                curves[f"{name} {method}"][N] = ep["ratio"] / N
                rows.append(
                    (
                        name,
                        method,
                        N,
                        ep["timed"],
                        ep["wall"] * 1e3,
                        ep["ratio"],
                        ep["ratio"] / N,
                        ep["iters"],
                        ep["converged"],
                        _fmt(ep["paths"]),
                        _fmt(ep["statuses"]),
                        ep["violations"],
                    )
                )
                if method == "scp":
                    targets.append(
                        Target(
                            f"reach step, {name}, N = {N}: crown calls per horizon step", ep["ratio"] / N, BUDGET, "×"
                        )
                    )
    out = Path(cfg.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    plots = (_plot(out / "reach_step_scaling.png", curves),)
    table = Table(
        "reach/ipopt step time against network and horizon (closed loop)",
        (
            "network",
            "path",
            "N",
            "timed steps",
            "wall median (ms)",
            "step / crown",
            "step / crown / N",
            "iterations (median)",
            "converged",
            "paths",
            "statuses",
            "closed-loop violations",
        ),
        tuple(rows),
        "Baseline: one crown call on the same network over (x_k, u_k ± eps), timed after every step; the ratio is "
        "the median over the timed steps of step time / that call. converged: the share of steps whose path "
        "converged (SCP 'converged', IPOPT Solve_Succeeded); the first step is a warm-up, left out.",
    )
    return Section(
        "reach_step", "Reach step scaling", tables=(table,), targets=tuple(targets), plots=plots, notes=tuple(notes)
    )


def _plot(path: Path, curves: dict[str, dict[int, float]]) -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.5, 4.2), dpi=110)
    for name, pts in curves.items():
        xs = sorted(pts)
        ax.plot(
            xs,
            [pts[n] for n in xs],
            marker="o" if name.endswith("scp") else "x",
            linestyle="-" if name.endswith("scp") else "--",
            label=name,
        )
    ax.axhline(BUDGET, color="k", linewidth=0.8, label=f"target {BUDGET:g}")
    ax.set_xlabel("horizon N")
    ax.set_ylabel("step time / crown call / N")
    ax.set_yscale("log")
    ax.set_title("reach step cost in CROWN calls per horizon step")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=6, ncol=2)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path.name
