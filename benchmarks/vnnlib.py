"""VNN-LIB section: ``verify_property`` with the branch and bound vs the big-M MILP as its exact engine.

ACAS-Xu-shaped properties (a single output bound, "Y_0 is minimal", "Y_0 is maximal", a
two-case disjunction) on a 5-50x6-5 network, each shifted 1e-3 to either side of its exact
optimum so that CROWN cannot decide and both verdicts occur.
"""

from __future__ import annotations

import itertools
import time
from typing import Any

import numpy as np

from benchmarks._config import Config
from benchmarks._report import Section, Table
from benchmarks._timing import timed_once
from milpreach.analysis.bab import minimize
from milpreach.analysis.vnnlib import (
    VnnlibProperty,
    _bab_case,
    _milp_case,
    _residual_bounds,
    _residual_network,
    verify_property,
)
from milpreach.bounds.crown import crown_preactivations
from milpreach.core.network import ReLUNetwork
from milpreach.core.sets import Box

__all__ = ["acas_properties", "run"]

#: Distance of each property's threshold from the exact optimum.
DELTA = 1e-3
KINDS = ("bound", "minimal", "maximal", "or")


def _net(seed: int, hidden: int, layers: int) -> ReLUNetwork:
    """5 inputs, ``layers`` hidden layers of ``hidden``, 5 outputs; Gaussian weights 1/sqrt(fan_in), biases std 0.5."""
    rng = np.random.default_rng(seed)
    widths = [5, *[hidden] * layers, 5]
    return ReLUNetwork(
        [rng.normal(size=(o, i)) / np.sqrt(i) for i, o in itertools.pairwise(widths)],
        [rng.normal(size=o) * 0.5 for o in widths[1:]],
    )


def _rows(kind: str, t: float) -> tuple[np.ndarray, np.ndarray]:
    """``G [x; y] <= h``: ``Y_0 >= t`` (bound), ``Y_0 <= Y_j + t`` (minimal), ``Y_j <= Y_0 + t`` (maximal)."""
    if kind == "bound":
        G = np.zeros((1, 10))
        G[0, 5] = -1.0
        return G, np.array([-t])
    G = np.zeros((4, 10))
    s = 1.0 if kind == "minimal" else -1.0
    for j in range(4):
        G[j, 5], G[j, 6 + j] = s, -s
    return G, np.full(4, t)


def _critical(net: ReLUNetwork, box: Box, kind: str) -> float:
    """The exact ``min_x max_i (G [x; f(x)] - h)_i`` at ``t = 0`` (bab, gap 1e-9)."""
    G, h = _rows(kind, 0.0)
    aug = _residual_network(net, G[:, :5], G[:, 5:], h, box, np.full(h.shape, -1e3))
    return minimize(aug, box, [1.0], gap_abs=1e-9, gap_rel=1e-9).value


def acas_properties(mode: str) -> tuple[ReLUNetwork, Box, list[tuple[str, str, VnnlibProperty]]]:
    """The network, its box and ``(kind, expected verdict, property)`` for every kind and side."""
    net = _net(0, 50, 6) if mode != "tiny" else _net(3, 12, 3)
    box = Box.linf(np.zeros(5), 0.15)
    sub = Box([0.0, -0.15, -0.15, -0.15, -0.15], [0.15] * 5)
    v = {kind: _critical(net, box, kind) for kind in ("bound", "minimal", "maximal")}
    v["or"] = _critical(net, sub, "maximal")
    out = []
    for kind in KINDS:
        for side in ("holds", "violated"):
            if kind == "bound":  # unsafe iff -t >= min(-Y_0): holds for t above max Y_0
                t = -v[kind] + (DELTA if side == "holds" else -DELTA)
            else:  # unsafe iff t >= min max: holds below it
                t = v[kind] + (-DELTA if side == "holds" else DELTA)
            if kind == "or":  # Y_0 above its maximum on the box (never), or "Y_0 maximal" on the sub-box
                cases = [(box, *_rows("bound", -v["bound"] + DELTA)), (sub, *_rows("maximal", t))]
            else:
                cases = [(box, *_rows(kind, t))]
            prop = VnnlibProperty(
                5, 5, tuple(c[0] for c in cases), tuple(c[1] for c in cases), tuple(c[2] for c in cases), "<bench>"
            )
            out.append((kind, side, prop))
    return net, box, out


def _exact_alone(engine: Any, net: ReLUNetwork, prop: VnnlibProperty, limit: float) -> tuple[str, Any]:
    """The exact engine on each case CROWN leaves open, as ``verify_property`` calls it, until one is found."""
    start = time.perf_counter()
    outcome: tuple[str, Any] = ("open", None)
    for k in range(len(prop.boxes)):
        bounds = _residual_bounds(net, prop, k)
        if np.any(bounds[0] > 0):
            continue
        outcome = engine(net, prop, k, limit - (time.perf_counter() - start), bounds)
        if outcome[0] in ("found", "timeout"):
            return outcome
    return outcome


def run(cfg: Config) -> Section:
    """Time ``verify_property`` (sampling, attack, CROWN, then the exact engine) with each engine, once."""
    limit = {"full": 120.0, "quick": 60.0}.get(cfg.mode, 10.0)
    net, box, props = acas_properties(cfg.mode)
    pre, _, _ = crown_preactivations(net, box.lower[None], box.upper[None], output=False)
    unstable = sum(int(((lo < 0) & (hi > 0)).sum()) for lo, hi in pre)
    rows = []
    for kind, side, prop in props:
        t_bab, rb = timed_once(lambda prop=prop: verify_property(net, prop, timeout=limit, method="bab"))
        t_milp, rm = timed_once(lambda prop=prop: verify_property(net, prop, timeout=limit, method="milp"))
        decided = rm.verdict != "unknown"
        alone: list[float | None] = [None, None]
        if side == "violated":  # sampling decides these; time the exact engines without it
            for i, engine in enumerate((_bab_case, _milp_case)):
                t_e, (outcome, _) = timed_once(lambda prop=prop, engine=engine: _exact_alone(engine, net, prop, limit))
                alone[i] = t_e if outcome == "found" else None
        rows.append(
            (
                kind,
                side,
                rb.verdict,
                rb.method,
                t_bab,
                rm.verdict,
                rm.method,
                t_milp,
                t_milp / t_bab if decided else None,
                alone[0],
                alone[1],
                rb.verdict == side and rm.verdict in (side, "unknown"),
            )
        )
    widths = "-".join(str(w) for w in net.widths)
    table = Table(
        f"verify_property on {widths} ({unstable} unstable neurons), bab vs MILP exact engine",
        (
            "property",
            "expected",
            "bab verdict",
            "bab decided by",
            "bab s",
            "MILP verdict",
            "MILP decided by",
            "MILP s",
            "MILP / bab",
            "bab alone s",
            "MILP alone s",
            "bab right",
        ),
        tuple(rows),
    )
    notes = (
        f"thresholds {DELTA:g} either side of the exact optimum (bab, gap 1e-9); timeout {limit:g} s per run "
        "(a MILP run at it is unknown and gives no ratio); one run each, sampling and attack first as always",
        "network: Gaussian weights 1/sqrt(fan_in), biases std 0.5, default_rng(0) (benchmarks/vnnlib.py:_net), "
        "box [-0.15, 0.15]^5; 'or' is Y_0 >= max Y_0 + 1e-3 on the box or 'Y_0 maximal' on X_0 in [0, 0.15]",
        "'alone': on the violated properties (which sampling decides), the exact engine by itself on each open "
        "case in turn, until one finds the counterexample (empty when it did not within the timeout)",
    )
    return Section("vnnlib", "VNN-LIB properties: bab vs MILP", tables=(table,), notes=notes)
