"""Branch and bound section: ``analysis.bab.maximize`` against HiGHS's and SCIP's MIP on the same big-M MILP.

The problem is ``max c . f(x)`` over an input box for plain random ReLU networks; the
MILP is ``encoders.network.encode_network`` (CROWN big-M constants). A time counts only
when the run closed and the two optima agree to the gap tolerance.
"""

from __future__ import annotations

import importlib.util
from dataclasses import dataclass

import numpy as np

from benchmarks._config import Config
from benchmarks._report import Section, Table, Target
from benchmarks._timing import timed_once
from milpreach.analysis.bab import maximize
from milpreach.bounds.crown import crown_preactivations
from milpreach.core.network import ReLUNetwork
from milpreach.core.sets import Box
from milpreach.encoders.network import encode_network
from milpreach.milp.result import MILPResult
from milpreach.solvers.highs import solve_milp

__all__ = ["BabCase", "bab_cases", "run"]

#: Gap tolerances on every side (absolute and relative).
GAP = 1e-6
#: The issue's target for the 6x50 network (seconds).
TARGET_S = 5.0


@dataclass(frozen=True)
class BabCase:
    """A network, a box and an objective ``c``."""

    name: str
    net: ReLUNetwork
    box: Box
    c: np.ndarray

    @property
    def unstable(self) -> int:
        """Neurons unstable under CROWN on the box (the MILP's binaries)."""
        pre, _, _ = crown_preactivations(self.net, self.box.lower[None], self.box.upper[None], output=False)
        return sum(int(((lo < 0) & (hi > 0)).sum()) for lo, hi in pre)


def _net(seed: int, widths: list[int], scale: float = 1.0, bias: float = 0.5) -> ReLUNetwork:
    """Gaussian weights ``scale / sqrt(fan_in)`` and biases of std ``bias``, layer by layer from ``seed``."""
    rng = np.random.default_rng(seed)
    n = len(widths) - 1
    weights = [rng.normal(size=(widths[i + 1], widths[i])) * scale / np.sqrt(widths[i]) for i in range(n)]
    biases = [rng.normal(size=widths[i + 1]) * bias for i in range(n)]
    return ReLUNetwork(weights, biases)


def bab_cases(mode: str) -> list[BabCase]:
    """The issue's 6x50 network (5 inputs, box ``[-0.17, 0.17]^5``: 110 unstable neurons) and smaller ones."""
    small = [
        BabCase("5-20-20-1", _net(1, [5, 20, 20, 1]), Box.linf(np.zeros(5), 0.5), np.ones(1)),
        BabCase("4-30x3-2", _net(2, [4, 30, 30, 30, 2]), Box.linf(np.zeros(4), 0.3), np.array([1.0, -1.0])),
        BabCase("5-50x4-1", _net(3, [5, 50, 50, 50, 50, 1]), Box.linf(np.zeros(5), 0.15), np.ones(1)),
    ]
    big = BabCase("5-50x6-1", _net(0, [5, *[50] * 6, 1]), Box.linf(np.zeros(5), 0.17), np.ones(1))
    if mode == "tiny":
        return small[:1]
    return [big, *small]


def _mip(case: BabCase, backend: str, time_limit: float) -> MILPResult:
    enc = encode_network(case.net, case.box)
    model = enc.model.with_objective(enc.output_objective(-case.c))
    if backend == "scip":
        from milpreach.solvers.backends import solve_scip

        return solve_scip(model, time_limit=time_limit, mip_rel_gap=GAP)
    return solve_milp(model, time_limit=time_limit, mip_rel_gap=GAP, mip_abs_gap=GAP)


def run(cfg: Config) -> Section:
    """Time ``maximize`` (median of repeats) and each MIP solver (once, time-limited) per case."""
    cases = bab_cases(cfg.mode)
    repeats = {"full": 5, "quick": 3}.get(cfg.mode, 1)
    mip_limit = {"full": 300.0, "quick": 60.0}.get(cfg.mode, 5.0)
    backends = ["highs"] + (["scip"] if importlib.util.find_spec("pyscipopt") is not None else [])
    rows = []
    targets = []
    notes = [
        "max c . f(x) over the box; networks: Gaussian weights scale/sqrt(fan_in) (scale 1), Gaussian biases "
        "of std 0.5, numpy default_rng(seed) layer by layer (benchmarks/bab.py:_net); 5-50x6-1 is seed 0 on "
        "[-0.17, 0.17]^5, chosen so that 110 neurons are unstable under CROWN",
        f"every side stops at a gap of {GAP:g} (absolute and relative); bab: median of {repeats} runs; "
        f"MIP solvers: one run each on encode_network's big-M MILP, time limit {mip_limit:g} s (a run at its "
        "limit shows its gap and does not count as a time)",
    ]
    for case in cases:
        runs = [timed_once(lambda case=case: maximize(case.net, case.box, case.c)) for _ in range(repeats)]
        t_bab = float(np.median([t for t, _ in runs]))
        res = runs[-1][1]
        for backend in backends:
            t_mip, mres = timed_once(lambda case=case, backend=backend: _mip(case, backend, mip_limit))
            closed = mres.closed and mres.objective is not None
            mip_value = -mres.objective if mres.objective is not None else float("nan")
            agree = closed and abs(mip_value - res.value) <= 2 * GAP * max(1.0, abs(res.value))
            rows.append(
                (
                    case.name,
                    case.unstable,
                    res.value,
                    res.upper_bound,
                    str(res.status),
                    res.nodes,
                    t_bab,
                    backend,
                    str(mres.status),
                    mip_value,
                    mres.gap,
                    t_mip,
                    t_mip / t_bab if closed else None,
                    agree,
                )
            )
        if case.name == "5-50x6-1":
            targets.append(
                Target("bab on the 6x50 network", t_bab, TARGET_S, "s", note=f"{res.nodes} nodes, {res.status}")
            )
    table = Table(
        "maximize vs HiGHS / SCIP MIP on the big-M MILP",
        (
            "network",
            "unstable",
            "bab value",
            "bab upper",
            "bab status",
            "bab nodes",
            "bab s",
            "MIP solver",
            "MIP status",
            "MIP value",
            "MIP gap",
            "MIP s",
            "MIP / bab",
            "same optimum",
        ),
        tuple(rows),
    )
    return Section(
        "bab", "Branch and bound on plain networks", tables=(table,), targets=tuple(targets), notes=tuple(notes)
    )
