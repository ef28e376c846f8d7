"""Soundness and cross-validation reports for the reach methods of an NNDM.

:func:`check_soundness` samples perturbed trajectories and checks that every one lies in
every method's reachable boxes and between its linear bounds.
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from milpreach.analysis import exact as _exact  # noqa: F401  (registers reach(method="exact"))
from milpreach.bounds.reach import REACH_METHODS, ReachResult, control_boxes, reach_boxes
from milpreach.core import tolerances
from milpreach.core.errors import ShapeError, ValidationError
from milpreach.core.nndm import NNDM
from milpreach.core.sets import Box
from milpreach.core.validation import FloatArray, as_vector, check_nonneg_float, check_positive_int
from milpreach.encoders.encoding import Encoding
from milpreach.milp.model import MILPModel
from milpreach.solvers._optional import has_pyscipopt
from milpreach.solvers.backends import solve_scip
from milpreach.solvers.quadratic import solve_miqp_oa

__all__ = ["SoundnessReport", "SoundnessRow", "check_soundness"]


# ======================================================================================
# Soundness by sampling
#
# Self-contained: everything below uses only the public reach API, so the
# cross-validation section can be added beside it without touching it.
# ======================================================================================

#: Methods :func:`check_soundness` runs by default (every relaxed method).
DEFAULT_METHODS = ("ibp", "per-step", "recursion", "unrolled")

# Trajectories rolled out per batch: bounds the memory of one ``NNDM.rollout`` call.
_CHUNK = 50_000

# The exact method lives in another subpackage; these are the modules whose absence means
# "not installed" rather than a broken import inside it.


@dataclass(frozen=True)
class SoundnessRow:
    """The check of one method at one step.

    Attributes
    ----------
    method : str
    step : int
        ``k`` (1-based): the row is about ``x_k`` and the box ``R_k``.
    ok : bool
        ``box_ok`` and (when the method has linear bounds) ``linear_ok``.
    box_ok : bool
        Every sampled ``x_k`` lies in ``R_k`` up to ``tol``.
    linear_ok : bool or None
        Every sample satisfies ``lower(z) <= x_k <= upper(z)`` up to ``tol``, with
        ``z = (x_0, u_0 + w_0, ..., u_{k-1} + w_{k-1})``; None for a method without
        linear bounds (``exact``).
    max_violation : float
        Largest distance by which a sampled coordinate leaves ``R_k`` (0 when inside).
    linear_violation : float
        Largest violation of the linear bounds (0 when satisfied; NaN without them).
    tol : float
        ``rtol * max(1, max |R_k|)``.
    n_outside : int
        Samples outside ``R_k`` by more than ``tol``.
    volume, hull_volume : float
        Volume of ``R_k`` and of the box hull of the sampled ``x_k``.
    volume_ratio : float
        ``volume / hull_volume`` (>= 1 up to rounding for a sound box; NaN when the hull
        has zero volume).
    sound : bool
        The method's own claim (``ReachResult.sound``; False for an ``exact`` result
        built on an incumbent).
    seconds : float
        Wall time of the method's reach call (repeated on every row of the method).
    """

    method: str
    step: int
    ok: bool
    box_ok: bool
    linear_ok: bool | None
    max_violation: float
    linear_violation: float
    tol: float
    n_outside: int
    volume: float
    hull_volume: float
    volume_ratio: float
    sound: bool
    seconds: float


@dataclass(frozen=True, eq=False)
class SoundnessReport:
    """The result of :func:`check_soundness`.

    Attributes
    ----------
    rows : tuple of SoundnessRow
        One per (method, step), methods in the order asked, steps ``1..k``.
    methods : tuple of str
    horizon : int
    n_random : int
        Trajectories with ``x_0`` and every ``u_i + w_i`` uniform in their boxes.
    n_vertices : int
        Trajectories at corners of those boxes (all corners when they are at most
        ``samples``, else ``samples`` random corners; 0 with ``vertices=False``).
    seed : int
    rtol : float
    hull : tuple of Box
        Box hull of the sampled ``x_1..x_k``.
    results : dict of str to ReachResult
        Each method's reach result, for inspection.
    """

    rows: tuple[SoundnessRow, ...]
    methods: tuple[str, ...]
    horizon: int
    n_random: int
    n_vertices: int
    seed: int
    rtol: float
    hull: tuple[Box, ...]
    results: dict[str, ReachResult] = field(repr=False)

    @property
    def ok(self) -> bool:
        """True when every row is ok (every sample inside every box and linear bound)."""
        return all(r.ok for r in self.rows)

    @property
    def n_samples(self) -> int:
        """Total number of sampled trajectories."""
        return self.n_random + self.n_vertices

    def failures(self) -> tuple[SoundnessRow, ...]:
        """The rows that are not ok."""
        return tuple(r for r in self.rows if not r.ok)

    def row(self, method: str, step: int) -> SoundnessRow:
        """The row of ``method`` at step ``step`` (1-based)."""
        for r in self.rows:
            if r.method == method and r.step == step:
                return r
        raise KeyError(
            f"no row for method {method!r} at step {step}; methods {list(self.methods)}, steps 1..{self.horizon}."
        )

    def table(self) -> str:
        """A Markdown table, one line per (method, step)."""
        head = (
            "| method | step | ok | max violation | linear violation | outside | tol "
            "| volume | hull volume | volume ratio | time [s] |"
        )
        lines = [
            f"Soundness: {self.n_random} random + {self.n_vertices} vertex trajectories, seed {self.seed}, "
            f"horizon {self.horizon}: {'all sound' if self.ok else f'{len(self.failures())} FAILED row(s)'}.",
            "",
            head,
            "|" + "---|" * head.count(" | ") + "---|",
        ]
        for r in self.rows:
            lin = "n/a" if r.linear_ok is None else f"{r.linear_violation:.2e}"
            verdict = "yes" if r.ok else "**NO**"
            if not r.sound:
                verdict += " (unproven)"
            lines.append(
                f"| {r.method} | {r.step} | {verdict} | {r.max_violation:.2e} | {lin} | {r.n_outside} | {r.tol:.1e} "
                f"| {r.volume:.4g} | {r.hull_volume:.4g} | {r.volume_ratio:.4g} | {r.seconds:.3g} |"
            )
        return "\n".join(lines)

    def __str__(self) -> str:
        return self.table()


# ---------------------------------------------------------------------- validation
def _x0_box(dyn: NNDM, x0: Any) -> Box:
    if isinstance(x0, Box):
        if x0.is_batch:
            raise ShapeError(f"`x0` must be a single Box; got a batch of {x0.batch_size} boxes.")
        box = x0
    else:
        box = Box.point(as_vector("x0", x0))
    if box.dim != dyn.state_dim:
        raise ShapeError(f"`x0` has dimension {box.dim}; expected {dyn.state_dim} (the NNDM's state_dim).")
    return box


def _check_methods(methods: Any, options: Any) -> tuple[tuple[str, ...], dict[str, dict[str, Any]]]:
    if isinstance(methods, str):
        methods = (methods,)
    names = tuple(dict.fromkeys(methods))  # drop repeats, keep the order
    if not names:
        raise ValidationError(f"`methods` must name at least one reach method of {sorted(REACH_METHODS)}; got none.")
    for m in names:
        if m not in REACH_METHODS:
            raise ValidationError(f"`methods` must be reach methods of {sorted(REACH_METHODS)}; got {m!r}.")
    opts: dict[str, dict[str, Any]] = {}
    if options is not None:
        if not isinstance(options, Mapping):
            raise TypeError(f"`options` must map a method name to its options; got {type(options).__name__}.")
        for m, value in options.items():
            if m not in names:
                raise ValidationError(f"`options` has an entry for {m!r}, which is not in `methods` {list(names)}.")
            if not isinstance(value, Mapping):
                raise TypeError(f"`options[{m!r}]` must be a mapping of keyword options; got {type(value).__name__}.")
            opts[m] = dict(value)
    return names, opts


# ---------------------------------------------------------------------- sampling
def _corners(boxes: Sequence[Box], count: int | None, rng: np.random.Generator) -> list[FloatArray]:
    """Corners of the product of ``boxes``: all of them (``count`` None) or ``count`` random ones.

    Returns one array per box, shape ``(m, dim)``. Only non-degenerate coordinates are
    enumerated, so a zero-width coordinate does not duplicate corners.
    """
    lo = np.concatenate([b.lower for b in boxes])
    hi = np.concatenate([b.upper for b in boxes])
    free = np.flatnonzero(hi > lo)
    if count is None:
        bits = ((np.arange(2**free.size)[:, None] >> np.arange(free.size)) & 1).astype(bool)
    else:
        bits = rng.random((count, free.size)) < 0.5
    P = np.broadcast_to(lo, (bits.shape[0], lo.size)).copy()
    P[:, free] = np.where(bits, hi[free], lo[free])
    splits = np.cumsum([b.dim for b in boxes])[:-1]
    return np.split(P, splits, axis=1)


def _samples(
    x0: Box, controls: Sequence[Box], samples: int, vertices: bool, rng: np.random.Generator
) -> tuple[FloatArray, FloatArray, int]:
    """Initial states ``(n, n_x)``, applied controls ``(n, k, n_u)`` and the number of corner rows."""
    X0 = x0.sample(samples, rng)
    U = np.stack([c.sample(samples, rng) for c in controls], axis=1)
    n_corner = 0
    if vertices:
        boxes = [x0, *controls]
        free = sum(int(np.count_nonzero(b.upper > b.lower)) for b in boxes)
        # enumerate every corner when there are few (2**free <= samples), else sample them
        parts = _corners(boxes, None if free < 63 and 2**free <= samples else samples, rng)
        n_corner = parts[0].shape[0]
        X0 = np.concatenate([X0, parts[0]])
        U = np.concatenate([U, np.stack(parts[1:], axis=1)])
    return X0, U, n_corner


def _rollout(dyn: NNDM, X0: FloatArray, U: FloatArray) -> FloatArray:
    """``(n, k + 1, n_x)`` trajectories, in chunks to bound memory."""
    parts = [dyn.rollout(X0[i : i + _CHUNK], U[i : i + _CHUNK]) for i in range(0, X0.shape[0], _CHUNK)]
    return np.concatenate(parts)


def _violation(lo: FloatArray, hi: FloatArray, X: FloatArray) -> FloatArray:
    """Per sample, how far the worst coordinate of ``X`` leaves ``[lo, hi]`` (0 inside)."""
    return np.maximum(np.maximum(lo - X, X - hi).max(axis=-1), 0.0)


def _rows(
    method: str,
    res: ReachResult,
    seconds: float,
    X0: FloatArray,
    U: FloatArray,
    traj: FloatArray,
    hull: Sequence[Box],
    rtol: float,
) -> list[SoundnessRow]:
    rows = []
    n = X0.shape[0]
    for k, box in enumerate(res.boxes, start=1):
        X = traj[:, k]
        tol = rtol * max(1.0, float(np.abs(np.concatenate([box.lower, box.upper])).max()))
        viol = _violation(box.lower, box.upper, X)
        box_ok = bool(viol.max() <= tol)
        linear_ok: bool | None = None
        lin_viol = float("nan")
        if res.bounds is not None:
            Z = np.concatenate([X0, U[:, :k].reshape(n, -1)], axis=1)
            lo, hi = res.bounds[k - 1].evaluate(Z)
            lin_viol = float(_violation(lo, hi, X).max())
            linear_ok = lin_viol <= tol
        vol, hull_vol = box.volume(), hull[k - 1].volume()
        rows.append(
            SoundnessRow(
                method=method,
                step=k,
                ok=box_ok and linear_ok is not False,
                box_ok=box_ok,
                linear_ok=linear_ok,
                max_violation=float(viol.max()),
                linear_violation=lin_viol,
                tol=tol,
                n_outside=int(np.count_nonzero(viol > tol)),
                volume=float(vol),
                hull_volume=float(hull_vol),
                volume_ratio=float(vol / hull_vol) if hull_vol > 0 else float("nan"),
                sound=bool(res.sound),
                seconds=seconds,
            )
        )
    return rows


# ---------------------------------------------------------------------- entry point
def check_soundness(
    dyn: NNDM,
    x0: Box | ArrayLike,
    us: ArrayLike,
    eps: ArrayLike,
    samples: int = 10_000,
    seed: int = 0,
    methods: Sequence[str] = DEFAULT_METHODS,
    vertices: bool = True,
    *,
    rtol: float = tolerances.SOUNDNESS,
    options: Mapping[str, Mapping[str, Any]] | None = None,
) -> SoundnessReport:
    r"""Check reach methods against sampled perturbed trajectories.

    Trajectories :math:`x_{i+1} = x_i + dt\, f(x_i, u_i + w_i)` are rolled out (batched,
    :meth:`NNDM.rollout`) with :math:`x_0` uniform in its box and each :math:`w_i`
    uniform in :math:`[-\varepsilon, \varepsilon]`, plus trajectories at the corners
    (:math:`x_0` at box vertices, :math:`w_i = \pm\varepsilon`). For every method and
    step ``k`` the report says whether every sampled :math:`x_k` lies in the method's box
    :math:`R_k` and between its linear bounds, by how much the worst sample misses, and
    how the box's volume compares with the box hull of the samples.

    Parameters
    ----------
    dyn : NNDM
    x0 : Box or array_like, shape ``(n_x,)``
        Initial state box (a point is the degenerate box); a single box.
    us : array_like, shape ``(k, n_u)``
        Nominal controls.
    eps : float or array_like, shape ``(n_u,)`` or ``(k, n_u)``
        Perturbation radius (>= 0), as in :func:`~milpreach.bounds.reach.reach`.
    samples : int
        Number of uniformly random trajectories (>= 1).
    seed : int
        Seed of the sampling (the report is reproducible).
    methods : sequence of str
        Reach methods to check, from ``REACH_METHODS`` (``"exact"`` too, which needs the
        exact MILP module).
    vertices : bool
        Also roll out corner trajectories: all ``2**d`` corners of
        ``x0 × U_0 × ... × U_{k-1}`` (``d`` its non-degenerate coordinates) when there
        are at most ``samples``, else ``samples`` random corners.
    rtol : float
        A sample is inside when it misses by at most ``rtol * max(1, max |R_k|)``. The
        default absorbs floating-point rounding only; an ``exact`` result inherits the
        MILP's feasibility tolerances and may need about ``1e-6``.
    options : mapping, optional
        Per-method keyword options, e.g. ``{"unrolled": {"mode": "oneshot"}}`` or
        ``{"exact": {"time_limit": 10}}``.

    Returns
    -------
    SoundnessReport
        ``.ok``, ``.rows`` (one :class:`SoundnessRow` per method and step), ``.table()``.
    """
    if not isinstance(dyn, NNDM):
        raise TypeError(f"`dyn` must be an NNDM; got {type(dyn).__name__}.")
    box = _x0_box(dyn, x0)
    controls = control_boxes(dyn, us, eps)
    n = check_positive_int("samples", samples)
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValidationError(f"`seed` must be an integer >= 0; got {seed!r}.")
    if not isinstance(vertices, (bool, np.bool_)):
        raise TypeError(f"`vertices` must be True or False; got {vertices!r}.")
    tol = check_nonneg_float("rtol", rtol)
    names, opts = _check_methods(methods, options)

    rng = np.random.default_rng(int(seed))
    X0, U, n_corner = _samples(box, controls, n, bool(vertices), rng)
    traj = _rollout(dyn, X0, U)
    hull = tuple(Box._trusted(traj[:, k].min(axis=0), traj[:, k].max(axis=0)) for k in range(1, len(controls) + 1))

    rows: list[SoundnessRow] = []
    results: dict[str, ReachResult] = {}
    for m in names:
        start = time.perf_counter()
        res = reach_boxes(dyn, box, controls, method=m, **opts.get(m, {}))
        seconds = time.perf_counter() - start
        results[m] = res
        rows.extend(_rows(m, res, seconds, X0, U, traj, hull, tol))
    return SoundnessReport(
        rows=tuple(rows),
        methods=names,
        horizon=len(controls),
        n_random=n,
        n_vertices=n_corner,
        seed=int(seed),
        rtol=tol,
        hull=hull,
        results=results,
    )


# ======================================================================================
# Exact-encoding invariants 1, 4 and 5 (docs/guide/cross-validation.md)
#
# Owned by the encoders/solvers side; self-contained (its own imports are local, so
# importing milpreach.analysis.verify does not import the MILP machinery).
# ======================================================================================


@dataclass(frozen=True, eq=False)
class InvariantCheck:
    """The outcome of one invariant check.

    Attributes
    ----------
    name : str
        ``"exact_hull"``, ``"recheck_solution"`` or ``"miqp"``.
    passed : bool
    detail : str
        One sentence with the numbers the verdict rests on.
    data : dict
        The measured values and the results they came from, for inspection.
    """

    name: str
    passed: bool
    detail: str
    data: dict[str, Any] = field(default_factory=dict, repr=False)

    @property
    def ok(self) -> bool:
        """Alias of :attr:`passed`."""
        return self.passed


def _box_excess(inner: Box, outer: Box) -> float:
    """How far ``inner`` sticks out of ``outer`` (0 when contained)."""
    return float(max(np.max(outer.lower - inner.lower), np.max(inner.upper - outer.upper), 0.0))


def check_exact_hull(
    dyn: NNDM,
    x0: Box | ArrayLike,
    us: ArrayLike,
    eps: ArrayLike,
    *,
    methods: Sequence[str] = ("ibp", "per-step", "recursion", "unrolled"),
    samples: int = 2_000,
    seed: int = 0,
    rtol: float = 1e-6,
    exact_options: Mapping[str, Any] | None = None,
) -> InvariantCheck:
    r"""Invariant 1: the exact reach hull lies in every relaxed box; samples lie in the hull.

    Runs ``reach(method="exact")``, then for every relaxed method and step checks
    :math:`R^{exact}_k \subseteq R^{m}_k`, and rolls out ``samples`` random trajectories
    (``x_0`` uniform in its box, ``w_i`` uniform in :math:`[-\varepsilon, \varepsilon]`)
    plus corner trajectories, each of which must lie in :math:`R^{exact}_k`.

    Parameters
    ----------
    dyn, x0, us, eps
        As in :func:`~milpreach.bounds.reach.reach`.
    methods : sequence of str
        Relaxed reach methods to compare with.
    samples : int
        Random trajectories (>= 1); up to ``samples`` corner trajectories are added.
    seed : int
    rtol : float
        Containment tolerance, scaled by ``max(1, max |R_k|)``; the exact boxes carry the
        MILP tolerances (about 1e-6).
    exact_options : mapping, optional
        Keyword options of ``milpreach.analysis.exact.reach_exact``.

    Returns
    -------
    InvariantCheck
        ``data``: ``"exact"`` (ReachResult), ``"relaxed"`` (method -> ReachResult),
        ``"box_excess"`` (method -> largest excess over steps), ``"sample_excess"``,
        ``"tol"``.
    """
    if not isinstance(dyn, NNDM):
        raise TypeError(f"`dyn` must be an NNDM; got {type(dyn).__name__}.")
    box = _x0_box(dyn, x0)
    controls = control_boxes(dyn, us, eps)
    n = check_positive_int("samples", samples)
    tol_r = check_nonneg_float("rtol", rtol)
    names, _ = _check_methods(methods, None)
    if "exact" in names:
        raise ValidationError("`methods` lists the relaxed methods to compare with; 'exact' is always run.")
    exact = reach_boxes(dyn, box, controls, method="exact", **dict(exact_options or {}))
    scale = max(1.0, max(float(np.abs(np.concatenate([b.lower, b.upper])).max()) for b in exact.boxes))
    tol = tol_r * scale
    relaxed: dict[str, ReachResult] = {}
    excess: dict[str, float] = {}
    for m in names:
        res = reach_boxes(dyn, box, controls, method=m)
        relaxed[m] = res
        excess[m] = max(_box_excess(e, r) for e, r in zip(exact.boxes, res.boxes, strict=True))
    rng = np.random.default_rng(int(seed))
    X0 = box.sample(n, rng)
    U = np.stack([c.sample(n, rng) for c in controls], axis=1)
    # corners: x0 and every u_i + w_i at random vertices of their boxes
    m_corner = n
    lo = np.concatenate([box.lower, *[c.lower for c in controls]])
    hi = np.concatenate([box.upper, *[c.upper for c in controls]])
    P = np.where(rng.random((m_corner, lo.size)) < 0.5, lo, hi)
    X0 = np.concatenate([X0, P[:, : dyn.state_dim]])
    U = np.concatenate([U, P[:, dyn.state_dim :].reshape(m_corner, len(controls), dyn.control_dim)])
    traj = dyn.rollout(X0, U)
    sample_excess = 0.0
    for k, R in enumerate(exact.boxes, start=1):
        sample_excess = max(sample_excess, float(_violation(R.lower, R.upper, traj[:, k]).max()))
    bad = [m for m, e in excess.items() if e > tol]
    passed = not bad and sample_excess <= tol
    if passed:
        detail = (
            f"exact hull inside every relaxed box ({', '.join(names)}; largest excess "
            f"{max(excess.values(), default=0.0):.2e} <= tol {tol:.1e}) and all {2 * n} sampled trajectories "
            f"inside the hull (largest excess {sample_excess:.2e})."
        )
    else:
        parts = [f"{m} is smaller than the exact hull by {excess[m]:.3g}" for m in bad]
        if sample_excess > tol:
            parts.append(f"a sampled trajectory leaves the exact hull by {sample_excess:.3g}")
        detail = "; ".join(parts) + f" (tol {tol:.1e})."
    return InvariantCheck(
        "exact_hull",
        passed,
        detail,
        {"exact": exact, "relaxed": relaxed, "box_excess": excess, "sample_excess": sample_excess, "tol": tol},
    )


def recheck_solution(
    enc: Any, result: Any, *, upto: int | None = None, tol: float = tolerances.RESIMULATION
) -> InvariantCheck:
    r"""Invariant 4: a MILP solution, re-evaluated by ``net.forward``, matches its encoded states.

    The solution's inputs :math:`(x_0, u_i, w_i)` are re-simulated with
    :meth:`NNDM.rollout` (``net.forward`` step by step) and compared with the encoded
    :math:`x_0..x_{upto}`; the encoded pre-activations of every hidden layer are compared
    with :meth:`ReLUNetwork.pre_activations` at the encoded states and inputs.

    Parameters
    ----------
    enc : Encoding
    result : MILPResult or array_like, shape ``(n_cols,)``
    upto : int, optional
        Last step compared (all steps when None; pass ``k`` when the binaries after
        step ``k`` were relaxed).
    tol : float
        Largest allowed difference, scaled by ``max(1, |x|)``.

    Returns
    -------
    InvariantCheck
        ``data``: ``"state_error"``, ``"preactivation_error"``, ``"encoded"`` and
        ``"simulated"`` states ``(upto + 1, n_x)``.
    """
    if not isinstance(enc, Encoding):
        raise TypeError(f"`enc` must be an Encoding; got {type(enc).__name__}.")
    tol = check_nonneg_float("tol", tol)
    x = getattr(result, "x", result)
    if x is None:
        return InvariantCheck("recheck_solution", False, "the result has no solution to re-check.", {})
    x = np.asarray(x, dtype=np.float64)
    if x.shape != (enc.model.n_cols,):
        raise ShapeError(f"the solution has shape {x.shape}; expected ({enc.model.n_cols},) (the encoding's columns).")
    last = enc.horizon if upto is None else int(upto)
    if not 0 <= last <= enc.horizon:
        raise ValidationError(f"`upto` must be an integer in [0, {enc.horizon}]; got {upto!r}.")
    encoded = enc.states(x)[: last + 1]
    simulated = enc.simulate(x)[: last + 1]
    scale = max(1.0, float(np.abs(simulated).max()))
    state_err = float(np.abs(encoded - simulated).max()) / scale
    _, us, ws = enc.inputs(x)
    pre_err = 0.0
    net = enc.dyn.net
    for i in range(last):
        z = np.concatenate([encoded[i], us[i] + ws[i]])
        for layer, pre in enumerate(net.pre_activations(z[None, :])):
            got = enc.map.value(x, "pre", i, layer)
            pre_err = max(pre_err, float(np.abs(got - pre[0]).max()) / max(1.0, float(np.abs(pre).max())))
    passed = state_err <= tol and pre_err <= tol
    detail = (
        f"states x_0..x_{last} re-simulated by NNDM.rollout differ from the encoded ones by {state_err:.2e} "
        f"and hidden pre-activations by {pre_err:.2e} (scaled; tol {tol:.1e})."
    )
    return InvariantCheck(
        "recheck_solution",
        passed,
        detail,
        {"state_error": state_err, "preactivation_error": pre_err, "encoded": encoded, "simulated": simulated},
    )


def check_miqp(
    model: Any,
    *,
    result: Any = None,
    tol: float = 1e-6,
    rel_tol: float = 1e-6,
    agree_tol: float = 1e-5,
    scip: bool = True,
    **oa_options: Any,
) -> InvariantCheck:
    r"""Invariant 5: the outer-approximation MIQP gap is within tolerance, and SCIP agrees.

    Parameters
    ----------
    model : MILPModel
        A convex MIQP (``P`` PSD).
    result : MILPResult, optional
        A ``milpreach.solvers.quadratic.solve_miqp_oa`` result; solved here when None.
    tol, rel_tol : float
        The OA gap must satisfy :math:`U - D \le \max(\text{tol}, \text{rel\_tol}|U|)`.
    agree_tol : float
        With pyscipopt installed (and ``scip=True``), SCIP's native MIQP optimum must
        equal the OA optimum within ``agree_tol * max(1, |U|)``.
    scip : bool
        Compare with SCIP when it is installed.
    **oa_options
        Passed to ``solve_miqp_oa`` when ``result`` is None.

    Returns
    -------
    InvariantCheck
        ``data``: ``"oa"`` (MILPResult), ``"scip"`` (MILPResult or None), ``"gap"``
        (``U - D``), ``"difference"`` (OA vs SCIP optimum, NaN without SCIP).
    """
    if not isinstance(model, MILPModel):
        raise TypeError(f"`model` must be a MILPModel; got {type(model).__name__}.")
    tol = check_nonneg_float("tol", tol)
    rel_tol = check_nonneg_float("rel_tol", rel_tol)
    agree = check_nonneg_float("agree_tol", agree_tol)
    oa = result if result is not None else solve_miqp_oa(model, tol=tol, rel_tol=rel_tol, **oa_options)
    if oa.objective is None:
        detail = f"the outer approximation has no solution (status {oa.status})."
        return InvariantCheck("miqp", False, detail, {"oa": oa})
    U, D = float(oa.objective), float(oa.dual_bound)
    gap = U - D
    gap_ok = gap <= max(tol, rel_tol * abs(U)) * (1 + 1e-9)
    sc = None
    diff = float("nan")
    agree_ok = True
    if scip and has_pyscipopt():
        sc = solve_scip(model)
        if sc.objective is None:
            agree_ok = False
        else:
            diff = abs(float(sc.objective) - U)
            agree_ok = diff <= agree * max(1.0, abs(U))
    passed = bool(gap_ok and agree_ok)
    detail = f"outer approximation: U = {U:.9g}, D = {D:.9g}, U - D = {gap:.2e} after {oa.iterations} iterations"
    detail += f" ({'within' if gap_ok else 'ABOVE'} tol {max(tol, rel_tol * abs(U)):.1e})"
    if sc is not None:
        shown = "no solution" if sc.objective is None else f"{sc.objective:.9g}"
        detail += f"; SCIP's native MIQP optimum {shown} ({'agrees' if agree_ok else 'DISAGREES'}, |diff| = {diff:.2e})"
    return InvariantCheck("miqp", passed, detail + ".", {"oa": oa, "scip": sc, "gap": gap, "difference": diff})


__all__ += ["InvariantCheck", "check_exact_hull", "check_miqp", "recheck_solution"]
