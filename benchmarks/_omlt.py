"""The peer baseline for exact hulls: OMLT's big-M ReLU formulation in Pyomo, solved by HiGHS.

The NNDM is unrolled in Pyomo with one OMLT block per step, linked by
:math:`x_{t+1} = x_t + dt\\, f(x_t, u_t)`; OMLT derives every big-M constant by interval
arithmetic from the variable bounds (its only option), and each step's state bounds are the
interval bounds of the previous step's output. Each coordinate of :math:`x_k` is then
minimized and maximized over the first ``k`` steps of the model, through Pyomo's
persistent HiGHS interface (``appsi_highs``; ``SolverFactory('highs')`` gives the same
optimum but rebuilds the HiGHS model for every solve).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from milpreach.core.nndm import NNDM
from milpreach.core.sets import Box

__all__ = ["OmltHull", "omlt_available", "omlt_hull"]


def omlt_available() -> tuple[bool, str]:
    """Whether OMLT, Pyomo and Pyomo's HiGHS interface work here, and why not."""
    try:
        import omlt  # noqa: F401
        import pyomo.environ as pyo
        from pyomo.contrib.appsi.solvers import Highs
    except Exception as exc:
        return False, f"{type(exc).__name__}: {exc}"
    if not Highs().available():
        return False, "pyomo's appsi_highs interface reports HiGHS unavailable"
    _ = pyo
    return True, ""


@dataclass(frozen=True)
class OmltHull:
    """Exact hull of ``x_k`` found through OMLT.

    ``lower``/``upper`` ``(N, n_x)`` are the optima for ``x_1..x_N`` (the dual bound where a solve hit the time limit;
    ``closed`` is False then). Times in seconds: ``build`` is the Pyomo/OMLT model, ``solve``
    the translation to HiGHS and the ``2 n_x N`` solves.
    """

    lower: np.ndarray
    upper: np.ndarray
    build: float
    solve: float
    binaries: int
    nodes: int
    closed: bool
    statuses: tuple[str, ...]

    @property
    def total(self) -> float:
        """Build plus solve seconds."""
        return self.build + self.solve


def _network_block(pyo: Any, dyn: NNDM, lo: np.ndarray, hi: np.ndarray) -> tuple[Any, Any]:
    from omlt import OmltBlock
    from omlt.neuralnet import NetworkDefinition, ReluBigMFormulation
    from omlt.neuralnet.layer import DenseLayer, InputLayer

    net = dyn.net
    definition = NetworkDefinition(scaled_input_bounds={i: (float(lo[i]), float(hi[i])) for i in range(net.n_in)})
    prev: Any = InputLayer([net.n_in])
    definition.add_layer(prev)
    for k, (W, b) in enumerate(zip(net.weights, net.biases, strict=True)):
        # OMLT's DenseLayer weights are (inputs, outputs), the transpose of ours
        layer = DenseLayer(
            prev.output_size,
            [W.shape[0]],
            np.array(W.T),
            np.array(b),
            activation="relu" if k < net.n_layers - 1 else "linear",
        )
        definition.add_layer(layer)
        definition.add_edge(prev, layer)
        prev = layer
    block = OmltBlock()
    return block, (definition, ReluBigMFormulation(definition), prev)


def omlt_hull(
    dyn: NNDM,
    x0: Box,
    controls: list[Box],
    time_limit: float = 60.0,
    gap: float = 1e-9,
    options: dict[str, Any] | None = None,
) -> OmltHull:
    """Min and max of every coordinate of ``x_1..x_N`` (``N = len(controls)``) through OMLT.

    Parameters
    ----------
    dyn : NNDM
    x0 : Box
        Initial state box ``(n_x,)`` (a point is a degenerate box).
    controls : list of Box
        ``[u_t - eps, u_t + eps]`` per step, ``(n_u,)`` each.
    time_limit : float
        Seconds per MILP.
    gap : float
        HiGHS relative and absolute MIP gap (tight, so the optimum is exact to 1e-6).
    options : dict, optional
        More raw HiGHS options (e.g. feasibility tolerances).
    """
    import pyomo.environ as pyo
    from pyomo.contrib.appsi.solvers import Highs

    # OMLT initializes every variable at 0, which Pyomo warns about when 0 is outside the
    # bounds; the warning is about the initial value only, not about the model.
    logging.getLogger("pyomo.core").setLevel(logging.ERROR)
    nx, nu, dt = dyn.state_dim, dyn.control_dim, dyn.dt
    start = time.perf_counter()
    m = pyo.ConcreteModel()
    m.steps = pyo.Block(range(len(controls)))
    x_lo, x_hi = x0.lower.copy(), x0.upper.copy()
    m.x0 = pyo.Var(range(nx), bounds=lambda _m, i: (float(x_lo[i]), float(x_hi[i])))
    x_prev = m.x0
    for t, U in enumerate(controls):
        blk = m.steps[t]
        lo = np.concatenate([x_lo, U.lower])
        hi = np.concatenate([x_hi, U.upper])
        blk.nn, (_definition, formulation, last) = _network_block(pyo, dyn, lo, hi)
        blk.nn.build_formulation(formulation)
        blk.link = pyo.Constraint(range(nx), rule=lambda b, i, xp=x_prev: b.nn.inputs[i] == xp[i])
        # the controls are the OMLT block's own bounded inputs nx..nx+nu-1
        out = blk.nn.layer[id(last)].zhat
        f_lo = np.array([out[i].lb for i in range(nx)])
        f_hi = np.array([out[i].ub for i in range(nx)])
        x_lo, x_hi = x_lo + dt * f_lo, x_hi + dt * f_hi
        blk.x = pyo.Var(range(nx), bounds=lambda _b, i, lo_=x_lo, hi_=x_hi: (float(lo_[i]), float(hi_[i])))
        blk.dyn = pyo.Constraint(range(nx), rule=lambda b, i, xp=x_prev: b.x[i] == xp[i] + dt * b.nn.outputs[i])
        x_prev = blk.x
    _ = nu
    binaries = sum(1 for v in m.component_data_objects(pyo.Var) if v.is_binary())
    build = time.perf_counter() - start

    start = time.perf_counter()
    solver = Highs()
    solver.config.stream_solver = False
    solver.config.time_limit = time_limit
    solver.config.load_solution = False
    solver.highs_options = {"mip_rel_gap": gap, "mip_abs_gap": gap, **(options or {})}
    N = len(controls)
    lower, upper = np.empty((N, nx)), np.empty((N, nx))
    nodes, closed, statuses = 0, True, []
    for k in range(1, N + 1):
        # x_k only depends on steps < k: optimize it over that prefix of the unrolled model
        for t in range(N):
            (m.steps[t].activate if t < k else m.steps[t].deactivate)()
        x_k = m.steps[k - 1].x
        for i in range(nx):
            for sense, dest in ((pyo.minimize, lower), (pyo.maximize, upper)):
                m.obj = pyo.Objective(expr=x_k[i], sense=sense)
                res = solver.solve(m)
                nodes += int(solver._solver_model.getInfo().mip_node_count)
                status = str(res.termination_condition).split(".")[-1]
                statuses.append(status)
                if status != "optimal":
                    closed = False
                # the dual bound is sound whatever the status; at optimality it is the optimum
                dest[k - 1, i] = res.best_objective_bound
                m.del_component(m.obj)
    solve = time.perf_counter() - start
    return OmltHull(lower, upper, build, solve, binaries, nodes, closed, tuple(statuses))
