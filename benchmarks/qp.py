"""QP section: the small dense QPs of the exact MPC cell search, hand-written paths vs DAQP, HiGHS, Clarabel.

The QPs are recorded from real exact and tube MPC steps (``SmallQP.solve``/``solve_batch``
patched to keep their arguments) and completed by seeded random ones of the shapes the
cell search produces (feasible, infeasible, PSD-singular ``H``), in batches of 1, 16, 256.
"""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

import numpy as np

from benchmarks._config import Config
from benchmarks._report import Section, Skipped, Table
from benchmarks._timing import interleaved
from milpreach.solvers import qp as qpmod
from milpreach.solvers.qp import QPOutcome, SmallQP

__all__ = ["Case", "record_cases", "run", "synthetic_cases"]

# Two optimal values "agree" at this relative difference.
AGREE_RTOL = 1e-9
# The per-QP library loops (HiGHS, Clarabel: ~1 ms a QP) are timed on at most this many QPs of a batch.
SLOW_SUBSET = 16

Case = dict[str, Any]  # name, H (P,d,d), g (P,d), c (P,), lo, hi (d,), A (P,m,d), b, bc (P,m)


# ---------------------------------------------------------------------- the QPs
@contextmanager
def _recording(store: list[Case]) -> Iterator[None]:
    """Patch ``SmallQP.solve``/``solve_batch`` to keep a copy of every QP they are given."""
    solve, solve_batch = SmallQP.solve, SmallQP.solve_batch

    def rec_solve(self: SmallQP, H: Any, g: Any, c: Any, lo: Any, hi: Any, A: Any, b: Any, b_cert: Any = None) -> Any:
        bc = b if b_cert is None else b_cert
        store.append(_case("solve", H[None], g[None], np.array([float(c)]), lo, hi, A[None], b[None], bc[None]))
        return solve(self, H, g, c, lo, hi, A, b, b_cert)

    def rec_batch(self: SmallQP, H: Any, g: Any, c: Any, lo: Any, hi: Any, A: Any, b: Any, b_cert: Any) -> Any:
        store.append(_case("solve_batch", H, g, c, lo, hi, A, b, b_cert))
        return solve_batch(self, H, g, c, lo, hi, A, b, b_cert)

    SmallQP.solve, SmallQP.solve_batch = rec_solve, rec_batch  # type: ignore[method-assign]
    try:
        yield
    finally:
        SmallQP.solve, SmallQP.solve_batch = solve, solve_batch  # type: ignore[method-assign]


def _case(name: str, H: Any, g: Any, c: Any, lo: Any, hi: Any, A: Any, b: Any, bc: Any) -> Case:
    arrays = (H, g, c, lo, hi, A, b, bc)
    return dict(zip(("H", "g", "c", "lo", "hi", "A", "b", "bc"), (np.array(a, dtype=float) for a in arrays))) | {
        "name": name
    }


def record_cases(cfg: Config) -> tuple[list[Case], list[str]]:
    """QPs of one exact / tube MPC step per (system, horizon), grouped by (call, d, m) into batches."""
    from milpreach.control.mpc import MPC
    from milpreach.control.problem import RobustTracking
    from milpreach.systems import dubins_car, pendulum

    runs = [("pendulum", 1, "exact"), ("pendulum", 3, "exact"), ("pendulum", 3, "tube")]
    runs += [("dubins", 1, "exact"), ("dubins", 1, "tube"), ("dubins", 3, "exact")]
    if cfg.mode == "full":
        runs.append(("dubins", 3, "tube"))
    if cfg.mode == "tiny":
        runs = runs[:2]
    store: list[Case] = []
    notes = []
    with _recording(store):
        for system, N, form in runs:
            sysm = pendulum() if system == "pendulum" else dubins_car()
            prob = RobustTracking(sysm.dyn, Q=sysm.Q, R=sysm.R, X=sysm.X, U=sysm.U, eps=0.1, horizon=N)
            x = sysm.X.sample(1, np.random.default_rng(cfg.seed))[0] * 0.5
            n0 = len(store)
            MPC(prob, form, "highs", qp="clarabel").solve(x, np.tile(x + 0.1, (N + 1, 1)))
            notes.append(f"{system} N={N} {form}: {len(store) - n0} calls")
    # one case per (call, d, m): solve_batch calls concatenated (they share one box per cell;
    # the box of the first is kept only when all agree), solve calls stacked
    groups: dict[tuple[str, int, int], list[Case]] = defaultdict(list)
    for cs in store:
        groups[(cs["name"], cs["g"].shape[1], cs["A"].shape[1])].append(cs)
    out = []
    for (name, _d, _m), items in sorted(groups.items(), key=lambda kv: (kv[0][1], kv[0][2], kv[0][0])):
        P = sum(it["g"].shape[0] for it in items)
        if P < 4 and name == "solve":
            continue
        if name == "solve_batch":
            # keep the largest set of calls over one box (solve_batch takes a shared box)
            by_box: dict[bytes, list[Case]] = defaultdict(list)
            for it in items:
                by_box[np.concatenate([it["lo"], it["hi"]]).tobytes()].append(it)
            items = max(by_box.values(), key=lambda v: sum(it["g"].shape[0] for it in v))
        cat = {k: np.concatenate([it[k] for it in items]) for k in ("H", "g", "c", "A", "b", "bc")}
        out.append(cat | {"lo": items[0]["lo"], "hi": items[0]["hi"], "name": f"recorded {name}", "box_shared": True})
    return out, notes


def synthetic_cases(cfg: Config) -> list[Case]:
    """Seeded QPs: d = 1, 2, 3, 4, 6; m = 4, 16, 60; 70 % strictly convex feasible, 15 % infeasible, 15 % PSD-singular.

    Batches of 1, 16, 256 for d = 1, 2 (the hand-written paths); 16 for d >= 3, whose
    every path is a per-QP loop (the per-QP time does not depend on P there).
    """
    rng = np.random.default_rng(cfg.seed)
    out = []
    dims = (1, 2) if cfg.mode == "tiny" else (1, 2, 3, 4, 6)
    for d in dims:
        for m in (4, 16, 60):
            for P in (1, 16, 256) if d <= 2 else (16,):
                L = rng.normal(size=(P, d, d))
                H = L @ L.transpose(0, 2, 1) / d + 0.05 * np.eye(d)
                kind = rng.choice(3, size=P, p=[0.7, 0.15, 0.15]) if P > 1 else np.zeros(1, dtype=int)
                v = rng.normal(size=(P, d, 1))
                H[kind == 2] = (v @ v.transpose(0, 2, 1))[kind == 2]  # rank one
                g = rng.normal(size=(P, d)) * 3.0
                A = rng.normal(size=(P, m, d))
                # rows around a point inside the unit box: feasible; pushed past it: mostly infeasible
                u0 = rng.uniform(-0.5, 0.5, (P, 1, d))
                b = (A * u0).sum(axis=2) + rng.uniform(0.05, 1.0, (P, m))
                b[kind == 1] -= rng.uniform(0.5, 2.0, (int((kind == 1).sum()), m))
                c = rng.normal(size=P)
                lo, hi = -np.ones(d), np.ones(d)
                out.append(_case("random", H, g, c, lo, hi, A, b, b.copy()) | {"name": f"random d={d} m={m}"})
    return out


# ---------------------------------------------------------------------- the paths timed
def _library(sq: SmallQP, H: Any, g: Any, c: float, lo: Any, hi: Any, A: Any, b: Any, bc: Any) -> QPOutcome:
    """One QP by ``sq``'s backend alone, as :meth:`SmallQP.solve` does it without the hand-written paths."""
    A, b, bc, ok = qpmod._drop_constant_rows(A, b, bc)
    if not ok:
        return QPOutcome(False, None, math.inf, math.inf)
    res = sq._dispatch(H, g, c, lo, hi, A, b, bc)
    if not res.feasible and np.any(b < bc):
        res = sq._dispatch(H, g, c, lo, hi, A, bc, bc)
    return res


def _loop(sq: SmallQP, cs: Case, n: int) -> Callable[[], list[QPOutcome]]:
    H, g, c, lo, hi, A, b, bc = (cs[k] for k in ("H", "g", "c", "lo", "hi", "A", "b", "bc"))
    return lambda: [_library(sq, H[p], g[p], float(c[p]), lo, hi, A[p], b[p], bc[p]) for p in range(n)]


def _daqp_raw(cs: Case, n: int) -> Callable[[], list[Any]]:
    """``daqp.solve`` alone on each QP (the library call: no polish, no certified bound)."""
    H, g, lo, hi, A, b = (cs[k] for k in ("H", "g", "lo", "hi", "A", "b"))
    return lambda: [qpmod.daqp_dense_qp(H[p], g[p], lo, hi, A[p], b[p]) for p in range(n)]


def _batch(sq: SmallQP, cs: Case, n: int) -> Callable[[], Any]:
    H, g, c, lo, hi, A, b, bc = (cs[k][:n] if cs[k].ndim and k not in ("lo", "hi") else cs[k] for k in _KEYS)
    return lambda: sq.solve_batch(H, g, c, lo, hi, A, b, bc)


_KEYS = ("H", "g", "c", "lo", "hi", "A", "b", "bc")


def _agreement(ref_f: Any, ref_v: Any, f: Any, v: Any) -> tuple[int, float]:
    """QPs whose verdict and (when feasible) optimal value agree with the reference; the largest relative gap."""
    ref_f, ref_v, f, v = (np.asarray(a) for a in (ref_f, ref_v, f, v))
    both = ref_f & f
    gap = np.zeros(ref_f.size)
    gap[both] = np.abs(v[both] - ref_v[both]) / (1.0 + np.abs(ref_v[both]))
    agree = (ref_f == f) & (gap <= AGREE_RTOL)
    return int(agree.sum()), float(gap.max(initial=0.0))


_METHODS = (
    "solve_batch, clarabel fallback (before)",
    "solve_batch, daqp fallback (now)",
    "HiGHS per QP",
    "Clarabel per QP",
    "daqp backend per QP",
    "daqp.solve alone",
)


def _measure(cfg: Config, cs: Case) -> tuple[Any, ...]:
    P, d = cs["g"].shape
    m = cs["A"].shape[1]
    n_slow = min(P, SLOW_SUBSET)
    before, now = SmallQP("clarabel"), SmallQP("daqp")
    highs, clar, dq = SmallQP("highs"), SmallQP("clarabel"), SmallQP("daqp")
    # every QP of the batch in the batch and DAQP paths; the slow library loops on a subset
    n_batch = P if d <= 2 else n_slow
    fns: dict[str, Callable[[], Any]] = {
        _METHODS[0]: _batch(before, cs, n_batch),
        _METHODS[1]: _batch(now, cs, n_batch),
        _METHODS[2]: _loop(highs, cs, n_slow),
        _METHODS[3]: _loop(clar, cs, n_slow),
        _METHODS[4]: _loop(dq, cs, P),
        _METHODS[5]: _daqp_raw(cs, P),
    }
    counts = {_METHODS[0]: n_batch, _METHODS[1]: n_batch, _METHODS[2]: n_slow, _METHODS[3]: n_slow}
    counts |= {_METHODS[4]: P, _METHODS[5]: P}
    # agreement on the subset every path solved, against Clarabel on its own
    ref = fns[_METHODS[3]]()
    ref_f = [o.feasible for o in ref]
    ref_v = [o.value for o in ref]
    agree = {}
    for name in _METHODS[:5]:
        out = fns[name]()
        if isinstance(out, list):
            f, v = [o.feasible for o in out[:n_slow]], [o.value for o in out[:n_slow]]
        else:
            f, v = list(out.feasible[:n_slow]), list(out.value[:n_slow])
        agree[name] = _agreement(ref_f, ref_v, f, v)
    times = interleaved(fns, cfg.slow_repeats, number=1)
    per_qp = {name: t.median / counts[name] * 1e6 for name, t in times.items()}
    base = per_qp[_METHODS[0]]
    row = (
        cs["name"],
        d,
        m,
        P,
        int(np.sum(~np.isfinite([o.value for o in ref]))),
        *(per_qp[name] for name in _METHODS),
        per_qp[_METHODS[1]] / base,
        per_qp[_METHODS[4]] / base,
        f"{agree[_METHODS[1]][0]}/{n_slow}",
        f"{agree[_METHODS[4]][0]}/{n_slow}",
        f"{agree[_METHODS[2]][0]}/{n_slow}",
        max(agree[name][1] for name in _METHODS[:5]),
    )
    return row


_COLS = (
    "QPs",
    "d",
    "m",
    "P",
    "infeasible (of the first 16)",
    *(f"{name} µs/QP" for name in _METHODS),
    "now / before",
    "daqp loop / before",
    "now agrees",
    "daqp agrees",
    "HiGHS agrees",
    "max rel. value gap",
)


def run(cfg: Config) -> Section:
    """Time each QP path on recorded and random QPs; check optimal values and verdicts against Clarabel."""
    try:
        import daqp  # noqa: F401
    except ImportError as exc:
        raise Skipped(f"`import daqp` failed ({exc}); pip install daqp") from exc
    recorded, rec_notes = record_cases(cfg)
    tables = []
    for title, cases in (("recorded from MPC steps", recorded), ("seeded random", synthetic_cases(cfg))):
        rows = []
        for cs in cases:
            rows.append(_measure(cfg, cs))
        tables.append(
            Table(
                f"Small dense QPs, {title} (median µs per QP)",
                _COLS,
                tuple(rows),
                "before: `SmallQP('clarabel').solve_batch` (the hand-written 1-D and 2-D paths, Clarabel for "
                "the rest: what `qp='auto'` was); now: `SmallQP('daqp').solve_batch`. The per-QP library rows "
                "bypass the hand-written paths; HiGHS and Clarabel are timed on the first "
                f"{SLOW_SUBSET} QPs of a batch, and so is `solve_batch` for d >= 3 (a per-QP loop there). "
                f"Agreement (verdict, and optimal value to {AGREE_RTOL:g} relative) is against Clarabel "
                f"alone on the first {SLOW_SUBSET} QPs.",
            )
        )
    notes = ["recorded QPs (one MPC step each, qp='clarabel'): " + "; ".join(rec_notes)]
    return Section(
        "qp", "Small dense QPs: hand-written paths vs DAQP, HiGHS, Clarabel", tables=tuple(tables), notes=tuple(notes)
    )
