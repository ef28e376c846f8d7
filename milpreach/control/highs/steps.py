r"""The HiGHS formulations of robust tracking MPC: ``exact``, ``reach-linear``, ``naive`` and ``tube``.

Each step problem is solved *globally*, with a lower and an upper bound on its optimum:
the nominal dynamics enter exactly (the big-M disjunction of every ReLU, resolved by a
branch and bound over control cells whose leaves are QPs, :mod:`milpreach.control.highs.cells`,
or, with ``method="milp"``, by one big-M MILP master with outer approximation,
:mod:`milpreach.control.highs.milp_search`), and ``exact`` adds the semi-infinite robust
constraint, enforced by scenarios and certified by the adversary MILP
(:func:`milpreach.control.highs.adversary.adversary`).

Registered pairs: ``("exact", "highs")``, ``("reach-linear", "highs")``,
``("naive", "highs")``, ``("tube", "highs")``.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from concurrent.futures import Executor
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
from numpy.typing import ArrayLike

from milpreach.bounds.reach import reach
from milpreach.control.highs.adversary import AdversaryReport, _adversary, check_controls
from milpreach.control.highs.cell_problem import CellProblem, StateRows
from milpreach.control.highs.cells import CellSearch
from milpreach.control.highs.milp_search import MilpSearch
from milpreach.control.highs.search_types import CellOptions, CellResult, Certification
from milpreach.control.mpc import FORMULATIONS, StepContext, StepSolver, available_formulations, register
from milpreach.control.polish import bounds_violation, state_violation
from milpreach.control.problem import (
    RobustTracking,
    box_in_polytope_violation,
    reach_linear_bounds,
    reach_linear_constraints,
    state_constraint_blocks,
)
from milpreach.control.results import StepStatus
from milpreach.control.simulate import violation_tolerance
from milpreach.control.step import Candidate, Check, PreparedStep, TemplateStep, nominal_rollout
from milpreach.control.tube.sets import tube_sets_at
from milpreach.control.tube.step import TubeStep
from milpreach.core.errors import SolverError, ValidationError
from milpreach.core.sets import Box
from milpreach.core.validation import FloatArray, check_nonneg_float, check_positive_float, check_positive_int
from milpreach.milp.status import SolveStatus
from milpreach.solvers.qp import QP_BACKENDS

__all__ = [
    "IPOPT_PARTNER",
    "METHODS",
    "WARM_STARTS",
    "ExactHighs",
    "HighsStep",
    "NaiveHighs",
    "ReachLinearHighs",
    "TubeHighs",
    "formulation_violation",
]

#: Values of the ``warm_start`` option: where the first incumbent comes from.
WARM_STARTS = ("previous", "ipopt", "none")

#: Values of the ``method`` option: the global solver of the step problem.
METHODS = ("cells", "milp")

#: The IPOPT formulation whose solution warm-starts each HiGHS formulation
#: (``warm_start="ipopt"``, and :func:`~milpreach.control.crossval.cross_validate`): for
#: ``exact`` it is ``reach``, whose feasible set lies inside exact's; else the same formulation.
IPOPT_PARTNER = {"exact": "reach", "reach-linear": "reach-linear", "naive": "naive", "tube": "tube"}


# ====================================================================== constraint re-checks
def _blocks_violation(prob: RobustTracking, boxes: tuple[Box, ...]) -> float:
    worst = -math.inf
    for P, i in state_constraint_blocks(prob):
        worst = max(worst, float(box_in_polytope_violation(P, boxes[i - 1].lower, boxes[i - 1].upper).max()))
    return worst


def formulation_violation(
    prob: RobustTracking,
    formulation: str,
    x: ArrayLike,
    us: ArrayLike,
    u_prev: ArrayLike | None = None,
) -> float:
    r"""How far nominal controls ``us`` are from feasible in ``formulation``'s constraints (numpy).

    The worst excess of any constraint (``<= 0`` means feasible; compare with a tolerance):

    - ``"naive"``: :math:`\hat x_i \in X` (and ``X_f``) on the NNDM rollout, :math:`\hat u_i \in U`;
    - ``"reach"``: the recursion boxes :math:`R_i` over :math:`\hat u \pm \varepsilon` inside
      ``X``, :math:`\hat u_i \in U \ominus W`;
    - ``"reach-linear"``: :math:`G \hat u \le g` (:func:`~milpreach.control.problem.reach_linear_constraints`),
      :math:`\hat u_i \in U \ominus W`;
    - ``"tube"``: :math:`\hat x_i \in X \ominus Z_k`, :math:`\hat u_i \in U \ominus K Z_k \ominus W`
      with the tube sets linearized at ``(x, u_prev)`` (``nan`` when they cannot be built);
    - ``"exact"``: the adversary's proven worst case of every row (``max bound - h``),
      :math:`\hat u_i \in U \ominus W`.

    Parameters
    ----------
    prob : RobustTracking
    formulation : str
    x : array_like, shape ``(n_x,)``
    us : array_like, shape ``(N, n_u)``
    u_prev : array_like, shape ``(n_u,)``, optional
        The tube's linearization control (default zeros, a fresh controller's).

    Returns
    -------
    float
    """
    if not isinstance(prob, RobustTracking):
        raise TypeError(f"`prob` must be a RobustTracking; got {type(prob).__name__}.")
    xv = prob.check_state(x)
    uv = check_controls(prob, us)
    tight = prob.tightened_controls()
    if formulation == "naive":
        return max(state_violation(prob, prob.dyn.rollout(xv, uv)), bounds_violation(uv, prob.U))
    if formulation == "reach":
        boxes = reach(prob.dyn, xv, uv, prob.eps, method="recursion").boxes
        return max(_blocks_violation(prob, boxes), bounds_violation(uv, tight))
    if formulation == "reach-linear":
        G, g = reach_linear_constraints(prob, xv)
        return max(float(np.max(G @ uv.reshape(-1) - g)), bounds_violation(uv, tight))
    if formulation == "tube":
        up = np.zeros(prob.control_dim) if u_prev is None else np.asarray(u_prev, dtype=np.float64)
        try:
            tube = tube_sets_at(prob, xv, up)
        except (ValidationError, SolverError):
            return math.nan
        xs = prob.dyn.rollout(xv, uv)
        return max(state_violation(prob, xs, list(tube.state_shrink)), bounds_violation(uv, tube.controls))
    if formulation == "exact":
        rep = _adversary(prob, xv, uv, True, violation_tolerance(prob), None, None)
        return max(rep.bound_violation, bounds_violation(uv, tight))
    raise ValidationError(
        f"`formulation` must be one of 'exact', 'naive', 'reach', 'reach-linear', 'tube'; got {formulation!r}."
    )


# ====================================================================== the common step
@dataclass(kw_only=True)
class HighsPrepared(PreparedStep):
    """A prepared global step: the state rows the search imposes on the nominal and scenario trajectories."""

    nominal_rows: tuple[StateRows, ...] = ()
    scenario_rows: tuple[StateRows, ...] = ()
    G: FloatArray | None = None
    g: FloatArray | None = None


def _rows(prob: RobustTracking, shrink: tuple[FloatArray, ...] | None = None) -> tuple[StateRows, ...]:
    out = []
    for b, (P, i) in enumerate(state_constraint_blocks(prob)):
        h = P.h if shrink is None else P.h - shrink[b]
        out.append(StateRows(np.asarray(P.H), np.asarray(h), i))
    return tuple(out)


def _status_of(res: CellResult) -> StepStatus:
    if res.u is None:
        return StepStatus.INFEASIBLE if res.status is SolveStatus.INFEASIBLE else StepStatus.FALLBACK
    return StepStatus.OPTIMAL if res.status is SolveStatus.OPTIMAL else StepStatus.FEASIBLE


class HighsStep(TemplateStep):
    r"""Base of the HiGHS formulations: the step problem solved globally, with certified bounds.

    The nominal trajectory is the NNDM rollout from :math:`x_k` (exact: its ReLUs are
    the big-M disjunction); the cost is Problem 1's on it. The global optimum is found by
    a branch and bound over cells of the control box (:mod:`milpreach.control.highs.cells`):
    CROWN-based QP bounds prune cells, and cells with few unstable neurons are solved
    exactly, one QP per activation pattern. The result carries ``lower_bound`` (proven)
    and ``upper_bound`` (the cost of the returned, re-checked controls).

    Parameters
    ----------
    prob : RobustTracking
    gap_abs, gap_rel : float
        Stop when ``upper - lower <= max(gap_abs, gap_rel |upper|)`` (defaults 1e-8).
    time_limit : float, optional
        Seconds per step. None (the default): no limit, the search runs until its gap
        closes, so an ``exact`` answer is exact and the same on a fast machine and on a
        loaded one. Past ``N = 1`` on deep networks whose neurons are unstable over the
        control box a step can take thousands of cells (benchmarks/results.md); a
        real-time loop should pass a limit (or ``node_limit``, the deterministic budget). A step stopped by it is
        ``FEASIBLE`` when a certified incumbent exists: that point is applied, ``cost``
        and ``upper_bound`` are its cost, ``lower_bound`` is the proven bound,
        ``info["search_status"]`` is ``"time_limit"`` and ``info["message"]`` says so;
        otherwise ``FALLBACK``, with the fallback control, ``lower_bound`` and
        ``upper_bound = None``. Never ``OPTIMAL``.
    node_limit : int, optional
        Cells per step, with the same reporting (``"node_limit"``).
    max_patterns : int
        Leaves have at most this many activation patterns (default 16).
    qp : {"auto", "highs", "clarabel"}
        Solver of the cells' small QPs: ``"auto"`` (default) takes Clarabel when it is
        installed (it comes with cvxpy; several times faster on these tiny dense QPs), else
        HiGHS. Either way the bounds are re-derived from the returned primal and dual
        values by weak duality, so the solver's accuracy cannot make a bound unsound.
    warm_start : {"previous", "ipopt", "none"}
        First incumbents: the previous step's solution shifted by one step (default);
        also the IPOPT formulation's solution (``"ipopt"``: ``reach`` for ``exact``, the
        same formulation otherwise); or nothing.
    method : {"cells", "milp"}
        ``"cells"`` (default): the branch and bound over control cells
        (:mod:`milpreach.control.highs.cells`). ``"milp"``: one big-M MILP master on HiGHS
        with outer approximation of the cost and, for ``exact``, scenario copies, all in one
        loop (:mod:`milpreach.control.highs.milp_search`) — the same global optimum, usually much
        slower (tens of seconds at ``N = 3`` on the shipped models, against a fraction of
        a second), kept as an independent exact solver.
    executor : concurrent.futures.Executor, optional
        Bound large batches of cells in parallel on it (``method="cells"``): see
        :class:`~milpreach.control.highs.search_types.CellOptions` ``executor``. The search and
        its answer are the same with or without it. The controller does not shut it down.
    workers : int
        Chunks per batch handed to ``executor`` (its worker count; default 1).
    check_tol : float, optional
        Tolerance of the re-check of the returned controls; default
        :func:`~milpreach.control.simulate.violation_tolerance` (``1e-9`` of the scale of ``X``).
        Candidates are produced strictly inside the constraints by this margin.

    Notes
    -----
    ``info`` holds ``nodes``, ``leaves``, ``qps``, ``binaries`` (unstable neurons of the
    whole box: the big-M MILP's binaries), ``max_leaf_binaries``, ``gap``, ``violation``,
    ``verified``, ``state_error`` (the solution's affine model against ``NNDM.rollout``),
    ``search_status`` and ``message``. An infeasible step (empty tightened sets, or every
    cell proven infeasible) is ``INFEASIBLE``; a step without a usable solution is
    ``FALLBACK``; both apply :func:`~milpreach.control.mpc.fallback_controls`.
    """

    certifies_infeasibility = True
    options: ClassVar[tuple[str, ...]] = (
        "check_tol",
        "executor",
        "gap_abs",
        "gap_rel",
        "max_patterns",
        "method",
        "node_limit",
        "qp",
        "time_limit",
        "warm_start",
        "workers",
    )

    def __init__(
        self,
        prob: RobustTracking,
        *,
        gap_abs: float = 1e-8,
        gap_rel: float = 1e-8,
        time_limit: float | None = None,
        node_limit: int | None = None,
        max_patterns: int = 16,
        qp: str = "auto",
        warm_start: str = "previous",
        check_tol: float | None = None,
        method: str = "cells",
        executor: Executor | None = None,
        workers: int = 1,
        **unknown: Any,
    ) -> None:
        self._reject_unknown(unknown)
        super().__init__(prob)
        gap_abs = check_nonneg_float("gap_abs", gap_abs)
        gap_rel = check_nonneg_float("gap_rel", gap_rel)
        tl = None if time_limit is None else check_positive_float("time_limit", time_limit)
        nl = None if node_limit is None else check_positive_int("node_limit", node_limit)
        mp = check_positive_int("max_patterns", max_patterns)
        if qp not in ("auto", *QP_BACKENDS):
            raise ValidationError(f"`qp` must be one of {['auto', *QP_BACKENDS]}; got {qp!r}.")
        if warm_start not in WARM_STARTS:
            raise ValidationError(f"`warm_start` must be one of {list(WARM_STARTS)}; got {warm_start!r}.")
        if method not in METHODS:
            raise ValidationError(f"`method` must be one of {list(METHODS)}; got {method!r}.")
        self.method = method
        self.check_tol = (
            violation_tolerance(prob) if check_tol is None else check_positive_float("check_tol", check_tol)
        )
        self.warm_start = warm_start
        self.cell_options = CellOptions(
            max_patterns=mp,
            gap_abs=gap_abs,
            gap_rel=gap_rel,
            time_limit=tl,
            node_limit=nl,
            qp=_resolve_qp(qp),
            executor=executor,
            workers=workers,
        )
        self.tight_controls = prob.tightened_controls()
        self._ipopt: StepSolver | None = None

    # ------------------------------------------------------------------ formulation hooks
    def _certifier(
        self, x: FloatArray, prep: HighsPrepared
    ) -> tuple[Callable[[FloatArray], Certification] | None, Callable[[FloatArray], bool] | None]:
        """The robustness check of candidates (``exact`` only) and a cheap sufficient test."""
        return None, None

    def _initial_scenarios(self) -> tuple[FloatArray, ...]:
        return ()

    def _finish(self, res: CellResult) -> None:
        """Hook after each search (``exact`` keeps its scenarios)."""

    # ------------------------------------------------------------------ one step
    def reset(self) -> None:
        if self._ipopt is not None:
            self._ipopt.reset()

    def _ipopt_guess(self, x: FloatArray, refs: FloatArray, context: StepContext) -> FloatArray | None:
        if self._ipopt is None:
            key = (IPOPT_PARTNER[self.formulation], "ipopt")
            # the IPOPT pairs register when their module is first imported
            # (available_formulations imports every plugin): a controller built for HiGHS
            # alone has not imported it yet
            if key not in FORMULATIONS and key not in available_formulations():
                return None
            self._ipopt = FORMULATIONS[key](self.prob)
        step = self._ipopt.solve(x, refs, context)
        return np.array(step.u_nominal) if step.ok else None

    def _search(self, x: FloatArray, refs: FloatArray, context: StepContext, prep: PreparedStep) -> Candidate:
        assert isinstance(prep, HighsPrepared) and prep.controls is not None
        prob = self.prob
        N = prob.horizon
        box = prep.controls
        problem = CellProblem(
            dyn=prob.dyn,
            x=x,
            refs=refs,
            Q=np.asarray(prob.Q),
            Qf=np.asarray(prob.Qf),
            R=np.asarray(prob.R),
            lower=np.tile(box.lower, (N, 1)),
            upper=np.tile(box.upper, (N, 1)),
            nominal_rows=prep.nominal_rows,
            scenario_rows=prep.scenario_rows,
            G=prep.G,
            g=prep.g,
            feas_tol=self.check_tol,
        )
        search: CellSearch | MilpSearch
        if self.method == "cells":
            search = CellSearch(problem, self.cell_options, self._initial_scenarios())
        else:
            search = MilpSearch(problem, self.cell_options, self._initial_scenarios())
        certify, quick = self._certifier(x, prep)
        t_solve = time.perf_counter()
        starts: list[tuple[str, FloatArray]] = []
        if self.warm_start != "none" and context.guess is not None:
            starts.append(("previous", np.array(context.guess)))
        if self.warm_start == "ipopt":
            guess = self._ipopt_guess(x, refs, context)
            if guess is not None:
                starts.append(("ipopt", guess))
        accepted = []
        for name, u0 in starts:
            if search.offer(u0, certify) == "accepted":
                accepted.append(name)
        res = search.run(certify, quick)
        self._finish(res)
        solve_time = time.perf_counter() - t_solve
        info: dict[str, Any] = {
            "method": self.method,
            "search_status": str(res.status),
            "message": res.message,
            "nodes": res.nodes,
            "leaves": res.leaves,
            "qps": res.qps,
            "qp_failures": res.qp_failures,
            "binaries": res.root_unstable,
            "max_leaf_binaries": res.max_leaf_unstable,
            "scenarios": len(res.scenarios),
            "scenario_list": res.scenarios,
            "iterations": res.iterations,
            "certifications": res.certifications,
            "gap": res.gap,
            "gap_tol": search.gap_tol(),
            "state_error": res.state_error,
            "warm_started": tuple(accepted),
            "time_limit": self.cell_options.time_limit,
            **res.info,
        }
        status = _status_of(res)
        if res.u is None:
            info["reason"] = "every control cell is infeasible" if status is StepStatus.INFEASIBLE else res.message
            lower = math.inf if status is StepStatus.INFEASIBLE else res.lower
            return Candidate(None, status, info, solve_time, lower=lower)
        return Candidate(np.array(res.u), status, info, solve_time, lower=res.lower, source="the search")


def _resolve_qp(qp: str) -> str:
    """``qp="auto"``: DAQP, else Clarabel, else HiGHS (the first importable).

    DAQP's dual active set solves the cell search's QPs 10-100x faster than Clarabel or
    HiGHS with the same optimal values (benchmarks, QP section).
    """
    if qp != "auto":
        return qp
    for name in ("daqp", "clarabel"):
        try:
            __import__(name)
        except ImportError:  # pragma: no cover - both are dependencies
            continue
        return name
    return "highs"


# ====================================================================== the formulations
@register("naive", "highs")
class NaiveHighs(HighsStep):
    r"""The disturbance ignored, solved globally: :math:`\hat x_i \in X` (and ``X_f``), :math:`\hat u_i \in U`.

    .. math::
        \min_{\hat u}\ J(\hat x, \hat u) \quad\text{s.t.}\quad
        \hat x_{i+1} = \hat x_i + dt\, f(\hat x_i, \hat u_i),\ \hat x_0 = x_k,\quad
        H \hat x_i \le h\ (i = 1..N),\quad \hat u_i \in U

    — the same problem as ``("naive", "ipopt")``, to its global optimum.
    """

    def _prepare(self, x: FloatArray, refs: FloatArray, context: StepContext) -> HighsPrepared:
        return HighsPrepared(controls=self.prob.U, nominal_rows=_rows(self.prob))

    def _check(self, x: FloatArray, u: FloatArray, prep: HighsPrepared) -> Check:
        xs = nominal_rollout(self.prob.dyn, x, u)
        return Check(max(state_violation(self.prob, xs), bounds_violation(u, prep.controls)), (), {})


@register("reach-linear", "highs")
class ReachLinearHighs(HighsStep):
    r"""``reach-linear`` solved globally: :math:`G \hat u \le g`, :math:`\hat u_i \in U \ominus W`.

    ``G, g`` from :func:`~milpreach.control.problem.reach_linear_constraints` (the
    recursion with its relaxations fixed over ``U``, so ``R_i`` is affine in ``û``); the
    cost is Problem 3's on the exact nominal rollout — the same problem as
    ``("reach-linear", "ipopt")``. ``sets`` are the affine boxes ``R_i(û)``.
    """

    def _prepare(self, x: FloatArray, refs: FloatArray, context: StepContext) -> HighsPrepared:
        t0 = time.perf_counter()
        G, g = reach_linear_constraints(self.prob, x)
        lin = reach_linear_bounds(self.prob, x)
        set_time = time.perf_counter() - t0
        return HighsPrepared(
            controls=self.tight_controls, G=np.asarray(G), g=np.asarray(g), set_time=set_time, data={"lin": lin}
        )

    def _check(self, x: FloatArray, u: FloatArray, prep: HighsPrepared) -> Check:
        G, g, lin = prep.G, prep.g, prep.data["lin"]
        assert G is not None and g is not None
        lo, hi = lin.boxes(u)
        worst = max(float(np.max(G @ u.reshape(-1) - g)), bounds_violation(u, prep.controls))
        boxes = tuple(Box._trusted(np.minimum(lo[i], hi[i]), np.maximum(lo[i], hi[i])) for i in range(lo.shape[0]))
        return Check(worst, boxes, {})


@register("tube", "highs")
class TubeHighs(TubeStep, HighsStep):
    r"""The tube baseline (Problem 2) solved globally.

    .. math::
        \min_{\hat u}\ J \quad\text{s.t.}\quad
        \hat x_{i+1} = \hat x_i + dt\, f(\hat x_i, \hat u_i),\ \hat x_0 = x_k,\quad
        \hat x_i \in X \ominus Z_k,\quad \hat u_i \in U \ominus K Z_k \ominus W

    with :math:`K, Z_k` from :func:`~milpreach.control.tube.sets.tube_sets_at` (linearized at
    ``(x_k, u_{k-1})``); applied :math:`u = \hat u_0 + K(x_k - \hat x_0) = \hat u_0`.
    ``sets`` is ``(Z_k,)``.

    Parameters
    ----------
    mrpi_epsilon, mrpi_relative, mrpi_max_terms, set_cache
        See :class:`~milpreach.control.tube.step.TubeStep`.
    **options
        Those of :class:`HighsStep`.
    """

    options: ClassVar[tuple[str, ...]] = (*HighsStep.options, *TubeStep.tube_options)

    def _prepare(self, x: FloatArray, refs: FloatArray, context: StepContext) -> HighsPrepared:
        found, set_time, cached = self._tube_sets(x, context.u_prev)
        if isinstance(found, str):
            return HighsPrepared(controls=None, set_time=set_time, failed=found)
        tube = found
        return HighsPrepared(
            controls=tube.controls,
            nominal_rows=_rows(self.prob, tube.state_shrink),
            set_time=set_time,
            infeasible=self._tube_infeasible(tube),
            data={"tube": tube, "sets_cached": cached},
        )


@register("exact", "highs")
class ExactHighs(HighsStep):
    r"""The semi-infinite robust problem, solved globally and certified.

    .. math::
        \min_{\hat u \in (U \ominus W)^N}\ J(\hat x, \hat u) \quad\text{s.t.}\quad
        x_i(\hat u, w) \in X\ (i = 1..N),\ x_N(\hat u, w) \in X_f
        \quad \forall w \in W^N,

    with :math:`\hat x = x(\hat u, 0)` the nominal NNDM rollout (Problem 1's cost on the
    nominal trajectory) and :math:`x(\hat u, w)` the perturbed open-loop trajectory.

    It is solved by scenarios: the search minimizes the cost subject to
    :math:`x(\hat u, w^s) \in X` for a finite set of scenarios (the nominal one,
    :math:`w = 0`, among them), exactly (big-M disjunction, enumerated in cells); every
    candidate incumbent goes to the adversary (:func:`~milpreach.control.highs.adversary.adversary`),
    which certifies it (every row's MILP dual bound within ``h + check_tol``) or returns
    the worst perturbations, which become scenarios — all in one loop, the cells and
    their bounds kept. The search's lower bound holds for every scenario set (fewer
    constraints), so the final gap is certified; the returned controls are certified
    robust. Scenarios are kept from one step to the next (they stay valid constraints).

    Notes
    -----
    ``info["adversary"]`` is the final :class:`~milpreach.control.highs.adversary.AdversaryReport`;
    ``sets`` are the recursion boxes at the solution tightened by the adversary's bounds
    on coordinate rows (sound outer boxes of the perturbed states).
    """

    def __init__(self, prob: RobustTracking, **options: Any) -> None:
        super().__init__(prob, **options)
        self._scenarios: tuple[FloatArray, ...] = ()
        self._reports: dict[bytes, AdversaryReport] = {}

    def reset(self) -> None:
        super().reset()
        self._scenarios = ()

    def _initial_scenarios(self) -> tuple[FloatArray, ...]:
        return self._scenarios

    def _finish(self, res: CellResult) -> None:
        self._scenarios = res.scenarios

    def _prepare(self, x: FloatArray, refs: FloatArray, context: StepContext) -> HighsPrepared:
        rows = _rows(self.prob)
        self._reports = {}
        return HighsPrepared(controls=self.tight_controls, nominal_rows=rows, scenario_rows=rows)

    def _report(self, x: FloatArray, u: FloatArray) -> AdversaryReport:
        key = u.tobytes()
        rep = self._reports.get(key)
        if rep is None:
            rep = _adversary(self.prob, x, u, True, self.check_tol, None, None)
            self._reports[key] = rep
        return rep

    def _certifier(
        self, x: FloatArray, prep: HighsPrepared
    ) -> tuple[Callable[[FloatArray], Certification] | None, Callable[[FloatArray], bool] | None]:
        prob, tol = self.prob, self.check_tol

        def certify(u: FloatArray) -> Certification:
            rep = self._report(x, np.asarray(u, dtype=np.float64))
            if rep.certified:
                return Certification(True, (), {"milps": rep.milps})
            return Certification(False, rep.scenarios(limit=3), {"milps": rep.milps})

        def quick(u: FloatArray) -> bool:
            boxes = reach(prob.dyn, x, u, prob.eps, method="recursion").boxes
            return _blocks_violation(prob, boxes) <= tol

        return certify, quick

    def _check(self, x: FloatArray, u: FloatArray, prep: HighsPrepared) -> Check:
        t0 = time.perf_counter()
        rep = self._report(x, np.asarray(u, dtype=np.float64))
        boxes = list(reach(self.prob.dyn, x, u, self.prob.eps, method="recursion").boxes)
        blocks = state_constraint_blocks(self.prob)
        for r in rep.rows:
            P, i = blocks[r.block]
            row = P.H[r.row]
            j = int(np.argmax(np.abs(row)))
            if np.count_nonzero(row) == 1 and row[j] != 0:
                # a coordinate row bounds x_i[j] on one side: tighten the box with it
                lo, hi = np.array(boxes[i - 1].lower), np.array(boxes[i - 1].upper)
                if row[j] > 0:
                    hi[j] = min(hi[j], r.bound / row[j])
                else:
                    lo[j] = max(lo[j], r.bound / row[j])
                boxes[i - 1] = Box._trusted(np.minimum(lo, hi), np.maximum(lo, hi))
        worst = max(rep.bound_violation, bounds_violation(u, prep.controls))
        info = {"adversary": rep, "adversary_milps": rep.milps, "adversary_state_error": rep.state_error}
        return Check(worst, tuple(boxes), info, time.perf_counter() - t0)
