"""The networks and NNDMs the benchmarks run on: the shipped models when they load, else
seeded random networks of the same shapes (3→32→32→2 Pendulum, 5→32→32→3 DubinsCar).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from typing import Any

import numpy as np

from milpreach.control.problem import RobustTracking
from milpreach.core.network import ReLUNetwork
from milpreach.core.nndm import NNDM
from milpreach.core.sets import Box

__all__ = ["Case", "cached_exact", "cases", "random_network", "remember_exact", "shipped"]


def random_network(widths: tuple[int, ...], seed: int = 0) -> ReLUNetwork:
    """A ReLU network with layer sizes ``widths`` and He-scaled normal weights.

    Biases are small (std 0.1) so a fair share of neurons is unstable on unit boxes, which
    is what makes bounding and big-M encoding work.
    """
    rng = np.random.default_rng(seed)
    weights = [rng.normal(size=(m, n)) * np.sqrt(2.0 / n) for n, m in itertools.pairwise(widths)]
    biases = [rng.normal(size=m) * 0.1 for m in widths[1:]]
    return ReLUNetwork(weights, biases)


def random_tracking(seed: int, N: int, eps: float) -> tuple[RobustTracking, np.ndarray, np.ndarray]:
    """The random 4-state, 2-control tracking task of issue 15's targets: ``(problem, x0, reference)``.

    Three hidden layers of 24, weights N(0, 1/fan_in), biases 0.3 N(0, 1) (drawn in that
    order from ``default_rng(seed)``), dt 0.1; Q = Qf = I, R = 0.01 I, X = [-1, 1]^4,
    U = [-2, 2]^2. A second ``default_rng(seed)`` draws ``x0`` in [-0.5, 0.5]^4 and the
    reference at +-0.8..1.2 per coordinate: outside X in some, so the state rows bind.
    """
    rng = np.random.default_rng(seed)
    nx, nu = 4, 2
    widths = [nx + nu, 24, 24, 24, nx]
    Ws = [rng.normal(size=(widths[i + 1], widths[i])) / np.sqrt(widths[i]) for i in range(len(widths) - 1)]
    bs = [0.3 * rng.normal(size=widths[i + 1]) for i in range(len(widths) - 1)]
    prob = RobustTracking(
        NNDM(ReLUNetwork(Ws, bs), nx, 0.1),
        Q=np.eye(nx),
        R=0.01 * np.eye(nu),
        X=Box.linf(np.zeros(nx), 1.0),
        U=Box.linf(np.zeros(nu), 2.0),
        eps=eps,
        horizon=N,
    )
    task = np.random.default_rng(seed)
    x0 = task.uniform(-0.5, 0.5, nx)
    ref = task.uniform(0.8, 1.2, nx) * task.choice([-1.0, 1.0], nx)
    return prob, x0, ref


@dataclass(frozen=True)
class Case:
    """An NNDM to benchmark with a nominal operating point.

    ``x0`` is the initial state (a point), ``u`` the nominal control repeated at every
    step, ``source`` says whether the network is the shipped trained model or random.
    """

    name: str
    dyn: NNDM
    x0: np.ndarray
    u: np.ndarray
    source: str

    def controls(self, horizon: int) -> np.ndarray:
        """Nominal controls ``(horizon, n_u)``."""
        return np.tile(self.u, (horizon, 1))

    def x0_box(self) -> Box:
        """``x0`` as a degenerate box."""
        return Box.point(self.x0)


def shipped(name: str) -> tuple[NNDM | None, str]:
    """The shipped NNDM ``milpreach.systems.<name>()`` and "shipped", or None and why not."""
    try:
        import milpreach.systems as systems

        system = getattr(systems, name)()
        return system.dyn, "shipped"
    except Exception as exc:  # not written yet, weights not trained yet, ...: say so
        return None, f"{type(exc).__name__}: {exc}"


_SHAPES = {
    # name: (widths, state_dim, x0, nominal u)
    "pendulum": ((3, 32, 32, 2), 2, [0.5, 0.0], [0.0]),
    "dubins_car": ((5, 32, 32, 3), 3, [0.2, -0.3, 0.5], [1.0, 0.0]),
}


def cases(random_only: bool = False) -> tuple[list[Case], list[str]]:
    """The Pendulum and DubinsCar cases, shipped models first, and notes on fallbacks.

    Each system gives its shipped model when it loads and a random network of the same
    shape otherwise (the note says why); with ``random_only`` always the random one.
    """
    out: list[Case] = []
    notes: list[str] = []
    for seed, (name, (widths, nx, x0, u)) in enumerate(_SHAPES.items()):
        dyn, why = (None, "random requested") if random_only else shipped(name)
        if dyn is None:
            if not random_only:
                notes.append(f"shipped {name} unavailable ({why}); using a random {'→'.join(map(str, widths))} network")
            dyn = NNDM(random_network(widths, seed=seed), state_dim=nx, dt=0.1)
            source = f"random {'-'.join(map(str, widths))} (seed {seed})"
        else:
            source = "shipped"
        out.append(Case(name, dyn, np.array(x0, dtype=float), np.array(u, dtype=float), source))
    return out, notes


# Exact hulls computed in this process, so that the tightness section reuses the exact
# section's MILP solves instead of repeating them: (system, source, horizon, eps) -> result.
_EXACT: dict[tuple[str, str, int, float], Any] = {}


def remember_exact(case: Case, horizon: int, eps: float, result: Any) -> None:
    """Keep an exact reach result of ``case`` (its boxes serve every shorter horizon too)."""
    _EXACT[(case.name, case.source, horizon, eps)] = result


def cached_exact(case: Case, horizon: int, eps: float) -> Any | None:
    """An exact result of ``case`` covering at least ``horizon`` steps at ``eps``, if one was kept."""
    found = [
        (h, r) for (n, s, h, e), r in _EXACT.items() if (n, s, e) == (case.name, case.source, eps) and h >= horizon
    ]
    return min(found, key=lambda hr: hr[0])[1] if found else None
