"""Episodes as independent, picklable jobs, run through any ``concurrent.futures.Executor``.

Each job carries every setting it needs and builds its own system and controller, so the
numbers do not depend on which executor (serial, threads, processes, Dask) runs it.
"""

from __future__ import annotations

import os
import platform
import time
import traceback
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import Executor, Future, ProcessPoolExecutor, as_completed
from contextlib import contextmanager
from dataclasses import dataclass, field
from multiprocessing import get_context
from threading import Lock
from typing import Any

import numpy as np

from milpreach import systems
from milpreach.control.mpc import MPC
from milpreach.control.problem import RobustTracking
from milpreach.control.simulate import simulate
from milpreach.core.errors import ValidationError
from milpreach.core.sets import Box, Zonotope
from milpreach.core.validation import FloatArray, readonly
from milpreach.experiments.config import Method, SweepConfig, episode_seed
from milpreach.systems.references import DubinsPlanner, Planner

__all__ = [
    "EpisodeResult",
    "Job",
    "SerialExecutor",
    "boundary_margin",
    "default_executor",
    "episode_tasks",
    "machine_info",
    "make_jobs",
    "run_episode",
    "run_jobs",
]


@dataclass(frozen=True)
class Job:
    """One closed-loop episode: everything needed to rebuild its controller in any process.

    Attributes
    ----------
    sweep : str
        Name of the sweep the job belongs to.
    env : {"pendulum", "dubins"}
    eps : float
        Perturbation radius.
    formulation, solver : str
        The controller (see :class:`~milpreach.experiments.config.Method`).
    horizon : int
        MPC horizon ``N``.
    episode : int
        Task index within the sweep.
    seed : int
        Perturbation seed (shared by every method and eps of the episode).
    steps : int
        Closed-loop steps.
    x0 : tuple of float
        Initial state.
    target : tuple of float or None
        DubinsCar target state; None for the pendulum.
    plant : {"nndm", "true"}
        The simulated plant: the NNDM or the RK4-integrated RobotZoo ODE.
    heading : {"atan2", "arctan"}
        The DubinsCar planner's reading of the paper's heading formula
        (:class:`~milpreach.systems.DubinsPlanner`); unused for the pendulum.
    """

    sweep: str
    env: str
    eps: float
    formulation: str
    solver: str
    horizon: int
    episode: int
    seed: int
    steps: int
    x0: tuple[float, ...]
    target: tuple[float, ...] | None = None
    plant: str = "nndm"
    heading: str = "atan2"

    @property
    def method(self) -> Method:
        """The controller as a :class:`Method`."""
        return Method(self.formulation, self.solver)

    @property
    def key(self) -> tuple[str, str, float, str, str, int, str]:
        """The table cell the episode belongs to: ``(sweep, env, eps, formulation, solver, horizon, plant)``."""
        return (self.sweep, self.env, self.eps, self.formulation, self.solver, self.horizon, self.plant)


@dataclass(frozen=True, eq=False)
class EpisodeResult:
    r"""What one episode produced, per step, plus its failure if it failed.

    Attributes
    ----------
    job : Job
    states : ndarray, shape ``(steps + 1, n_x)``
        ``x_0..x_T`` (fewer rows when the episode stopped early on an error).
    controls : ndarray, shape ``(steps, n_u)``
        Applied controls ``u_k`` (before the perturbation).
    references : ndarray, shape ``(steps, n_x)``
        ``r_{k+1}``: the reference the controller was given at step ``k`` for ``x_{k+1}``.
    stage_cost, stage_error : ndarray, shape ``(steps,)``
        Per-step cost :math:`(x_{k+1} - r_{k+1})^\top Q (x_{k+1} - r_{k+1}) + u_k^\top R u_k`
        and error :math:`\lVert x_{k+1} - r_{k+1} \rVert_2`, from the simulated trajectory.
    violations : int
        Visited states outside ``X``.
    infeasible_steps : int
        Steps whose optimization was infeasible (the controller's documented fallback ran).
    fallback_steps : int
        Steps that applied a fallback control for any reason (infeasible included).
    set_time, solve_time : ndarray, shape ``(steps,)``
        Seconds spent per step on the sets (reach or tube) and in the solver.
    set_area : ndarray, shape ``(steps,)``
        Area of the set bounding the next state, projected on the first two coordinates
        (reach box ``R_{k+1}``, tube set ``Z_k``); NaN when the method has no set.
    set_lower, set_upper : ndarray, shape ``(steps, n_x)``
        Interval hull of that set placed at the next state's bound (NaN when none).
    status : tuple of str
        Solver status per step.
    fallback_reason : tuple of str or None
        Per step: why the fallback control was applied (the controller's ``info["reason"]``),
        None where the solver's solution was applied.
    error : str or None
        The exception that ended the episode (its traceback's last line), or None.
    wall_time : float
        Seconds for the whole episode, controller construction included.
    cpu_time : float
        CPU seconds of the thread that ran the episode (unaffected by other load on the machine).
    boundary_margin : float
        How close the visited states ``x_1..x_T`` came to the boundary of the box ``X``:
        the smallest ``min(x - lower, upper - x)`` over steps and coordinates (negative for
        a state outside ``X``; NaN when ``X`` is not a box or no step ran).
    solver_iterations : ndarray, shape ``(steps,)``
        The solver's iteration count per step (IPOPT's ``iter_count``); NaN where the
        solver reports none (HiGHS, fallback steps).
    iteration_limit_steps : int
        Steps whose IPOPT solve stopped at its iteration limit (``Maximum_Iterations_Exceeded``);
        such a solution is still applied when its re-check passes.
    """

    job: Job
    states: FloatArray
    controls: FloatArray
    references: FloatArray
    stage_cost: FloatArray
    stage_error: FloatArray
    violations: int
    infeasible_steps: int
    fallback_steps: int
    set_time: FloatArray
    solve_time: FloatArray
    set_area: FloatArray
    set_lower: FloatArray
    set_upper: FloatArray
    status: tuple[str, ...]
    fallback_reason: tuple[str | None, ...]
    error: str | None
    wall_time: float
    cpu_time: float = float("nan")
    boundary_margin: float = float("nan")
    solver_iterations: FloatArray = field(default_factory=lambda: readonly(np.zeros(0)))
    iteration_limit_steps: int = 0

    @property
    def ok(self) -> bool:
        """True when the episode ran to its last step."""
        return self.error is None

    @property
    def cost(self) -> float:
        """Average per-step cost (NaN for a failed episode with no step)."""
        return float(np.mean(self.stage_cost)) if self.stage_cost.size else float("nan")

    @property
    def tracking_error(self) -> float:
        """Average per-step tracking error."""
        return float(np.mean(self.stage_error)) if self.stage_error.size else float("nan")


# ---------------------------------------------------------------------- tasks and jobs
#: A task: the initial state and the DubinsCar target (None for the pendulum).
Task = tuple[tuple[float, ...], tuple[float, ...] | None]


def episode_tasks(sweep: SweepConfig) -> list[Task]:
    """The sweep's tasks as ``(x0, target)`` pairs, drawn with ``sweep.seed``."""
    if sweep.env == "pendulum":
        starts = systems.pendulum_initial_states(sweep.episodes, seed=sweep.seed)
        return [(tuple(map(float, x)), None) for x in starts]
    if sweep.tasks == "paper":
        starts, targets = systems.dubins_tasks(sweep.episodes, seed=sweep.seed)
    else:
        starts, targets = systems.dubins_near_constraint_tasks(
            sweep.episodes, seed=sweep.seed, target_on_boundary=sweep.tasks == "near-constraint-edge"
        )
    return [(tuple(map(float, x)), tuple(map(float, t))) for x, t in zip(starts, targets, strict=True)]


def make_jobs(sweep: SweepConfig, tasks: Sequence[Task] | None = None) -> list[Job]:
    """Every job of a sweep, in the order (plant, eps, method, horizon, episode).

    Parameters
    ----------
    sweep : SweepConfig
    tasks : sequence of (x0, target), optional
        Defaults to :func:`episode_tasks`; given explicitly by tests.
    """
    tasks = episode_tasks(sweep) if tasks is None else list(tasks)
    if len(tasks) < sweep.episodes:
        raise ValidationError(f"`tasks` has {len(tasks)} entries; sweep {sweep.name!r} needs {sweep.episodes}.")
    jobs = []
    for plant in sweep.plants:
        for eps in sweep.eps:
            for method in sweep.methods:
                for horizon in sweep.horizons_for(method):
                    for i in range(sweep.episodes_for(method)):
                        x0, target = tasks[i]
                        jobs.append(
                            Job(
                                sweep=sweep.name,
                                env=sweep.env,
                                eps=eps,
                                formulation=method.formulation,
                                solver=method.solver,
                                horizon=horizon,
                                episode=i,
                                seed=episode_seed(sweep.seed, i),
                                steps=sweep.steps,
                                x0=x0,
                                target=target,
                                plant=plant,
                                heading=sweep.heading,
                            )
                        )
    return jobs


# ---------------------------------------------------------------------- one episode
def _set_hull(step: Any, nx: int) -> tuple[FloatArray, FloatArray]:
    """Interval hull of the set bounding the next state ``x_{k+1}`` (NaN when the method has none).

    ``reach``-type sets are absolute boxes; the tube set ``Z_k`` bounds the error around the
    nominal state, so it is placed at ``x̂_1``.
    """
    first = step.sets[0] if step.sets else None
    if isinstance(first, Box):
        return np.asarray(first.lower), np.asarray(first.upper)
    if isinstance(first, Zonotope):
        hull = first.interval_hull()
        at = np.asarray(step.x_nominal)[1]
        return np.asarray(hull.lower) + at, np.asarray(hull.upper) + at
    nan = np.full(nx, np.nan)
    return nan, nan


def _load_system(env: str) -> Any:

    return systems.pendulum() if env == "pendulum" else systems.dubins_car()


def _last_line(exc: BaseException) -> str:
    lines = traceback.format_exception_only(type(exc), exc)
    return lines[-1].strip()


def run_episode(job: Job) -> EpisodeResult:
    """Build the job's system and controller, run the closed loop, and collect per-step records.

    An exception anywhere in the episode does not propagate: the result carries its
    message in ``error`` (and no steps), so one failing episode is reported, not fatal.
    Infeasible steps are counted from the trajectory, never dropped.
    """
    start, cpu = time.perf_counter(), time.thread_time()
    system = _load_system(job.env)
    nx, nu = system.state_dim, system.control_dim
    try:
        prob = RobustTracking(
            system.dyn, Q=system.Q, R=system.R, Qf=system.Qf, X=system.X, U=system.U, eps=job.eps, horizon=job.horizon
        )
        ctl = MPC(prob, formulation=job.formulation, solver=job.solver)
        if job.target is None:
            planner = system.planner(horizon=job.horizon)
        else:
            planner = Planner(DubinsPlanner(job.target, heading=job.heading), job.horizon)
        plant = system.true_step if job.plant == "true" else None
        traj = simulate(ctl, np.array(job.x0), planner, steps=job.steps, seed=job.seed, plant=plant)
    except Exception as exc:
        empty = np.zeros((0,))
        return EpisodeResult(
            job=job,
            states=readonly(np.array([job.x0])),
            controls=readonly(np.zeros((0, nu))),
            references=readonly(np.zeros((0, nx))),
            stage_cost=readonly(empty),
            stage_error=readonly(empty),
            violations=0,
            infeasible_steps=0,
            fallback_steps=0,
            set_time=readonly(empty),
            solve_time=readonly(empty),
            set_area=readonly(empty),
            set_lower=readonly(np.zeros((0, nx))),
            set_upper=readonly(np.zeros((0, nx))),
            status=(),
            fallback_reason=(),
            error=_last_line(exc),
            wall_time=time.perf_counter() - start,
            cpu_time=time.thread_time() - cpu,
        )
    margin = boundary_margin(system.X, np.asarray(traj.states)[1:])
    return _from_trajectory(job, traj, nx, time.perf_counter() - start, time.thread_time() - cpu, margin)


def boundary_margin(X: Any, states: FloatArray) -> float:
    """Smallest ``min(x - X.lower, X.upper - x)`` over the rows of ``states`` (NaN for no row or a non-box ``X``).

    Positive: every state strictly inside; zero: one on the boundary; negative: one outside.
    """
    S = np.asarray(states, dtype=np.float64)
    if not isinstance(X, Box) or S.size == 0:
        return float("nan")
    return float(np.min(np.minimum(S - X.lower, X.upper - S)))


#: IPOPT's return status when it stopped at ``max_iter``.
_ITERATION_LIMIT = "Maximum_Iterations_Exceeded"


def _iterations(step: Any) -> float:
    value = step.info.get("iterations")
    return float(value) if isinstance(value, (int, np.integer)) and value >= 0 else float("nan")


def _reason(step: Any) -> str | None:
    if step.fallback is None:
        return None
    return f"{step.fallback}: {step.info.get('reason', 'no reason recorded')}"


def _from_trajectory(
    job: Job, traj: Any, nx: int, wall: float, cpu: float, margin: float = float("nan")
) -> EpisodeResult:
    steps = traj.steps
    hulls = [_set_hull(s, nx) for s in steps]
    lows = np.array([h[0] for h in hulls]).reshape(len(steps), nx)
    highs = np.array([h[1] for h in hulls]).reshape(len(steps), nx)

    def arr(values: Any) -> FloatArray:
        return readonly(np.array(values, dtype=np.float64))

    return EpisodeResult(
        job=job,
        states=arr(traj.states),
        controls=arr(traj.controls),
        references=arr(np.asarray(traj.references)[:, 1]),
        stage_cost=arr(traj.stage_costs),
        stage_error=arr(traj.errors),
        violations=int(traj.violations),
        infeasible_steps=int(traj.infeasible_steps),
        fallback_steps=int(traj.fallback_steps),
        set_time=arr(traj.set_times),
        solve_time=arr(traj.solve_times),
        set_area=arr(traj.set_areas),
        set_lower=readonly(lows),
        set_upper=readonly(highs),
        status=tuple(str(s.status) for s in steps),
        fallback_reason=tuple(_reason(s) for s in steps),
        error=None,
        wall_time=wall,
        cpu_time=cpu,
        boundary_margin=margin,
        solver_iterations=arr([_iterations(s) for s in steps]),
        iteration_limit_steps=sum(s.info.get("return_status") == _ITERATION_LIMIT for s in steps),
    )


# ---------------------------------------------------------------------- executors
class SerialExecutor(Executor):
    """An executor that runs each task in the caller's thread at ``submit`` (``workers=1``)."""

    def __init__(self) -> None:
        self._lock = Lock()
        self._shutdown = False

    def submit(self, fn: Callable[..., Any], /, *args: Any, **kwargs: Any) -> Future[Any]:
        """Run ``fn(*args, **kwargs)`` now; the returned future is already done."""
        with self._lock:
            if self._shutdown:
                raise RuntimeError("cannot submit to a SerialExecutor after shutdown.")
        fut: Future[Any] = Future()
        try:
            fut.set_result(fn(*args, **kwargs))
        except BaseException as exc:
            fut.set_exception(exc)
        return fut

    def shutdown(self, wait: bool = True, *, cancel_futures: bool = False) -> None:
        """Refuse further submissions."""
        with self._lock:
            self._shutdown = True


def _check_workers(workers: Any) -> int:
    if workers is None:
        return max(1, os.cpu_count() or 1)
    if isinstance(workers, bool) or not isinstance(workers, (int, np.integer)) or workers < 1:
        raise ValidationError(f"`workers` must be an integer >= 1 or None (all cores); got {workers!r}.")
    return int(workers)


@contextmanager
def default_executor(workers: int | None = None) -> Iterator[Executor]:
    """A process pool of ``workers`` processes (all cores by default); serial for ``workers=1``.

    Worker processes are started with ``spawn``: forking a parent that already runs
    solver or progress-bar threads can deadlock the child.
    """
    n = _check_workers(workers)
    executor: Executor = SerialExecutor() if n == 1 else ProcessPoolExecutor(n, mp_context=get_context("spawn"))
    try:
        yield executor
    finally:
        executor.shutdown(wait=True, cancel_futures=True)


def _weight(job: Job) -> float:
    """A rough relative cost of a job, to submit the longest first (results keep job order)."""
    factor = {"exact": 6.0, "tube": 2.0}.get(job.formulation, 1.0)
    return job.steps * job.horizon * factor * (3.0 if job.env == "dubins" else 1.0)


def run_jobs(
    jobs: Sequence[Job],
    executor: Executor | None = None,
    *,
    workers: int | None = None,
    progress: bool = True,
    fn: Callable[[Job], EpisodeResult] = run_episode,
) -> list[EpisodeResult]:
    """Run ``fn`` on every job through ``executor``; results in the order of ``jobs``.

    Parameters
    ----------
    jobs : sequence of Job
    executor : concurrent.futures.Executor, optional
        Any executor: a process or thread pool, a Dask ``client.get_executor()``. Without
        one, :func:`default_executor` with ``workers`` is created and shut down here.
    workers : int, optional
        Processes of the default executor (ignored when ``executor`` is given).
    progress : bool
        Show one tqdm progress bar per sweep.
    fn : callable
        The episode function (a module-level function so process pools can pickle it).

    Returns
    -------
    list of EpisodeResult
        ``result[i]`` is ``fn(jobs[i])``, whichever order the executor finished them in.
    """
    if executor is None:
        with default_executor(workers) as pool:
            return run_jobs(jobs, pool, progress=progress, fn=fn)
    if not isinstance(executor, Executor):
        raise TypeError(f"`executor` must be a concurrent.futures.Executor; got {type(executor).__name__}.")
    from tqdm.auto import tqdm

    sweeps = list(dict.fromkeys(job.sweep for job in jobs))
    counts = {name: sum(job.sweep == name for job in jobs) for name in sweeps}
    bars = {
        name: tqdm(total=counts[name], desc=name, position=i, disable=not progress, unit="ep", leave=True)
        for i, name in enumerate(sweeps)
    }
    results: list[Any] = [None] * len(jobs)
    order = sorted(range(len(jobs)), key=lambda i: -_weight(jobs[i]))
    try:
        futures = {executor.submit(fn, jobs[i]): i for i in order}
        for fut in as_completed(futures):
            i = futures[fut]
            results[i] = fut.result()
            bars[jobs[i].sweep].update(1)
    finally:
        for bar in bars.values():
            bar.close()
    return results


def machine_info() -> dict[str, Any]:
    """The machine and library versions a run was made with (for ``runs.json``)."""
    import importlib.metadata as md

    versions: dict[str, str | None] = {}
    for pkg in ("milpreach", "numpy", "scipy", "casadi", "highspy", "torch", "matplotlib", "tqdm"):
        try:
            versions[pkg] = md.version(pkg)
        except md.PackageNotFoundError:
            versions[pkg] = None
    return {
        "versions": versions,
        "python": platform.python_version(),
        "platform": platform.platform(),
        "machine": platform.machine(),
        "processor": platform.processor(),
        "cpu_count": os.cpu_count(),
    }
