"""The benchmark systems: sets, costs, tasks, ground-truth dynamics and trained NNDMs.

:data:`SYSTEMS` holds the untrained descriptions (:class:`SystemSpec`); :func:`pendulum`,
:func:`dubins_car` and :func:`unicycle` load the pretrained NNDMs shipped in
``milpreach/systems/models``.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace
from importlib import resources
from os import PathLike
from pathlib import Path
from types import MappingProxyType
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from milpreach.core.errors import ShapeError, ValidationError
from milpreach.core.network import ReLUNetwork
from milpreach.core.nndm import NNDM
from milpreach.core.sets import Box
from milpreach.core.validation import FloatArray, as_float_array, as_matrix, check_finite, check_positive_int, readonly
from milpreach.systems.dynamics import ODE, dubins_ode, pendulum_ode, rk4_step, unicycle_ode
from milpreach.systems.references import (
    DubinsPlanner,
    PendulumReference,
    Planner,
    ReferenceTask,
    UnicycleFigureEight,
    UnicyclePlanner,
)

__all__ = [
    "SYSTEMS",
    "UNICYCLE_SIZES",
    "System",
    "SystemSpec",
    "decode_metadata",
    "dubins_car",
    "dubins_near_constraint_tasks",
    "dubins_tasks",
    "encode_metadata",
    "get_spec",
    "pendulum",
    "pendulum_initial_states",
    "unicycle",
    "unicycle_near_constraint_tasks",
    "unicycle_tasks",
]

#: Sampling time of every benchmark NNDM (s), as in the paper.
DT = 0.1

#: How far the training domain reaches past ``X × U``, as a fraction of each half-width.
#: Closed-loop runs apply ``u + w`` with ``w`` up to ``eps`` (1.0 in the paper) and the
#: ``naive`` formulation lets states cross the boundary of ``X``; a model fitted exactly
#: on ``X × U`` would be extrapolating right where those runs are judged.
TRAIN_MARGIN = 0.1


# ---------------------------------------------------------------------- metadata
def encode_metadata(metadata: Mapping[str, Any]) -> dict[str, str]:
    """JSON-encode every value, the form :meth:`ReLUNetwork.save` stores as strings."""
    return {key: json.dumps(value, sort_keys=True) for key, value in metadata.items()}


def decode_metadata(raw: Mapping[str, str]) -> dict[str, Any]:
    """Inverse of :func:`encode_metadata`; a value that is not JSON stays a string."""
    out: dict[str, Any] = {}
    for key, value in raw.items():
        try:
            out[key] = json.loads(value)
        except json.JSONDecodeError:
            out[key] = value
    return out


def _readonly_matrix(name: str, value: ArrayLike, n: int) -> FloatArray:
    M = as_matrix(name, value, (n, n))
    return readonly(M)


# ---------------------------------------------------------------------- spec
@dataclass(frozen=True, eq=False)
class SystemSpec:
    """A benchmark system without its trained network: what training and loading need.

    Parameters
    ----------
    name : str
        Registry key (``"pendulum"``, ``"dubins"``, ``"unicycle-2x32"``, ...).
    state_dim, control_dim : int
        ``n_x`` and ``n_u``.
    X, U : Box
        State and control constraints, dimensions ``n_x`` and ``n_u``.
    Q, R : array_like, shapes ``(n_x, n_x)`` and ``(n_u, n_u)``
        Stage cost matrices; ``Qf`` (terminal, ``(n_x, n_x)``) defaults to ``Q``.
    ode : callable
        The true continuous-time right-hand side, batched (see :data:`~milpreach.systems.dynamics.ODE`).
    train_domain : Box or None
        Box over ``[x; u]`` the NNDM is fitted on; default ``X × U`` widened by
        :data:`TRAIN_MARGIN` of each half-width.
    dt : float
        Sampling time of the NNDM (s).
    model_file : str
        File name of the shipped weights in ``milpreach/systems/models``.
    default_task : ReferenceTask or None
        The paper's task when it needs no further data (the pendulum); None when a task
        needs a target (the car, see :meth:`System.with_target`).
    task_factory : callable or None
        ``target -> ReferenceTask``; None when the system has no target-based task.
    state_names, control_names : tuple of str
        Labels for tables and plots.
    recipe : mapping
        :class:`~milpreach.systems.TrainRecipe` fields of this system's shipped model
        that differ from the recipe's defaults (e.g. ``hidden``); training uses them
        unless told otherwise. Empty for the paper's two systems.
    """

    name: str
    state_dim: int
    control_dim: int
    X: Box
    U: Box
    Q: FloatArray
    R: FloatArray
    ode: ODE
    Qf: FloatArray | None = None
    train_domain: Box | None = None
    dt: float = DT
    model_file: str = ""
    default_task: ReferenceTask | None = None
    task_factory: Callable[[FloatArray], ReferenceTask] | None = None
    state_names: tuple[str, ...] = ()
    control_names: tuple[str, ...] = ()
    recipe: Mapping[str, Any] = field(default_factory=lambda: MappingProxyType({}))

    def __post_init__(self) -> None:
        object.__setattr__(self, "recipe", MappingProxyType(dict(self.recipe)))
        nx, nu = self.state_dim, self.control_dim
        if self.X.dim != nx or self.X.is_batch:
            raise ShapeError(f"`X` must be one box of dimension {nx} (= `state_dim`); got {self.X!r}.")
        if self.U.dim != nu or self.U.is_batch:
            raise ShapeError(f"`U` must be one box of dimension {nu} (= `control_dim`); got {self.U!r}.")
        object.__setattr__(self, "Q", _readonly_matrix("Q", self.Q, nx))
        object.__setattr__(self, "R", _readonly_matrix("R", self.R, nu))
        Qf = self.Q if self.Qf is None else _readonly_matrix("Qf", self.Qf, nx)
        object.__setattr__(self, "Qf", Qf)
        if self.train_domain is None:
            xu = Box.product(self.X, self.U)
            object.__setattr__(self, "train_domain", Box.linf(xu.center, (1.0 + TRAIN_MARGIN) * xu.radius))
        elif self.train_domain.dim != nx + nu or self.train_domain.is_batch:
            raise ShapeError(
                f"`train_domain` must be one box of dimension {nx + nu} (= state_dim + control_dim); "
                f"got {self.train_domain!r}."
            )

    @property
    def domain(self) -> Box:
        """The training domain over ``[x; u]`` (never None after construction)."""
        assert self.train_domain is not None
        return self.train_domain

    def model_path(self) -> Path:
        """Path of the shipped weights of this system."""
        if not self.model_file:
            raise ValidationError(f"system {self.name!r} ships no pretrained model; pass `model=` a file.")
        ref = resources.files("milpreach.systems").joinpath("models", self.model_file)
        return Path(str(ref))

    def build(self, net: ReLUNetwork, metadata: Mapping[str, Any] | None = None) -> System:
        """The :class:`System` with ``net`` as its NNDM's ``f``.

        Raises
        ------
        ShapeError
            When ``net`` does not map ``[x; u]`` (``n_x + n_u`` inputs) to ``n_x`` outputs.
        """
        if not isinstance(net, ReLUNetwork):
            raise TypeError(f"`net` must be a ReLUNetwork; got {type(net).__name__}.")
        nx, nu = self.state_dim, self.control_dim
        if net.n_in != nx + nu or net.n_out != nx:
            raise ShapeError(
                f"`net` maps {net.n_in} inputs to {net.n_out} outputs; the {self.name} NNDM needs "
                f"{nx + nu} inputs ([x; u]) and {nx} outputs (dx/dt)."
            )
        meta = dict(metadata or {})
        return System(
            spec=self,
            dyn=NNDM(net, nx, self.dt),
            metadata=MappingProxyType(meta),
            task=self.default_task,
        )

    def load(self, model: str | PathLike[str] | None = None) -> System:
        """Load trained weights (default: the shipped ones) into a :class:`System`.

        Parameters
        ----------
        model : path, optional
            A ``.npz`` written by :meth:`ReLUNetwork.save`, e.g. by
            :func:`milpreach.systems.train_and_save`.

        Raises
        ------
        ValidationError
            When the file's metadata names another system or another ``dt``.
        """
        path = self.model_path() if model is None else Path(model)
        net = ReLUNetwork.load(path)
        meta = decode_metadata(ReLUNetwork.load_metadata(path))
        if "system" in meta and meta["system"] != self.name:
            raise ValidationError(
                f"model file {str(path)!r} was trained for system {meta['system']!r}; expected {self.name!r}."
            )
        if "dt" in meta and not np.isclose(float(meta["dt"]), self.dt):
            raise ValidationError(
                f"model file {str(path)!r} was trained with dt = {meta['dt']}; expected dt = {self.dt}."
            )
        try:
            return self.build(net, meta)
        except ShapeError as exc:
            raise ShapeError(f"model file {str(path)!r}: {exc}") from None


# ---------------------------------------------------------------------- system
@dataclass(frozen=True, eq=False)
class System:
    """A benchmark system with its trained NNDM, sets, costs and tracking task.

    Build one with :func:`pendulum`, :func:`dubins_car`, :func:`unicycle` or :meth:`SystemSpec.load`.

    Attributes
    ----------
    spec : SystemSpec
        The untrained description (sets, costs, true dynamics).
    dyn : NNDM
        The trained model ``x+ = x + dt f(x, u + w)``, ``dt = 0.1``.
    metadata : mapping
        What the weights file records: ``seed``, ``recipe`` (a dict), ``heldout_rel_mse``,
        ``torch_version``, ``date``, ... (empty for a network built in memory).
    task : ReferenceTask or None
        The tracking task :meth:`reference` answers from; None for the car until a target
        is given (:meth:`with_target`). The unicycle starts with its figure-eight and
        switches to its point-to-point planner with :meth:`with_target`.
    """

    spec: SystemSpec
    dyn: NNDM
    metadata: Mapping[str, Any] = field(default_factory=lambda: MappingProxyType({}))
    task: ReferenceTask | None = None

    def __repr__(self) -> str:
        return f"System(name={self.name!r}, dyn={self.dyn!r}, task={self.task!r})"

    # ------------------------------------------------------------------ spec facts
    @property
    def name(self) -> str:
        """Registry name of the system."""
        return self.spec.name

    @property
    def X(self) -> Box:
        """State constraint set."""
        return self.spec.X

    @property
    def U(self) -> Box:
        """Control constraint set."""
        return self.spec.U

    @property
    def Q(self) -> FloatArray:
        """Stage state cost, shape ``(n_x, n_x)``, read-only."""
        return self.spec.Q

    @property
    def R(self) -> FloatArray:
        """Stage control cost, shape ``(n_u, n_u)``, read-only."""
        return self.spec.R

    @property
    def Qf(self) -> FloatArray:
        """Terminal state cost, shape ``(n_x, n_x)``, read-only (``Q`` by default)."""
        assert self.spec.Qf is not None
        return self.spec.Qf

    @property
    def train_domain(self) -> Box:
        """Box over ``[x; u]`` the NNDM was fitted on."""
        return self.spec.domain

    @property
    def state_dim(self) -> int:
        """``n_x``."""
        return self.spec.state_dim

    @property
    def control_dim(self) -> int:
        """``n_u``."""
        return self.spec.control_dim

    @property
    def dt(self) -> float:
        """Sampling time (s)."""
        return self.dyn.dt

    # ------------------------------------------------------------------ tasks
    def with_target(self, target: ArrayLike) -> System:
        """The same system tracking ``target`` (the car: ``[p_x^r, p_y^r]`` or ``[p_x^r, p_y^r, α_r]``).

        The unicycle takes ``[p_x^r, p_y^r]`` or ``[p_x^r, p_y^r, v_r, θ_r]`` (see
        :class:`~milpreach.systems.UnicyclePlanner`).

        Raises
        ------
        ValidationError
            For a system whose task has no target (the pendulum).
        """
        if self.spec.task_factory is None:
            raise ValidationError(
                f"system {self.name!r} tracks a fixed reference and takes no target; use `reference(k, x)`."
            )
        return replace(self, task=self.spec.task_factory(as_float_array("target", target)))

    def _task(self) -> ReferenceTask:
        if self.task is None:
            raise ValidationError(
                f"system {self.name!r} has no task yet: its references need a target. "
                f"Use `{self.name}.with_target(target)` or `planner(target)`."
            )
        return self.task

    def reference(self, k: int, x: ArrayLike, horizon: int = 1) -> FloatArray:
        """Reference states ``r_k..r_{k+N}`` of the current task, seen from ``x = x_k``.

        Parameters
        ----------
        k : int
            Step index (>= 0).
        x : array_like, shape ``(n_x,)``
            Current state.
        horizon : int
            ``N >= 1``.

        Returns
        -------
        ndarray, shape ``(horizon + 1, n_x)``
            Row ``i`` is ``r_{k+i}``; see :class:`~milpreach.systems.PendulumReference`,
            :class:`~milpreach.systems.DubinsPlanner`, :class:`~milpreach.systems.UnicycleFigureEight`
            and :class:`~milpreach.systems.UnicyclePlanner` for each task's definition.
        """
        return self._task().refs(k, x, horizon)

    def planner(self, target: ArrayLike | None = None, horizon: int = 1) -> Planner:
        """The ``(k, x_k) -> refs`` callable that closed-loop simulation takes.

        Parameters
        ----------
        target : array_like, optional
            The car's or the unicycle's target (see :meth:`with_target`); must be omitted
            for the pendulum. Without it the unicycle tracks its figure-eight.
        horizon : int
            ``N >= 1``: each call returns ``N + 1`` rows.
        """
        system = self if target is None else self.with_target(target)
        return Planner(system._task(), horizon)

    # ------------------------------------------------------------------ ground truth
    def _xu(self, x: ArrayLike, u: ArrayLike) -> tuple[FloatArray, FloatArray, bool]:
        nx, nu = self.state_dim, self.control_dim
        arrs = []
        for name, value, size in (("x", x, nx), ("u", u, nu)):
            arr = as_float_array(name, value)
            if arr.ndim == 0 and size == 1:
                arr = arr.reshape(1)
            if arr.ndim not in (1, 2) or arr.shape[-1] != size:
                raise ShapeError(f"`{name}` has shape {arr.shape}; expected ({size},) or (batch, {size}).")
            arrs.append(check_finite(name, arr))
        X, U = arrs
        single = X.ndim == 1 and U.ndim == 1
        X2, U2 = np.atleast_2d(X), np.atleast_2d(U)
        n = max(X2.shape[0], U2.shape[0])
        if X2.shape[0] not in (1, n) or U2.shape[0] not in (1, n):
            raise ShapeError(
                f"batch sizes of `x` ({X2.shape[0]}) and `u` ({U2.shape[0]}) do not broadcast; "
                "expected equal sizes or one of them 1."
            )
        return np.broadcast_to(X2, (n, nx)), np.broadcast_to(U2, (n, nu)), single

    def true_dynamics(self, x: ArrayLike, u: ArrayLike) -> FloatArray:
        """The true right-hand side ``dx/dt = f(x, u)`` (RobotZoo.jl's for the paper's systems), which the NNDM fits.

        Parameters
        ----------
        x : array_like, shape ``(n_x,)`` or ``(batch, n_x)``
        u : array_like, shape ``(n_u,)`` or ``(batch, n_u)``; a batch of 1 broadcasts.

        Returns
        -------
        ndarray, shape ``(n_x,)`` or ``(batch, n_x)``
        """
        X, U, single = self._xu(x, u)
        out = self.spec.ode(X, U)
        return out[0] if single else out

    def true_step(self, x: ArrayLike, u: ArrayLike) -> FloatArray:
        """One RK4 step of length ``dt`` of the true ODE, ``u`` held constant; shapes as :meth:`true_dynamics`.

        Angles are not wrapped.
        """
        X, U, single = self._xu(x, u)
        out = rk4_step(self.spec.ode, X, U, self.dt)
        return out[0] if single else out


# ---------------------------------------------------------------------- the registry
_PENDULUM = SystemSpec(
    name="pendulum",
    state_dim=2,
    control_dim=1,
    X=Box([-np.pi, -10.0], [np.pi, 10.0]),
    U=Box([-10.0], [10.0]),
    Q=np.eye(2),
    R=np.array([[0.01]]),
    ode=pendulum_ode,
    model_file="pendulum.npz",
    default_task=PendulumReference(rate=0.12, dt=DT),
    state_names=("theta", "theta_dot"),
    control_names=("tau",),
)

_DUBINS = SystemSpec(
    name="dubins",
    state_dim=3,
    control_dim=2,
    X=Box([-1.0, -1.0, -np.pi], [1.0, 1.0, np.pi]),
    U=Box([-5.0, -5.0], [5.0, 5.0]),
    Q=np.eye(3),
    R=0.01 * np.eye(2),
    ode=dubins_ode,
    model_file="dubins.npz",
    task_factory=DubinsPlanner,
    state_names=("px", "py", "alpha"),
    control_names=("v", "phi"),
)

#: Network sizes of the shipped unicycle NNDMs, ``"<hidden layers>x<width>"``.
UNICYCLE_SIZES = ("2x32", "2x64", "3x128", "4x256")

# Training recipes of the shipped unicycle models (TrainRecipe fields over its defaults:
# 50 000 samples, batch 256, lr 1e-2 one-cycle), each a few minutes on a shared 2-core
# machine. One thread: with two, other processes on the cores slowed an epoch of 4x256
# twenty-fold (19 s against 1 s). float32 for the two big ones, whose float64 epochs are
# 1.6x (3x128) and 2.6x (4x256) slower, with a like fit over the first epochs; 150 epochs
# of 4x256 already fit better than 300 of 3x128. The weights are stored in float64 either way.
_UNICYCLE_RECIPES: dict[str, dict[str, Any]] = {
    "2x32": {"hidden": (32, 32), "threads": 1},
    "2x64": {"hidden": (64, 64), "threads": 1},
    "3x128": {"hidden": (128, 128, 128), "dtype": "float32", "threads": 1},
    "4x256": {"hidden": (256, 256, 256, 256), "dtype": "float32", "epochs": 150, "threads": 1},
}


def _unicycle_spec(size: str) -> SystemSpec:
    """The unicycle with the network size ``size``: one spec per shipped model, same system."""
    return SystemSpec(
        name=f"unicycle-{size}",
        state_dim=4,
        control_dim=2,
        X=Box([-2.0, -2.0, -2.0, -np.pi], [2.0, 2.0, 2.0, np.pi]),
        U=Box([-4.0, -np.pi], [4.0, np.pi]),
        Q=np.eye(4),
        R=0.01 * np.eye(2),
        ode=unicycle_ode,
        model_file=f"unicycle-{size}.npz",
        default_task=UnicycleFigureEight(dt=DT),
        task_factory=UnicyclePlanner,
        state_names=("px", "py", "v", "theta"),
        control_names=("a", "omega"),
        recipe=_UNICYCLE_RECIPES[size],
    )


_UNICYCLES = {f"unicycle-{size}": _unicycle_spec(size) for size in UNICYCLE_SIZES}

#: The benchmark systems by name (read-only): the paper's two and one unicycle per size.
SYSTEMS: Mapping[str, SystemSpec] = MappingProxyType({"pendulum": _PENDULUM, "dubins": _DUBINS, **_UNICYCLES})

_ALIASES = {
    "dubins_car": "dubins",
    "dubinscar": "dubins",
    "unicycle": f"unicycle-{UNICYCLE_SIZES[0]}",
    **{f"unicycle_{size}": f"unicycle-{size}" for size in UNICYCLE_SIZES},
}


def get_spec(name: Any, size: str | None = None) -> SystemSpec:
    """The :class:`SystemSpec` called ``name``.

    Parameters
    ----------
    name : str
        ``"pendulum"``, ``"dubins"`` (or ``"dubins_car"``), ``"unicycle-2x32"``,
        ``"unicycle-2x64"``, ``"unicycle-3x128"``, ``"unicycle-4x256"`` (``_`` for ``-``
        works too; a bare ``"unicycle"`` is ``"unicycle-2x32"``). Case is ignored.
    size : str, optional
        With ``name="unicycle"`` only: the network size, one of :data:`UNICYCLE_SIZES`
        (``get_spec("unicycle", "4x256")`` is ``get_spec("unicycle-4x256")``).

    Raises
    ------
    ValidationError
        For an unknown name or size, or a size given with another name.
    """
    if size is not None:
        if not (isinstance(name, str) and name.lower() == "unicycle"):
            raise ValidationError(f"`size` goes with name 'unicycle' only; got name {name!r} and size {size!r}.")
        return SYSTEMS[f"unicycle-{_check_size(size)}"]
    key = _ALIASES.get(name.lower(), name.lower()) if isinstance(name, str) else ""
    if key not in SYSTEMS:
        raise ValidationError(f"`name` must be one of {sorted(SYSTEMS)}; got {name!r}.")
    return SYSTEMS[key]


def _check_size(size: Any) -> str:
    if not isinstance(size, str) or size not in UNICYCLE_SIZES:
        raise ValidationError(f"`size` must be one of {list(UNICYCLE_SIZES)}; got {size!r}.")
    return size


def pendulum(model: str | PathLike[str] | None = None) -> System:
    """The paper's Pendulum with its trained NNDM (the shipped weights unless ``model`` is given).

    ``x = [θ, θ̇]``, ``u = τ``; ``X = [-π, π] × [-10, 10]``, ``U = [-10, 10]``,
    ``Q = I₂``, ``R = 0.01``; reference :class:`~milpreach.systems.PendulumReference`
    (``θ_r = 0.12 k dt``, ``θ̇_r = 0.12``).
    """
    return _PENDULUM.load(model)


def dubins_car(model: str | PathLike[str] | None = None, target: ArrayLike | None = None) -> System:
    """The paper's DubinsCar with its trained NNDM (the shipped weights unless ``model`` is given).

    ``x = [p_x, p_y, α]``, ``u = [v, φ]``; ``|p_x|, |p_y| <= 1``, ``|α| <= π``,
    ``|v|, |φ| <= 5``; ``Q = I₃``, ``R = 0.01 I₂``. Its references come from the
    :class:`~milpreach.systems.DubinsPlanner` towards ``target``; without a target, give one
    later with :meth:`System.with_target` or :meth:`System.planner`.
    """
    car = _DUBINS.load(model)
    return car if target is None else car.with_target(target)


def unicycle(size: str = "2x32", model: str | PathLike[str] | None = None, target: ArrayLike | None = None) -> System:
    """A unicycle with speed as a state, with the trained NNDM of network size ``size``.

    ``x = [p_x, p_y, v, θ]``, ``u = [a, ω]``, ground truth
    ``ṡ = (v cos θ, v sin θ, a, ω)`` (:func:`~milpreach.systems.dynamics.unicycle_ode`)
    and ``x+ = x + 0.1 f(x, u)`` like the paper's systems. ``|p_x|, |p_y| <= 2`` m,
    ``|v| <= 2`` m/s (reversing allowed), ``|θ| <= π``; ``|a| <= 4`` m/s²,
    ``|ω| <= π`` rad/s; ``Q = I₄``, ``R = 0.01 I₂`` (the car's weights, one more state).

    Its default task is the :class:`~milpreach.systems.UnicycleFigureEight` reference
    (``reference(k, x, horizon)`` works at once); with ``target`` (or later
    :meth:`System.with_target`) it follows the point-to-point
    :class:`~milpreach.systems.UnicyclePlanner` instead, as in :func:`unicycle_tasks` and
    :func:`unicycle_near_constraint_tasks`.

    Parameters
    ----------
    size : {"2x32", "2x64", "3x128", "4x256"}
        ``<hidden layers>x<width>`` of the shipped network (:data:`UNICYCLE_SIZES`); each
        is its own registry entry ``"unicycle-<size>"``.
    model : path, optional
        Weights to load instead of the shipped ones (trained for the same size's spec).
    target : array_like, optional
        ``[p_x^r, p_y^r]`` or ``[p_x^r, p_y^r, v_r, θ_r]`` for the planner.

    Raises
    ------
    ValidationError
        For a size not in :data:`UNICYCLE_SIZES`.
    """
    uni = get_spec("unicycle", size).load(model)
    return uni if target is None else uni.with_target(target)


# ---------------------------------------------------------------------- experiment tasks
def _rng(seed: Any) -> np.random.Generator:
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValidationError(f"`seed` must be an integer >= 0; got {seed!r}.")
    return np.random.default_rng(int(seed))


def pendulum_initial_states(n: int, seed: int = 0) -> FloatArray:
    """The paper's pendulum starts: ``θ ~ U[-π/2, π/2]``, ``θ̇ = 0``.

    Returns
    -------
    ndarray, shape ``(n, 2)``
    """
    n = check_positive_int("n", n)
    rng = _rng(seed)
    theta = rng.uniform(-np.pi / 2, np.pi / 2, size=n)
    return np.stack([theta, np.zeros(n)], axis=1)


def dubins_tasks(n: int, seed: int = 0) -> tuple[FloatArray, FloatArray]:
    """Random start/target pairs of the paper: positions uniform in ``[-1, 1]²``, ``α = 0``.

    Task ``j`` depends on ``seed`` and ``j`` only, not on ``n``: the first ``m`` tasks of
    ``dubins_tasks(n, seed)`` are ``dubins_tasks(m, seed)``, so a run on fewer episodes
    (the quick reproduction) runs the first tasks of the full one.

    Returns
    -------
    starts, targets : ndarray, shape ``(n, 3)``
        Row ``j`` is the start state and the target state ``[p_x^r, p_y^r, 0]`` of task ``j``.
    """
    n = check_positive_int("n", n)
    rng = _rng(seed)
    # one row [start p_x, start p_y, target p_x, target p_y] per task, drawn in task order
    draws = rng.uniform(-1.0, 1.0, size=(n, 4))
    zeros = np.zeros((n, 1))
    return np.hstack([draws[:, :2], zeros]), np.hstack([draws[:, 2:], zeros])


def dubins_near_constraint_tasks(
    n: int, seed: int = 0, *, target_on_boundary: bool = False
) -> tuple[FloatArray, FloatArray]:
    """Tasks along the top edge ``p_y = 1`` of ``X`` (the paper's near-constraint comparison).

    Start ``p_x ~ U[-0.9, -0.5]``, target ``p_x ~ U[0.5, 0.9]``, both ``p_y ~ U[0.85, 0.95]``
    (drawn independently), ``α = 0``: the straight path runs within 0.15 of the constraint.
    Task ``j`` depends on ``seed`` and ``j`` only (as in :func:`dubins_tasks`).

    Parameters
    ----------
    n : int
        Number of tasks.
    seed : int
    target_on_boundary : bool
        Put every target on the constraint, ``p_y^r = 1``, keeping the same starts and
        target ``p_x`` (the same draws): the planner's reference then climbs towards
        the boundary instead of staying at least 0.05 below it.

    Returns
    -------
    starts, targets : ndarray, shape ``(n, 3)``
    """
    n = check_positive_int("n", n)
    if not isinstance(target_on_boundary, (bool, np.bool_)):
        raise ValidationError(f"`target_on_boundary` must be True or False; got {target_on_boundary!r}.")
    rng = _rng(seed)
    # one row [start p_x, start p_y, target p_x, target p_y] in [0, 1) per task, in task order
    u = rng.uniform(0.0, 1.0, size=(n, 4))
    start_x, target_x = -0.9 + 0.4 * u[:, 0], 0.5 + 0.4 * u[:, 2]
    start_y, target_y = 0.85 + 0.1 * u[:, 1], 0.85 + 0.1 * u[:, 3]
    if target_on_boundary:
        target_y = np.full(n, float(_DUBINS.X.upper[1]))
    zeros = np.zeros(n)
    return np.stack([start_x, start_y, zeros], axis=1), np.stack([target_x, target_y, zeros], axis=1)


# The unicycle's position box is [-_UNI_POS, _UNI_POS]²; its tasks are the car's scaled to it.
_UNI_POS = float(_UNICYCLES[f"unicycle-{UNICYCLE_SIZES[0]}"].X.upper[0])


def unicycle_tasks(n: int, seed: int = 0) -> tuple[FloatArray, FloatArray]:
    """Random start/target pairs for the unicycle planner, :func:`dubins_tasks` scaled to its ``X``.

    Positions uniform in ``[-1.5, 1.5]²`` (three quarters of ``X``'s ``[-2, 2]²``, so the
    planner's straight path keeps 0.5 m from the walls), ``v = 0`` and ``θ = 0``. Task ``j``
    depends on ``seed`` and ``j`` only, not on ``n``.

    Returns
    -------
    starts, targets : ndarray, shape ``(n, 4)``
        Row ``j`` is the start state and the target state ``[p_x^r, p_y^r, 0, 0]`` of task ``j``.
    """
    n = check_positive_int("n", n)
    rng = _rng(seed)
    # one row [start p_x, start p_y, target p_x, target p_y] per task, drawn in task order
    draws = rng.uniform(-0.75 * _UNI_POS, 0.75 * _UNI_POS, size=(n, 4))
    zeros = np.zeros((n, 2))
    return np.hstack([draws[:, :2], zeros]), np.hstack([draws[:, 2:], zeros])


def unicycle_near_constraint_tasks(
    n: int, seed: int = 0, *, target_on_boundary: bool = False
) -> tuple[FloatArray, FloatArray]:
    """Tasks along the top edge ``p_y = 2`` of the unicycle's ``X``: :func:`dubins_near_constraint_tasks` scaled by 2.

    Start ``p_x ~ U[-1.8, -1.0]``, target ``p_x ~ U[1.0, 1.8]``, both ``p_y ~ U[1.7, 1.9]``
    (drawn independently), ``v = θ = 0``: the planner's straight path runs within 0.3 m
    of the constraint, at the planner's 1 m/s. Task ``j`` depends on ``seed`` and ``j``
    only.

    Parameters
    ----------
    n : int
        Number of tasks.
    seed : int
    target_on_boundary : bool
        Put every target on the constraint, ``p_y^r = 2``, with the same draws otherwise.

    Returns
    -------
    starts, targets : ndarray, shape ``(n, 4)``
    """
    n = check_positive_int("n", n)
    if not isinstance(target_on_boundary, (bool, np.bool_)):
        raise ValidationError(f"`target_on_boundary` must be True or False; got {target_on_boundary!r}.")
    rng = _rng(seed)
    # one row [start p_x, start p_y, target p_x, target p_y] in [0, 1) per task, in task order
    u = rng.uniform(0.0, 1.0, size=(n, 4))
    scale = _UNI_POS
    start_x, target_x = scale * (-0.9 + 0.4 * u[:, 0]), scale * (0.5 + 0.4 * u[:, 2])
    start_y, target_y = scale * (0.85 + 0.1 * u[:, 1]), scale * (0.85 + 0.1 * u[:, 3])
    if target_on_boundary:
        target_y = np.full(n, scale)
    zeros = np.zeros(n)
    return (
        np.stack([start_x, start_y, zeros, zeros], axis=1),
        np.stack([target_x, target_y, zeros, zeros], axis=1),
    )
