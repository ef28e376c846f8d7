"""Closed loops of ``MPC(prob, "exact", "highs")`` on the models of issue 15's targets, one step at a time.

Not a section of ``python -m benchmarks`` (a full run is 10-20 min, most of it steps at their
time limit); run one model at a time from the repository root::

    python -m benchmarks.exact_loops pendulum 5 8
    python -m benchmarks.exact_loops unicycle-2x64 3 5
    python -m benchmarks.exact_loops random1 3 4 --time-limit 60
    python -m benchmarks.exact_loops random1 3 4 --near 0.7   # started near the state bound
    python -m benchmarks.exact_loops random1 3 4 --workers 1  # cells bounded on a process pool too

Models: ``pendulum``, ``dubins`` (shipped, eps = 1, the paper's first start and task),
``unicycle-<size>`` (eps = 0.1, ``unicycle_tasks(1, 0)``), ``random<seed>`` (4 states, 2
controls, three hidden layers of 24, weights N(0, 1/fan_in), biases 0.3 N(0, 1), X = [-1, 1]^4,
U = [-2, 2]^2, eps = 0.2, a reference at +-0.8..1.2 per coordinate: outside X in some).
Each step prints its wall and CPU time, status, cells and gap; the last line the median
(without the first step when there are more) and the worst wall time.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import multiprocessing
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from typing import Any

import numpy as np

import milpreach.systems as systems
from benchmarks._models import random_tracking
from milpreach.control.mpc import MPC
from milpreach.control.problem import RobustTracking

__all__ = ["loop", "task"]

Refs = Callable[[int, np.ndarray], np.ndarray]


def _random_task(seed: int, N: int, near: float | None) -> tuple[RobustTracking, np.ndarray, Refs, float]:
    eps = 0.2
    prob, x0, target = random_tracking(seed, N, eps)
    if near is not None:
        x0 = np.clip(target, -near, near)
    return prob, x0, lambda k, x: np.tile(target, (N + 1, 1)), eps


def task(
    name: str, N: int, near: float | None = None, eps: float | None = None
) -> tuple[RobustTracking, np.ndarray, Refs, float]:
    """The problem, start state, reference callable ``(k, x) -> (N + 1, n_x)`` and eps of a model name.

    ``eps`` replaces the model's own perturbation bound when given.
    """
    if name.startswith("random"):
        prob, x0, refs, own = _random_task(int(name[6:] or 0), N, near)
        return _with_eps(prob, eps), x0, refs, own if eps is None else eps
    if name == "pendulum":
        sysm: Any = systems.pendulum()
        x0, planner, own = systems.pendulum_initial_states(1, 0)[0], sysm.planner(horizon=N), 1.0
    elif name == "dubins":
        sysm = systems.dubins_car()
        starts, targets = systems.dubins_tasks(1, 0)
        x0, planner, own = starts[0], sysm.planner(targets[0], horizon=N), 1.0
    elif name.startswith("unicycle-"):
        starts, targets = systems.unicycle_tasks(1, 0)
        sysm = systems.unicycle(name.split("-", 1)[1], target=targets[0][:2])
        x0, planner, own = starts[0], sysm.planner(targets[0][:2], horizon=N), 0.1
    else:
        raise SystemExit(f"unknown model {name!r}: pendulum, dubins, unicycle-<size> or random<seed>")
    eps = eps if eps is not None else own
    prob = RobustTracking(sysm.dyn, Q=sysm.Q, R=sysm.R, Qf=sysm.Qf, X=sysm.X, U=sysm.U, eps=eps, horizon=N)
    return prob, np.asarray(x0, dtype=float), planner, eps


def _with_eps(prob: RobustTracking, eps: float | None) -> RobustTracking:
    if eps is None:
        return prob
    return dataclasses.replace(prob, eps=eps)


def loop(
    name: str,
    N: int,
    steps: int,
    time_limit: float | None = 60.0,
    near: float | None = None,
    eps: float | None = None,
    workers: int = 0,
) -> list[float]:
    """Run ``steps`` closed-loop exact/highs steps (perturbations uniform in ``+-eps``, seed 1); returns wall times.

    ``workers > 0`` bounds large batches of cells on a process pool of that many workers
    (``executor`` of the HiGHS steps) besides this process.
    """
    prob, x, refs_of, eps = task(name, N, near, eps)
    with contextlib.ExitStack() as stack:
        parallel: dict[str, Any] = {}
        if workers > 0:
            pool = ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("forkserver"))
            parallel = {"executor": stack.enter_context(pool), "workers": workers}
        ctl = MPC(prob, formulation="exact", solver="highs", time_limit=time_limit, **parallel)
        return _run(prob, ctl, x, refs_of, eps, steps)


def _run(prob: RobustTracking, ctl: MPC, x: np.ndarray, refs_of: Refs, eps: float, steps: int) -> list[float]:
    rng = np.random.default_rng(1)
    walls = []
    for k in range(steps):
        t, c = time.perf_counter(), time.process_time()
        st = ctl.solve(x, refs_of(k, x))
        wall, cpu = time.perf_counter() - t, time.process_time() - c
        walls.append(wall)
        print(
            f"k={k} wall={wall:.3f} cpu={cpu:.3f} {st.status} cells={st.info.get('nodes')} "
            f"leaves={st.info.get('leaves')} gap={st.info.get('gap'):.2e} cost={st.cost:.6g} "
            f"scenarios={st.info.get('scenarios')}",
            flush=True,
        )
        x = prob.dyn.step(x, st.u, rng.uniform(-eps, eps, prob.dyn.control_dim))
    timed = walls[1:] if len(walls) > 1 else walls
    print(f"median {np.median(timed):.3f} s, worst {max(walls):.3f} s")
    return walls


def main() -> None:
    """Parse the command line and run one closed loop."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("model")
    ap.add_argument("horizon", type=int)
    ap.add_argument("steps", type=int)
    ap.add_argument("--time-limit", type=float, default=60.0, help="seconds per step (default 60)")
    ap.add_argument("--near", type=float, default=None, help="random models: start at the reference clipped to +-NEAR")
    ap.add_argument("--eps", type=float, default=None, help="perturbation bound instead of the model's own")
    ap.add_argument("--workers", type=int, default=0, help="process-pool workers bounding cells (default 0: none)")
    args = ap.parse_args()
    loop(args.model, args.horizon, args.steps, args.time_limit, args.near, args.eps, args.workers)


if __name__ == "__main__":
    main()
