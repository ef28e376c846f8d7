"""Fit the benchmark NNDMs with torch: an MLP regressing RK4 one-step increments over ``dt``.

:func:`train_system` returns the network, :func:`train_and_save` writes it; the command line
lives in :mod:`milpreach.systems.train` (kept apart so ``python -m`` does not re-import it).
"""

from __future__ import annotations

import datetime as _dt
import json
import math
import platform
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from os import PathLike
from pathlib import Path
from typing import Any

import numpy as np

from milpreach.core.errors import ValidationError
from milpreach.core.network import ReLUNetwork
from milpreach.core.sets import Box
from milpreach.core.validation import FloatArray, check_positive_float, check_positive_int, readonly
from milpreach.core.version import __version__
from milpreach.systems.base import SystemSpec, encode_metadata, get_spec
from milpreach.systems.dynamics import rk4_step

__all__ = [
    "DTYPES",
    "TrainRecipe",
    "TrainResult",
    "relative_mse",
    "sample_increments",
    "system_recipe",
    "train_and_save",
    "train_system",
]

DTYPES = ("float32", "float64")


@dataclass(frozen=True)
class TrainRecipe:
    """Everything that determines a trained network, besides the system and the seed.

    Parameters
    ----------
    hidden : tuple of int
        Hidden layer widths (the paper's shipped models: two layers of 32, small enough for
        exact MILP work; the unicycle's go up to four of 256, see ``SystemSpec.recipe``).
    epochs : int
        Passes over the training sample.
    n_samples : int
        Size of the uniform training sample of ``[x; u]`` over the training domain.
    n_heldout : int
        Size of the fresh held-out sample the reported error is measured on.
    batch_size : int
        Minibatch size (``>= n_samples`` is full batch).
    lr : float
        Peak learning rate of Adam under a one-cycle schedule (warm-up, cosine decay).
    dtype : str
        ``"float64"`` (default, reproducible to the last bit on one machine) or ``"float32"``.
    threads : int
        torch intra-op threads while training (restored afterwards).
    """

    hidden: tuple[int, ...] = (32, 32)
    epochs: int = 300
    n_samples: int = 50_000
    n_heldout: int = 20_000
    batch_size: int = 256
    lr: float = 1e-2
    dtype: str = "float64"
    threads: int = 2

    def __post_init__(self) -> None:
        hidden = tuple(self.hidden) if isinstance(self.hidden, (tuple, list)) else None
        if not hidden or any(isinstance(h, bool) or not isinstance(h, (int, np.integer)) or h < 1 for h in hidden):
            raise ValidationError(f"`hidden` must be a non-empty sequence of integers >= 1; got {self.hidden!r}.")
        object.__setattr__(self, "hidden", tuple(int(h) for h in hidden))
        for name in ("epochs", "n_samples", "n_heldout", "batch_size", "threads"):
            object.__setattr__(self, name, check_positive_int(name, getattr(self, name)))
        object.__setattr__(self, "lr", check_positive_float("lr", self.lr))
        if self.dtype not in DTYPES:
            raise ValidationError(f"`dtype` must be one of {list(DTYPES)}; got {self.dtype!r}.")

    def to_json(self) -> str:
        """The recipe as a JSON object string (stored in the weights file)."""
        return json.dumps(asdict(self), sort_keys=True)


@dataclass(frozen=True, eq=False)
class TrainResult:
    """A trained NNDM right-hand side and how well it fits.

    Attributes
    ----------
    system : str
        Registry name of the system.
    net : ReLUNetwork
        ``f`` taking raw ``[x; u]`` and returning raw ``dx/dt`` (normalization folded in).
    seed : int
    recipe : TrainRecipe
    heldout_rel_mse : float
        ``Σ‖f_net − f_rk4‖² / Σ‖f_rk4‖²`` on a fresh sample of the training domain, with
        ``f_rk4 = (RK4(x, u, dt) − x) / dt``.
    heldout_rel_mse_per_output : ndarray, shape ``(n_x,)``
        The same ratio for each output separately.
    operating_rel_mse : float
        The ratio on a fresh sample of ``X × U`` alone (where the experiments run).
    loss_history : ndarray, shape ``(epochs,)``
        Mean training loss (MSE of the normalized outputs) of each epoch.
    train_seconds : float
        Wall-clock training time.
    metadata : dict
        What :func:`train_and_save` stores beside the weights.
    """

    system: str
    net: ReLUNetwork
    seed: int
    recipe: TrainRecipe
    heldout_rel_mse: float
    heldout_rel_mse_per_output: FloatArray
    operating_rel_mse: float
    loss_history: FloatArray
    train_seconds: float
    metadata: dict[str, Any]

    def metrics(self) -> dict[str, Any]:
        """The numbers worth printing, JSON-ready."""
        return {
            "system": self.system,
            "seed": self.seed,
            "heldout_rel_mse": self.heldout_rel_mse,
            "heldout_rel_mse_per_output": [float(v) for v in self.heldout_rel_mse_per_output],
            "operating_rel_mse": self.operating_rel_mse,
            "final_loss": float(self.loss_history[-1]),
            "train_seconds": self.train_seconds,
        }


# ---------------------------------------------------------------------- data
def sample_increments(spec: SystemSpec, domain: Box, n: int, rng: np.random.Generator) -> tuple[FloatArray, FloatArray]:
    """Uniform samples ``z = [x; u]`` of ``domain`` and their targets ``(RK4(x, u, dt) − x) / dt``.

    Returns
    -------
    Z : ndarray, shape ``(n, n_x + n_u)``
    F : ndarray, shape ``(n, n_x)``
    """
    Z = domain.sample(n, rng)
    nx = spec.state_dim
    x, u = Z[:, :nx], Z[:, nx:]
    return Z, (rk4_step(spec.ode, x, u, spec.dt) - x) / spec.dt


def relative_mse(pred: FloatArray, target: FloatArray, axis: int | None = None) -> Any:
    """``Σ (pred − target)² / Σ target²`` (over everything, or along ``axis``)."""
    return np.sum((pred - target) ** 2, axis=axis) / np.sum(target**2, axis=axis)


# ---------------------------------------------------------------------- training
def _fold_normalization(
    weights: list[FloatArray],
    biases: list[FloatArray],
    in_center: FloatArray,
    in_scale: FloatArray,
    out_mean: FloatArray,
    out_scale: FloatArray,
) -> ReLUNetwork:
    r"""Fold ``z_n = (z − c) / s`` and ``f = y_n σ + m`` into the first and last layer.

    :math:`W_1 (z − c)/s + b_1 = (W_1 / s) z + (b_1 − (W_1 / s) c)` and
    :math:`σ ⊙ (W_L h + b_L) + m = (σ W_L) h + (σ ⊙ b_L + m)`; the ReLUs in between are
    untouched, so the folded network is exactly the trained one on raw inputs.
    """
    ws = [np.array(w, dtype=np.float64) for w in weights]
    bs = [np.array(b, dtype=np.float64) for b in biases]
    W0 = ws[0] / in_scale[None, :]
    bs[0] = bs[0] - W0 @ in_center
    ws[0] = W0
    ws[-1] = out_scale[:, None] * ws[-1]
    bs[-1] = out_scale * bs[-1] + out_mean
    return ReLUNetwork(ws, bs)


def system_recipe(spec: SystemSpec, **overrides: Any) -> TrainRecipe:
    """The recipe of ``spec``'s shipped model (``SystemSpec.recipe`` over the defaults), with ``overrides``.

    An override of None keeps the system's value, so callers can pass optional
    arguments straight through.

    Raises
    ------
    TypeError
        For a name that is not a :class:`TrainRecipe` field.
    """
    fields = {**spec.recipe, **{key: value for key, value in overrides.items() if value is not None}}
    unknown = sorted(set(fields) - set(TrainRecipe.__dataclass_fields__))
    if unknown:
        raise TypeError(f"unknown training recipe field(s): {', '.join(unknown)}.")
    return TrainRecipe(**fields)


def train_system(
    name: str,
    seed: int = 0,
    hidden: Sequence[int] | None = None,
    epochs: int | None = None,
    n_samples: int | None = None,
    *,
    n_heldout: int | None = None,
    batch_size: int | None = None,
    lr: float | None = None,
    dtype: str | None = None,
    threads: int | None = None,
    progress: bool = False,
) -> TrainResult:
    """Train the NNDM right-hand side of a benchmark system.

    The MLP ``Linear-ReLU-...-Linear`` regresses ``(RK4(x, u, dt) − x) / dt`` of the
    system's true ODE with an MSE loss, on a uniform sample of the training domain. Inputs
    are scaled to ``[-1, 1]`` by the domain's centre and half-widths and targets to zero
    mean, unit variance; both maps are folded back into the first and last layers, so the
    returned network takes raw ``[x; u]`` and returns raw ``dx/dt``. Adam, one-cycle
    learning-rate schedule, shuffled minibatches, all on CPU.

    Everything random (data, held-out data, initialization, shuffling) derives from
    ``seed`` through private generators: two runs with the same arguments on one machine
    give the same weights, and torch's global RNG is left alone.

    Parameters
    ----------
    name : str
        A registry name (``"pendulum"``, ``"dubins"``, ``"unicycle-4x256"``, ...; see
        :func:`~milpreach.systems.get_spec`).
    seed : int
        Integer >= 0.
    hidden, epochs, n_samples, n_heldout, batch_size, lr, dtype, threads
        See :class:`TrainRecipe`; None (the default) takes the value of the system's
        shipped recipe (``SystemSpec.recipe``, else the :class:`TrainRecipe` default).
    progress : bool
        Show a tqdm progress bar over epochs.

    Returns
    -------
    TrainResult
    """
    import torch  # training is the only part of milpreach.systems that needs torch

    spec = get_spec(name)
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValidationError(f"`seed` must be an integer >= 0; got {seed!r}.")
    seed = int(seed)
    recipe = system_recipe(
        spec,
        hidden=None if hidden is None else tuple(hidden),
        epochs=epochs,
        n_samples=n_samples,
        n_heldout=n_heldout,
        batch_size=batch_size,
        lr=lr,
        dtype=dtype,
        threads=threads,
    )
    domain = spec.domain
    nx = spec.state_dim
    n_in = nx + spec.control_dim

    # Separate streams so the held-out sample is fresh and does not shift when n_samples does.
    Z, F = sample_increments(spec, domain, recipe.n_samples, np.random.default_rng([seed, 0]))
    in_center = np.array(domain.center)
    in_scale = np.array(domain.radius)
    out_mean = F.mean(axis=0)
    out_std = F.std(axis=0)
    # A constant output (std 0) needs no scaling; dividing by 0 would poison the loss.
    out_scale = np.where(out_std > 1e-12, out_std, 1.0)

    tdtype = torch.float64 if recipe.dtype == "float64" else torch.float32
    gen = torch.Generator().manual_seed(seed)
    widths = (n_in, *recipe.hidden, nx)
    layers: list[Any] = []
    for i in range(len(widths) - 1):
        lin = torch.nn.Linear(widths[i], widths[i + 1], dtype=tdtype)
        # torch's default Linear init, drawn from our generator instead of the global one.
        torch.nn.init.kaiming_uniform_(lin.weight, a=math.sqrt(5), generator=gen)
        bound = 1.0 / math.sqrt(widths[i])
        torch.nn.init.uniform_(lin.bias, -bound, bound, generator=gen)
        layers.append(lin)
        if i < len(widths) - 2:
            layers.append(torch.nn.ReLU())
    model = torch.nn.Sequential(*layers)

    Zn = torch.tensor((Z - in_center) / in_scale, dtype=tdtype)
    Fn = torch.tensor((F - out_mean) / out_scale, dtype=tdtype)
    n = recipe.n_samples
    bs = min(recipe.batch_size, n)
    steps_per_epoch = math.ceil(n / bs)
    opt = torch.optim.Adam(model.parameters(), lr=recipe.lr)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=recipe.lr, total_steps=recipe.epochs * steps_per_epoch)

    from tqdm.auto import tqdm

    history = np.empty(recipe.epochs)
    prev_threads = torch.get_num_threads()
    torch.set_num_threads(recipe.threads)
    start = time.perf_counter()
    try:
        bar = tqdm(range(recipe.epochs), desc=f"train {spec.name}", unit="epoch", disable=not progress)
        for epoch in bar:
            perm = torch.randperm(n, generator=gen)
            total = 0.0
            for j in range(steps_per_epoch):
                idx = perm[j * bs : (j + 1) * bs]
                opt.zero_grad()
                loss = torch.mean((model(Zn[idx]) - Fn[idx]) ** 2)
                loss.backward()
                opt.step()
                sched.step()
                total += float(loss.detach()) * idx.numel()
            history[epoch] = total / n
            if progress:
                bar.set_postfix(loss=f"{history[epoch]:.2e}")
        bar.close()
    finally:
        torch.set_num_threads(prev_threads)
    seconds = time.perf_counter() - start

    linears = [m for m in model if isinstance(m, torch.nn.Linear)]
    net = _fold_normalization(
        [m.weight.detach().to(torch.float64).numpy() for m in linears],
        [m.bias.detach().to(torch.float64).numpy() for m in linears],
        in_center,
        in_scale,
        out_mean,
        out_scale,
    )
    # The folding is pure algebra; check it against torch once so a slip cannot ship.
    with torch.no_grad():
        ref = model(Zn[:256]).to(torch.float64).numpy() * out_scale + out_mean
    got = net.forward(Z[:256])
    tol = 1e-4 if recipe.dtype == "float32" else 1e-9
    if not np.allclose(got, ref, rtol=tol, atol=tol * float(np.abs(ref).max())):
        raise RuntimeError("folding the normalization into the network changed its outputs; this is a bug.")

    Zh, Fh = sample_increments(spec, domain, recipe.n_heldout, np.random.default_rng([seed, 1]))
    Ph = net.forward(Zh)
    xu = Box.product(spec.X, spec.U)
    Zo, Fo = sample_increments(spec, xu, recipe.n_heldout, np.random.default_rng([seed, 2]))
    rel = float(relative_mse(Ph, Fh))
    per = readonly(np.asarray(relative_mse(Ph, Fh, axis=0), dtype=np.float64))
    oper = float(relative_mse(net.forward(Zo), Fo))

    metadata: dict[str, Any] = {
        "system": spec.name,
        "dt": spec.dt,
        "seed": seed,
        "recipe": asdict(recipe),
        "train_domain": {"lower": domain.lower.tolist(), "upper": domain.upper.tolist()},
        "heldout_rel_mse": rel,
        "heldout_rel_mse_per_output": per.tolist(),
        "operating_rel_mse": oper,
        "target": f"(RK4(x, u, dt) - x) / dt of milpreach.systems.dynamics.{getattr(spec.ode, '__name__', 'ode')}",
        "torch_version": torch.__version__,
        "numpy_version": np.__version__,
        "milpreach_version": __version__,
        "python_version": platform.python_version(),
        "date": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "train_seconds": round(seconds, 2),
    }
    return TrainResult(
        system=spec.name,
        net=net,
        seed=seed,
        recipe=recipe,
        heldout_rel_mse=rel,
        heldout_rel_mse_per_output=per,
        operating_rel_mse=oper,
        loss_history=readonly(history),
        train_seconds=seconds,
        metadata=metadata,
    )


def train_and_save(
    name: str,
    out: str | PathLike[str] | None = None,
    seed: int = 0,
    progress: bool = True,
    **recipe: Any,
) -> tuple[Path, dict[str, Any]]:
    """Train with :func:`train_system` and write the network and its metadata to ``.npz``.

    Parameters
    ----------
    name : str
        A registry name, see :func:`train_system`.
    out : path, optional
        Output file; default ``./<name>.npz``. The parent directory must exist. Load it
        with ``milpreach.systems.pendulum(model=out)`` (or ``dubins_car``, or
        ``unicycle(size, model=out)``).
    seed : int
    progress : bool
        tqdm progress bar over epochs.
    **recipe
        Any :class:`TrainRecipe` field (``epochs``, ``n_samples``, ...) over the system's
        shipped recipe; unknown names are errors.

    Returns
    -------
    path : Path
        Where the weights were written.
    metrics : dict
        :meth:`TrainResult.metrics`.
    """
    unknown = sorted(set(recipe) - set(TrainRecipe.__dataclass_fields__))
    if unknown:
        raise TypeError(f"train_and_save() got unexpected keyword argument(s): {', '.join(unknown)}.")
    spec = get_spec(name)
    path = Path(out) if out is not None else Path.cwd() / f"{spec.name}.npz"
    if not path.parent.is_dir():
        raise FileNotFoundError(f"`out` {str(path)!r}: directory {str(path.parent)!r} does not exist.")
    result = train_system(spec.name, seed=seed, progress=progress, **recipe)
    result.net.save(path, **encode_metadata(result.metadata))
    # np.savez appends .npz to a name without it; report the file actually written.
    if path.suffix != ".npz":
        path = path.with_name(path.name + ".npz")
    return path, result.metrics()
