r"""The adversary of the ``exact`` formulation: the worst perturbation for given nominal controls.

For controls :math:`\hat u` and every row :math:`H_j x \le h_j` of the state constraints
on every predicted step :math:`i`, the adversary bounds

.. math:: \max_{w \in W^N} H_j\, x_i(\hat u, w)

over the unrolled big-M encoding of the NNDM with :math:`\hat u` fixed and :math:`w` free
(one MILP per row, on one HiGHS model). A row is certified when the MILP's *dual* bound is
at most :math:`h_j + \text{tol}`; otherwise the MILP's incumbent perturbation is a
scenario that :math:`\hat u` violates. CROWN (the paper's recursion) certifies rows first
when asked: a sound bound below :math:`h_j` needs no MILP.
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from milpreach.bounds.reach import reach
from milpreach.control.problem import RobustTracking, state_constraint_blocks
from milpreach.control.simulate import violation_tolerance
from milpreach.core import tolerances as tol
from milpreach.core.errors import ShapeError, ValidationError
from milpreach.core.sets import Box
from milpreach.core.validation import FloatArray, as_float_array, check_finite, check_nonneg_float, readonly
from milpreach.encoders.encoding import encode
from milpreach.milp.status import SolveStatus
from milpreach.solvers.highs import EXACT_MILP_OPTIONS

__all__ = ["ADVERSARY_OPTIONS", "AdversaryReport", "AdversaryRow", "adversary", "check_controls"]

#: HiGHS options of the adversary MILPs (binaries held tight enough to re-simulate).
ADVERSARY_OPTIONS: Mapping[str, Any] = EXACT_MILP_OPTIONS


@dataclass(frozen=True)
class AdversaryRow:
    """The worst case of one state-constraint row.

    Attributes
    ----------
    block : int
        Index into :func:`~milpreach.control.problem.state_constraint_blocks`.
    step : int
        The predicted step ``i`` (``1..N``) the row constrains.
    row : int
        The row ``j`` of the block's polytope.
    h : float
        Its right-hand side ``h_j``.
    bound : float
        A proven upper bound of ``max_w H_j x_i(û, w)`` (the MILP's dual bound, or the
        CROWN bound when that certified the row).
    value : float
        The largest value reached by a perturbation found (``-inf`` when none was
        computed, i.e. CROWN certified the row).
    w : ndarray, shape ``(N, n_u)``, or None
        The perturbation reaching ``value``.
    method : str
        ``"crown"`` or ``"milp"``.
    status : SolveStatus
        The MILP's status (``OPTIMAL`` for a CROWN-certified row).
    state_error : float
        ``max |encoded - NNDM.rollout|`` of the MILP's solution (0 for CROWN rows).
    """

    block: int
    step: int
    row: int
    h: float
    bound: float
    value: float
    w: FloatArray | None
    method: str
    status: SolveStatus
    state_error: float = 0.0

    @property
    def slack(self) -> float:
        """``h - bound``: how far inside the row the proven worst case is (negative: not certified)."""
        return self.h - self.bound


@dataclass(frozen=True, eq=False)
class AdversaryReport:
    """The worst-case analysis of nominal controls ``us`` at state ``x``.

    Attributes
    ----------
    x : ndarray, shape ``(n_x,)``
    us : ndarray, shape ``(N, n_u)``
    rows : tuple of AdversaryRow
    tol : float
        A row is certified when ``bound <= h + tol``.
    certified : bool
        Every row is certified: every perturbed trajectory stays in ``X`` (and ``X_f``).
    violation : float
        ``max(value - h)`` over the rows: the worst violation actually reached by a
        perturbation found (``-inf`` when every row was certified by CROWN).
    bound_violation : float
        ``max(bound - h)``: the proven worst case (``<= tol`` iff certified).
    milps : int
        MILPs solved.
    state_error : float
        Largest re-simulation error of any MILP solution (invariant 4).
    time : float
    info : dict
        ``"binaries"`` of the encoding, ``"crown_rows"`` certified without a MILP.
    """

    x: FloatArray
    us: FloatArray
    rows: tuple[AdversaryRow, ...]
    tol: float
    certified: bool
    violation: float
    bound_violation: float
    milps: int
    state_error: float
    time: float
    info: dict[str, Any] = field(default_factory=dict)

    @property
    def closed(self) -> bool:
        """True when every MILP closed (so ``bound`` and ``value`` agree to the gap)."""
        return all(r.status is SolveStatus.OPTIMAL for r in self.rows)

    def scenarios(self, limit: int | None = None) -> tuple[FloatArray, ...]:
        """The perturbations that violate a row (``value > h + tol``), worst first, without repeats."""
        bad = sorted(
            (r for r in self.rows if r.w is not None and r.value > r.h + self.tol), key=lambda r: r.h - r.value
        )
        out: list[FloatArray] = []
        for r in bad:
            assert r.w is not None
            if not any(np.allclose(r.w, w, rtol=0.0, atol=tol.ROUNDING) for w in out):
                out.append(r.w)
        return tuple(out if limit is None else out[:limit])

    def worst(self) -> AdversaryRow:
        """The row with the largest proven worst case relative to its bound (``bound - h``)."""
        return max(self.rows, key=lambda r: r.bound - r.h)

    def __repr__(self) -> str:
        return (
            f"AdversaryReport(certified={self.certified}, bound_violation={self.bound_violation:.3g}, "
            f"violation={self.violation:.3g}, rows={len(self.rows)}, milps={self.milps})"
        )


def check_controls(prob: RobustTracking, us: ArrayLike, name: str = "us") -> FloatArray:
    """Finite nominal controls of shape ``(N, n_u)`` (a ``(N,)`` vector when ``n_u = 1``)."""
    arr = as_float_array(name, us)
    N, nu = prob.horizon, prob.control_dim
    if arr.ndim == 1 and nu == 1 and arr.shape[0] == N:
        arr = arr[:, None]
    if arr.shape != (N, nu):
        raise ShapeError(f"`{name}` has shape {arr.shape}; expected ({N}, {nu}): one control per step of the horizon.")
    return np.ascontiguousarray(check_finite(name, arr))


def adversary(
    prob: RobustTracking,
    x: ArrayLike,
    us: ArrayLike,
    *,
    precheck: bool = True,
    tol: float | None = None,
    time_limit: float | None = None,
    options: Mapping[str, Any] | None = None,
) -> AdversaryReport:
    r"""The worst perturbation of every state-constraint row for nominal controls ``us`` at ``x``.

    For each block ``x_i ∈ {H x <= h}`` of
    :func:`~milpreach.control.problem.state_constraint_blocks` and each row ``j``,

    .. math:: \text{bound}_j \ge \max_{w_0..w_{N-1} \in W} H_j\, x_i(u, w),
       \qquad x_{k+1} = x_k + dt\, f(x_k, u_k + w_k),\ x_0 = x,

    from the MILP of the unrolled big-M encoding (:func:`~milpreach.encoders.encode` with
    the controls fixed at ``us`` and ``w`` free in ``W``; pre-activation bounds by CROWN
    over ``{x} × (us ± eps)``). Its dual bound certifies the row, its incumbent is the
    worst perturbation found.

    Parameters
    ----------
    prob : RobustTracking
    x : array_like, shape ``(n_x,)``
    us : array_like, shape ``(N, n_u)``
    precheck : bool
        Certify rows by CROWN first (the recursion boxes over ``us ± eps``); only the
        others go to a MILP. ``False`` runs a MILP for every row (an independent check).
    tol : float, optional
        A row is certified when its bound is at most ``h + tol``; default
        :func:`~milpreach.control.simulate.violation_tolerance` (``1e-9`` of the scale of ``X``).
    time_limit : float, optional
        Seconds for each MILP; one stopped by it contributes its dual bound (sound) and
        its incumbent.
    options : mapping, optional
        Raw HiGHS options (default :data:`ADVERSARY_OPTIONS`).

    Returns
    -------
    AdversaryReport
    """
    if not isinstance(prob, RobustTracking):
        raise TypeError(f"`prob` must be a RobustTracking; got {type(prob).__name__}.")
    xv = prob.check_state(x)
    uv = check_controls(prob, us)
    if not isinstance(precheck, bool):
        raise ValidationError(f"`precheck` must be True or False; got {precheck!r}.")
    tolv = violation_tolerance(prob) if tol is None else check_nonneg_float("tol", tol)
    if time_limit is not None:
        time_limit = float(time_limit)
        if not math.isfinite(time_limit) or time_limit <= 0:
            raise ValidationError(f"`time_limit` must be a finite number > 0; got {time_limit!r}.")
    return _adversary(prob, xv, uv, precheck, tolv, time_limit, options)


def _adversary(
    prob: RobustTracking,
    x: FloatArray,
    us: FloatArray,
    precheck: bool,
    tol: float,
    time_limit: float | None,
    options: Mapping[str, Any] | None,
) -> AdversaryReport:
    """:func:`adversary` on validated input."""
    t0 = time.perf_counter()
    N = prob.horizon
    blocks = state_constraint_blocks(prob)
    eps = prob.eps
    # CROWN over {x} × (us ± eps): sound upper bounds of every row (also a cap on the MILP's)
    boxes = reach(prob.dyn, x, us, eps, method="recursion").boxes
    pending: list[tuple[int, int, int, float, float]] = []  # block, step, row, h, crown bound
    rows: list[AdversaryRow] = []
    for b, (P, i) in enumerate(blocks):
        Hp, Hn = np.maximum(P.H, 0.0), np.minimum(P.H, 0.0)
        crown = Hp @ boxes[i - 1].upper + Hn @ boxes[i - 1].lower
        for j in range(P.n_constraints):
            hj, cj = float(P.h[j]), float(crown[j])
            if precheck and cj <= hj + tol:
                rows.append(AdversaryRow(b, i, j, hj, cj, -math.inf, None, "crown", SolveStatus.OPTIMAL))
            else:
                pending.append((b, i, j, hj, cj))
    milps = 0
    binaries = 0
    worst_error = 0.0
    if pending:
        enc = encode(prob.dyn, N, x, [Box._trusted(u, u) for u in us], eps=eps, bounds="crown")
        binaries = enc.n_binaries
        solver = enc.to_highs({**ADVERSARY_OPTIONS, **(options or {})})
        start = enc.assignment(x, us, np.zeros_like(us))
        for b, i, j, hj, cj in pending:
            P = blocks[b][0]
            c = np.zeros(enc.model.n_cols)
            c[enc.state_columns(i)] = P.H[j]
            # the gap only has to separate "certified" from "violated" at the scale of tol
            res = solver.solve(
                c, sense="max", time_limit=time_limit, mip_rel_gap=0.0, mip_abs_gap=tol / 4.0, warm_start=start
            )
            milps += 1
            bound = min(res.dual_bound if math.isfinite(res.dual_bound) else math.inf, cj)
            value, w, err = -math.inf, None, 0.0
            if res.x is not None:
                # HiGHS may leave w a rounding error outside W: the scenario is the clipped one
                w = readonly(np.clip(enc.inputs(res.x)[2], -eps, eps))
                value = float(P.H[j] @ prob.dyn.rollout(x, us, w)[i])
                err = float(enc.state_error(res.x))
                worst_error = max(worst_error, err)
                start = np.array(res.x)
            rows.append(AdversaryRow(b, i, j, hj, bound, value, w, "milp", res.status, err))
    rows.sort(key=lambda r: (r.block, r.row))
    certified = all(r.bound <= r.h + tol for r in rows)
    violation = max((r.value - r.h for r in rows), default=-math.inf)
    bound_violation = max((r.bound - r.h for r in rows), default=-math.inf)
    return AdversaryReport(
        x=readonly(np.array(x)),
        us=readonly(np.array(us)),
        rows=tuple(rows),
        tol=tol,
        certified=certified,
        violation=violation,
        bound_violation=bound_violation,
        milps=milps,
        state_error=worst_error,
        time=time.perf_counter() - t0,
        info={"binaries": binaries, "crown_rows": sum(r.method == "crown" for r in rows)},
    )
