"""Settings of every experiment of the paper's Section 5, as frozen values.

:func:`full_config` is the paper's protocol; :func:`quick_config` runs the same code path on
fewer episodes. Every seed is fixed here, so a rerun gives the same numbers.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from milpreach.core.errors import ValidationError
from milpreach.core.validation import check_nonneg_float, check_positive_float, check_positive_int

__all__ = [
    "ENVS",
    "EXACT",
    "EXACT_HORIZONS",
    "HEADINGS",
    "NAIVE",
    "PLANTS",
    "REACH",
    "TASK_KINDS",
    "TUBE",
    "FeedbackConfig",
    "Method",
    "ReproductionConfig",
    "SweepConfig",
    "episode_seed",
    "full_config",
    "quick_config",
]

#: Environment names: the shipped Pendulum and DubinsCar NNDMs.
ENVS = ("pendulum", "dubins")
#: ``"nndm"``: the closed loop runs on the NNDM itself (the paper); ``"true"``: on the
#: RobotZoo ODE integrated with RK4 (model mismatch).
PLANTS = ("nndm", "true")
#: ``"paper"``: the paper's random tasks; ``"near-constraint"``: DubinsCar tasks near ``p_y = 1``
#: (Table 3, the reading of the issue: start and target ``p_y`` in ``[0.85, 0.95]``);
#: ``"near-constraint-edge"``: the same starts with every target on ``p_y = 1`` (ours: with the
#: first kind no state can come within 0.04 of the boundary, see ``table3-edge``).
TASK_KINDS = ("paper", "near-constraint", "near-constraint-edge")
#: Readings of the paper's planner heading, see :class:`~milpreach.systems.DubinsPlanner`.
HEADINGS = ("atan2", "arctan")


@dataclass(frozen=True)
class Method:
    """A controller: an MPC formulation and the solver that runs it.

    Parameters
    ----------
    formulation : str
        ``"reach"``, ``"tube"``, ``"naive"``, ``"exact"`` (see the MPC formulations table).
    solver : str
        ``"ipopt"`` or ``"highs"``.
    """

    formulation: str
    solver: str

    def __post_init__(self) -> None:
        for name in ("formulation", "solver"):
            value = getattr(self, name)
            if not isinstance(value, str) or not value:
                raise ValidationError(f"`{name}` must be a non-empty string; got {value!r}.")

    @property
    def label(self) -> str:
        """``"formulation/solver"``, the name used in tables and figures."""
        return f"{self.formulation}/{self.solver}"


TUBE = Method("tube", "ipopt")
REACH = Method("reach", "ipopt")
NAIVE = Method("naive", "ipopt")
EXACT = Method("exact", "highs")


def _choice(name: str, value: Any, allowed: tuple[str, ...]) -> str:
    if value not in allowed:
        raise ValidationError(f"`{name}` must be one of {', '.join(map(repr, allowed))}; got {value!r}.")
    return str(value)


def _floats(name: str, values: Any) -> tuple[float, ...]:
    try:
        items = tuple(values)
    except TypeError:
        raise ValidationError(f"`{name}` must be a sequence of numbers >= 0; got {values!r}.") from None
    if not items:
        raise ValidationError(f"`{name}` must hold at least one value; got an empty sequence.")
    return tuple(check_nonneg_float(f"{name}[{i}]", v) for i, v in enumerate(items))


def _ints(name: str, values: Any) -> tuple[int, ...]:
    try:
        items = tuple(values)
    except TypeError:
        raise ValidationError(f"`{name}` must be a sequence of integers >= 1; got {values!r}.") from None
    if not items:
        raise ValidationError(f"`{name}` must hold at least one value; got an empty sequence.")
    return tuple(check_positive_int(f"{name}[{i}]", v) for i, v in enumerate(items))


def _seed(name: str, value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 0:
        raise ValidationError(f"`{name}` must be an integer >= 0; got {value!r}.")
    return int(value)


@dataclass(frozen=True)
class SweepConfig:
    """One sweep: every (eps, method, horizon, episode) of one environment and task set.

    Parameters
    ----------
    name : str
        Experiment name, used in tables, file names and ``runs.json``.
    env : {"pendulum", "dubins"}
    episodes : int
        Number of tasks (initial states, or start/target pairs).
    steps : int
        Closed-loop steps per episode.
    eps : tuple of float
        Perturbation radii ``|w|_inf <= eps``.
    methods : tuple of Method
        Controllers to compare; every one runs on the same tasks and perturbation seeds.
    horizons : tuple of int
        MPC horizons ``N`` (the paper: 1).
    tasks : {"paper", "near-constraint", "near-constraint-edge"}
    plants : tuple of {"nndm", "true"}
        Simulated plants; with both, every controller runs on the NNDM and on the true
        ODE from the same tasks and perturbation seeds (the model-mismatch comparison).
    seed : int
        Draws the tasks and, with the episode index, each episode's perturbations.
    method_episodes : tuple of (str, int)
        Per-method caps on the number of episodes, by ``Method.label``: a slow controller
        (``exact/highs``) runs on the first ``n`` tasks only.
    method_horizons : tuple of (str, tuple of int)
        Per-method horizons, by ``Method.label``, replacing ``horizons`` for that method
        (the exact MILP step grows steeply with ``N``).
    heading : {"atan2", "arctan"}
        How the DubinsCar planner reads the paper's heading formula
        (:class:`~milpreach.systems.DubinsPlanner`): the direction to the target
        (default), or the literal arctan of the slope (a target behind is reached in
        reverse). The two agree on the near-constraint tasks (targets ahead).
    """

    name: str
    env: str
    episodes: int
    steps: int
    eps: tuple[float, ...]
    methods: tuple[Method, ...]
    horizons: tuple[int, ...] = (1,)
    tasks: str = "paper"
    plants: tuple[str, ...] = ("nndm",)
    seed: int = 0
    method_episodes: tuple[tuple[str, int], ...] = ()
    method_horizons: tuple[tuple[str, tuple[int, ...]], ...] = ()
    heading: str = "atan2"

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name:
            raise ValidationError(f"`name` must be a non-empty string; got {self.name!r}.")
        _choice("env", self.env, ENVS)
        _choice("tasks", self.tasks, TASK_KINDS)
        _choice("heading", self.heading, HEADINGS)
        if self.tasks != "paper" and self.env != "dubins":
            raise ValidationError(f"`tasks` {self.tasks!r} exists for env 'dubins' only; got env {self.env!r}.")
        plants = tuple(self.plants) if isinstance(self.plants, (tuple, list)) else (self.plants,)
        if not plants:
            raise ValidationError("`plants` must hold at least one of 'nndm', 'true'; got an empty sequence.")
        object.__setattr__(self, "plants", tuple(_choice(f"plants[{i}]", p, PLANTS) for i, p in enumerate(plants)))
        object.__setattr__(self, "episodes", check_positive_int("episodes", self.episodes))
        object.__setattr__(self, "steps", check_positive_int("steps", self.steps))
        object.__setattr__(self, "eps", _floats("eps", self.eps))
        object.__setattr__(self, "horizons", _ints("horizons", self.horizons))
        object.__setattr__(self, "seed", _seed("seed", self.seed))
        methods = tuple(self.methods)
        if not methods or not all(isinstance(m, Method) for m in methods):
            raise ValidationError(f"`methods` must be a non-empty sequence of Method; got {self.methods!r}.")
        object.__setattr__(self, "methods", methods)
        caps = tuple(
            (str(label), check_positive_int(f"method_episodes[{label!r}]", n)) for label, n in self.method_episodes
        )
        object.__setattr__(self, "method_episodes", caps)
        per_method = tuple((str(label), _ints(f"method_horizons[{label!r}]", hs)) for label, hs in self.method_horizons)
        object.__setattr__(self, "method_horizons", per_method)

    def episodes_for(self, method: Method) -> int:
        """How many episodes ``method`` runs (its cap, or ``episodes``)."""
        cap = dict(self.method_episodes).get(method.label, self.episodes)
        return min(cap, self.episodes)

    def horizons_for(self, method: Method) -> tuple[int, ...]:
        """The horizons ``method`` runs (its own, or ``horizons``)."""
        return dict(self.method_horizons).get(method.label, self.horizons)

    def without(self, method: Method) -> SweepConfig:
        """The same sweep without ``method`` (used when a controller is not available)."""
        return replace(self, methods=tuple(m for m in self.methods if m != method))

    def scaled(self, episodes: int) -> SweepConfig:
        """The same sweep on ``episodes`` tasks (per-method caps kept, and clipped to ``episodes``)."""
        caps = tuple((label, min(n, episodes)) for label, n in self.method_episodes)
        return replace(self, episodes=episodes, method_episodes=caps)


@dataclass(frozen=True)
class FeedbackConfig:
    r"""The DubinsCar reachable set over a long horizon, with and without a feedback gain.

    The nominal trajectory starts at ``x0`` and holds ``nominal_control``; the perturbed
    closed loop applies :math:`u_k = \hat u_k + G_k (x_k - \hat x_k) + w_k`,
    :math:`|w_k|_\infty \le \varepsilon`. ``G_k`` is the discrete LQR gain of the mean of the
    upper and lower one-step linear bounds, with weights ``lqr_q`` I and ``lqr_r`` I (by
    default the DubinsCar task's own weights, Q = I and R = 0.01 I).

    Parameters
    ----------
    steps : int
        Horizon (the paper: 35).
    eps : float
        Perturbation radius (the paper: 0.01).
    x0 : tuple of float, length 3
        Initial state ``[p_x, p_y, α]``.
    nominal_control : tuple of float, length 2
        ``[v, φ]`` held along the nominal trajectory.
    lqr_q, lqr_r : float
        LQR weights of the gain design.
    """

    steps: int = 35
    eps: float = 0.01
    x0: tuple[float, ...] = (-0.8, 0.0, 0.0)
    nominal_control: tuple[float, ...] = (0.45, 0.0)
    lqr_q: float = 1.0
    lqr_r: float = 0.01

    def __post_init__(self) -> None:
        object.__setattr__(self, "steps", check_positive_int("steps", self.steps))
        object.__setattr__(self, "eps", check_nonneg_float("eps", self.eps))
        x0 = tuple(float(v) for v in self.x0)
        u = tuple(float(v) for v in self.nominal_control)
        if len(x0) != 3 or not np.all(np.isfinite(x0)):
            raise ValidationError(f"`x0` must be 3 finite numbers [px, py, alpha]; got {self.x0!r}.")
        if len(u) != 2 or not np.all(np.isfinite(u)):
            raise ValidationError(f"`nominal_control` must be 2 finite numbers [v, phi]; got {self.nominal_control!r}.")
        object.__setattr__(self, "x0", x0)
        object.__setattr__(self, "nominal_control", u)
        object.__setattr__(self, "lqr_q", check_positive_float("lqr_q", self.lqr_q))
        object.__setattr__(self, "lqr_r", check_positive_float("lqr_r", self.lqr_r))


@dataclass(frozen=True)
class ReproductionConfig:
    """Every experiment of the reproduction.

    Parameters
    ----------
    name : str
        ``"full"`` or ``"quick"`` (or a user's name).
    sweeps : tuple of SweepConfig
        Table 1 (``table1-pendulum``, ``table1-dubins``; Table 2 and the set-area and
        trajectory figures are read from them), Table 3 (``table3``, and ``table3-edge`` on
        the targets moved onto the boundary), the horizon study
        (``horizon-*``) and the model-mismatch runs (``mismatch-*``).
    feedback : FeedbackConfig
    timing_eps : float
        The ``eps`` of Table 2 (the paper: 0.1).
    trajectory_eps : float
        The ``eps`` of the trajectory figures (the paper: 0.1).
    """

    name: str
    sweeps: tuple[SweepConfig, ...]
    feedback: FeedbackConfig = field(default_factory=FeedbackConfig)
    timing_eps: float = 0.1
    trajectory_eps: float = 0.1

    def __post_init__(self) -> None:
        names = [s.name for s in self.sweeps]
        if len(set(names)) != len(names):
            raise ValidationError(f"sweep names must be unique; got {names}.")

    def sweep(self, name: str) -> SweepConfig | None:
        """The sweep called ``name``, or None."""
        return next((s for s in self.sweeps if s.name == name), None)

    def without(self, method: Method) -> ReproductionConfig:
        """The configuration with ``method`` removed from every sweep (dropping empty sweeps)."""
        sweeps = tuple(s.without(method) for s in self.sweeps if any(m != method for m in s.methods))
        return replace(self, sweeps=sweeps)


def episode_seed(sweep_seed: int, episode: int) -> int:
    """The perturbation seed of one episode.

    It depends on the sweep and the episode only, so every method and every ``eps`` of a
    sweep sees the same normalized perturbation sequence (paired comparisons).
    """
    return int(np.random.SeedSequence([sweep_seed, episode]).generate_state(1)[0])


#: The exact step at N = 5 takes about 2 s (Pendulum) and 6 s (DubinsCar) per step in the
#: benchmark (benchmarks/results.md), against 0.07 s and 0.35 s at N = 3: N = 5 would add
#: about 18 CPU-minutes (5 episodes of each system) to a full protocol of 2 minutes, so the
#: horizon study runs ``exact`` at N = 1 and 3 only.
EXACT_HORIZONS = (1, 3)


def full_config() -> ReproductionConfig:
    """The paper's protocol (Section 5): 50 Pendulum and 20 DubinsCar episodes per setting."""
    exact_horizons = (("exact/highs", EXACT_HORIZONS),)
    return ReproductionConfig(
        name="full",
        sweeps=(
            SweepConfig(
                "table1-pendulum",
                "pendulum",
                episodes=50,
                steps=50,
                eps=(1.0, 0.1, 0.01),
                methods=(TUBE, REACH, EXACT),
                seed=1,
            ),
            SweepConfig(
                "table1-dubins",
                "dubins",
                episodes=20,
                steps=20,
                eps=(0.1, 0.01, 0.001),
                methods=(TUBE, REACH, EXACT),
                seed=2,
            ),
            SweepConfig(
                "table3",
                "dubins",
                episodes=20,
                steps=20,
                eps=(1.0, 0.1, 0.01),
                methods=(NAIVE, REACH, EXACT),
                tasks="near-constraint",
                seed=3,
            ),
            # Ours, beside Table 3: the same starts, target p_x and perturbations (seed 3),
            # every target moved onto the boundary p_y = 1.
            SweepConfig(
                "table3-edge",
                "dubins",
                episodes=20,
                steps=20,
                eps=(1.0, 0.1, 0.01),
                methods=(NAIVE, REACH, EXACT),
                tasks="near-constraint-edge",
                seed=3,
            ),
            SweepConfig(
                "horizon-pendulum",
                "pendulum",
                episodes=10,
                steps=50,
                eps=(0.1,),
                methods=(REACH, EXACT),
                horizons=(1, 3, 5),
                seed=4,
                method_episodes=(("exact/highs", 5),),
                method_horizons=exact_horizons,
            ),
            SweepConfig(
                "horizon-dubins",
                "dubins",
                episodes=10,
                steps=20,
                eps=(0.1,),
                methods=(REACH, EXACT),
                horizons=(1, 3, 5),
                seed=5,
                method_episodes=(("exact/highs", 5),),
                method_horizons=exact_horizons,
            ),
            SweepConfig(
                "mismatch-pendulum",
                "pendulum",
                episodes=20,
                steps=50,
                eps=(0.1,),
                methods=(TUBE, REACH, EXACT),
                plants=("nndm", "true"),
                seed=1,
            ),
            SweepConfig(
                "mismatch-dubins",
                "dubins",
                episodes=20,
                steps=20,
                eps=(0.1,),
                methods=(TUBE, REACH, EXACT),
                plants=("nndm", "true"),
                seed=2,
            ),
        ),
    )


def quick_config() -> ReproductionConfig:
    """The same experiments on a few episodes each (about two minutes on two idle cores)."""
    full = full_config()
    episodes = {
        "table1-pendulum": 4,
        "table1-dubins": 3,
        "table3": 3,
        "table3-edge": 3,
        "horizon-pendulum": 1,
        "horizon-dubins": 1,
        "mismatch-pendulum": 2,
        "mismatch-dubins": 2,
    }
    return replace(full, name="quick", sweeps=tuple(s.scaled(episodes[s.name]) for s in full.sweeps))
