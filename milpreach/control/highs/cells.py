r"""Global minimization of an MPC step's nominal cost by branch and bound over control cells.

The step problems of the HiGHS formulations all read

.. math::
    \min_{\hat u \in C_0}\; J(\hat u) = \sum_{i<N} (\hat x_i - r_i)^\top Q (\hat x_i - r_i)
        + \hat u_i^\top R \hat u_i + (\hat x_N - r_N)^\top Q_f (\hat x_N - r_N)
    \quad\text{s.t.}\quad H \hat x_i \le h,\;\; G \hat u \le g,\;\;
    H x_i(\hat u, w^s) \le h \;\; (s \in S)

with :math:`\hat x = x(\hat u, 0)` the NNDM rollout from the point :math:`x_k` and
:math:`x(\hat u, w^s)` the rollouts under a finite set of perturbation scenarios. The
controls are few (:math:`N n_u`), so instead of one big-M MILP over the whole box this
module splits the box into cells:

- on every cell, CROWN bounds every pre-activation of every trajectory copy (nominal and
  scenarios); neurons whose bounds have one sign are *stable*;
- a cell's lower bound comes from CROWN's linear bounds of the states
  (:math:`\underline A u + \underline a \le y \le \overline A u + \overline a`): in closed
  form by coordinate when the weights are diagonal and the rows bound coordinates
  (:meth:`~milpreach.control.highs.cell_qps.CellQPs.separable_lb`), else as a convex QP;
  every bound is certified by weak duality or convexity
  (:func:`~milpreach.solvers.qp.certified_lower_bound`), so no solver tolerance can make
  it unsound;
- a second bound linearizes the cost at a trajectory (a convex cost lies above its
  tangent) and bounds the tangent, one linear function of the whole trajectory, by a
  single CROWN pass from :math:`x_N` back to :math:`x_0`
  (:func:`~milpreach.control.highs.cell_bounds.linearized_lb`); a few rounds of ascent
  on its tangent points and on the unstable neurons' lower slopes, warm-started from the
  parent cell's, move it towards its best value, the minimum over the triangle
  relaxation of every neuron; the best round's bound is a separable quadratic of
  :math:`\hat u` valid on the whole cell, so minimized over each child's box it bounds
  the children before their own CROWN pass, and prunes many of them without one;
- a cell with few unstable neurons is a *leaf*: each activation pattern of its unstable
  neurons makes every copy affine in :math:`\hat u` on a polyhedron, so the leaf is solved
  exactly by one small QP per pattern — the big-M MILP's disjunction, enumerated; a small
  cell takes more patterns (where kinks meet at the optimum, the cells around it keep
  their few unstable neurons however small they get);
- other cells are bisected along their widest coordinate relative to the root box, a
  width of step ``i``'s controls weighted by ``sqrt(N - i)`` (they drive the neurons of
  ``N - i`` steps), several times in one round while the frontier is small; cells whose
  bound cannot beat the incumbent are pruned;
- once the open cells stop decreasing after thousands of cells (deep networks, where
  CROWN's per-coordinate bounds stay loose on small cells), a cell too large for a leaf
  that CROWN's QP leaves open is bounded by the QP over the triangle relaxation of all its
  neurons (:meth:`~milpreach.control.highs.cell_qps.CellQPs.triangle_qp_lb`), certified the same way;
- the minimizers of the cells' relaxations are tried as incumbents (primal heuristic);
- optionally, large batches of new cells are bounded in chunks on a
  ``concurrent.futures.Executor`` (:class:`CellPool`), with the same result.

A leaf's best point is offered to a *certifier* (the adversary of the ``exact``
formulation); a rejected point adds its worst perturbations as scenarios, and the leaf is
solved again with them. The search stops when the incumbent's cost is within the gap
tolerance of the smallest open lower bound: a global optimum with a certified gap, the
big-M MIQP's own answer (the tests compare the two), at a small fraction of its time on
the shipped models (the big-M disjunction over the whole box makes HiGHS's relaxation
weak; on a cell most neurons are stable).

The module holds the search (queue, splits, incumbents, limits); the problem and its
cost are in :mod:`~milpreach.control.highs.cell_problem`, CROWN's bounds of a batch of
cells in :mod:`~milpreach.control.highs.cell_bounds`, and the QP bounds and the leaves'
exact solve in :mod:`~milpreach.control.highs.cell_qps`.

References
----------
Land, Doig, "An automatic method of solving discrete programming problems",
Econometrica 28 (1960); Bunel, Turkaslan, Torr, Kohli, Kumar, "A unified view of piecewise
linear neural network verification", NeurIPS 2018 (branch and bound over input domains).
"""

from __future__ import annotations

import dataclasses
import heapq
import itertools
import math
import pickle
import threading
import time
import uuid
from collections.abc import Callable, Sequence
from concurrent.futures import Executor, Future
from dataclasses import dataclass
from typing import Any

import numpy as np

from milpreach.control.highs.cell_bounds import (
    BoundsBatch,
    CopyBounds,
    Linearized,
    cell_bounds,
    gather,
    linearized_lb,
    net_of,
    nominal_pres,
    separable_min,
)
from milpreach.control.highs.cell_problem import CellProblem, RowStack, StateRows, StepCost
from milpreach.control.highs.cell_qps import CellQPs
from milpreach.control.highs.search_types import CellOptions, CellResult, Certification
from milpreach.core.blas import blas_single_threaded
from milpreach.core.memory import keep_freed_memory
from milpreach.core.validation import FloatArray, readonly
from milpreach.milp.status import SolveStatus
from milpreach.solvers.qp import SmallQP

__all__ = ["BoundedCells", "CellPool", "CellSearch"]


# ====================================================================== the search
@dataclass(frozen=True, eq=False)
class BoundedCells:
    """The cells of one batch that :meth:`CellSearch.bound_batch` kept, with what it found on them.

    Attributes
    ----------
    kept : list of int
        Rows of the batch kept (bound below the cut, not proven infeasible), in order.
    lb : ndarray, shape ``(K,)``
        Their bounds.
    bounds : list of list of CopyBounds
        Their CROWN bounds, ``[cell][copy]``.
    inside : ndarray of bool, shape ``(K,)``, or None
        Whether the separable bound is the relaxation QP's (None without coordinate rows).
    linearized : ndarray of bool, shape ``(K,)``
        Whether the linearized bound ran on the cell (its tangents and slopes are then
        rows of ``tangents`` and ``slopes``).
    tangents, slopes : ndarray or None
        The last tangent points ``(K, N + 1, n_x)`` and lower slopes of the linearized bound.
    lin_points : ndarray, shape ``(M, N n_u)``, or None
        The linearized bounds' minimizers (candidate incumbents), of every cell it ran on.
    sep_points : ndarray, shape ``(K, N n_u)``, or None
        The separable bounds' minimizers of the kept cells.
    lin_coef, lin_base : ndarray or None
        The linearized bounds as functions of the controls (:class:`Linearized`), rows as
        ``tangents``.
    """

    kept: list[int]
    lb: FloatArray
    bounds: list[list[CopyBounds]]
    inside: FloatArray | None
    linearized: FloatArray
    tangents: FloatArray | None
    slopes: FloatArray | None
    lin_points: FloatArray | None
    sep_points: FloatArray | None
    lin_coef: FloatArray | None
    lin_base: FloatArray | None


class _Cell:
    __slots__ = ("copies", "hi", "lb", "lin", "live", "lo", "relaxed", "slopes", "splits", "tangent", "triangle")

    def __init__(self, lo: FloatArray, hi: FloatArray, lb: float, copies: list[CopyBounds], splits: int = 0) -> None:
        self.lo = lo
        self.hi = hi
        self.lb = lb
        self.copies = copies
        self.relaxed = -1  # number of copies the relaxation QP bound was computed with
        self.triangle = -1  # the same for the triangle relaxation QP
        self.splits = splits
        # the tangent points of the linearized bound (linearized_lb), for the children's first round
        self.tangent: FloatArray | None = None
        # and its last lower slopes of the neurons, likewise
        self.slopes: FloatArray | None = None
        # the linearized bound as a function of the controls (Linearized.coef, .base): a
        # bound of every sub-cell too
        self.lin: tuple[FloatArray, float] | None = None
        # (number of copies, live copy indices, their live rows), see CellSearch._live_copies
        self.live: tuple[int, list[int], list[list[StateRows]]] | None = None


Certifier = Callable[[FloatArray], Certification]

# A cell is bisected at most this many times in one round (2^5 = 32 children), and a round
# of a small frontier aims at this many times `batch` children.
_MAX_LEVELS = 5
_SPLIT_TARGET = 4

# Each round of the linearized bound (linearized_lb) moves the tangent points this much of
# the way to the relaxed trajectory.
_TANGENT_DAMPING = 0.2

# A cell narrower than _SMALL_CELL_WIDTH of the root box everywhere is a leaf with up to
# _SMALL_CELL_PATTERNS times max_patterns activation patterns (CellSearch._is_leaf).
_SMALL_CELL_WIDTH = 1.0 / 64.0
_SMALL_CELL_PATTERNS = 16

# At most this many triangle QPs per cell processed: a triangle QP costs about 50 cells' time,
# so the QPs take at most about a third of a search (benchmarks/README.md, "Design measurements").
_TRIANGLE_SHARE = 0.01

# A batch of new cells of which fewer than this share is kept is compacted to the kept ones
# (CellSearch.bound_batch): a long search otherwise holds most of every batch it bounded.
_COMPACT_BELOW = 0.75

# A batch of new cells is bounded in parallel (CellOptions.executor) when every chunk would
# have at least this many cells: smaller chunks cost more in pickling than they save.
_PARALLEL_MIN = 32

# The adaptive triangle rule (CellSearch._watch_frontier) compares the open cells every
# _FRONTIER_WINDOW cells processed.
_FRONTIER_WINDOW = 2048


class CellSearch:
    """Branch and bound over control cells for one :class:`CellProblem`.

    Parameters
    ----------
    problem : CellProblem
    options : CellOptions
    scenarios : sequence of ndarray, shape ``(N, n_u)``
        Initial scenarios (more are added by the certifier).
    """

    def __init__(self, problem: CellProblem, options: CellOptions, scenarios: Sequence[FloatArray] = ()) -> None:
        self.p = problem
        self.o = options
        self.net = net_of(problem.dyn)
        N, nu = problem.lower.shape
        self.N, self.nu, self.d = N, nu, N * nu
        self.shifts: list[FloatArray] = [np.zeros((N, nu))]
        for w in scenarios:
            self._add_shift(np.asarray(w, dtype=np.float64).reshape(N, nu))
        self.qp = SmallQP(options.qp)
        self.cost = StepCost(problem)
        self.qps = CellQPs(problem, self.net, self.cost, self.qp)
        self.root_width = np.maximum((problem.upper - problem.lower).reshape(-1), 1e-300)
        # u_i drives the neurons of steps i..N-1 (N - i of them): the widest coordinate is
        # taken relative to the root box and weighted by sqrt(N - i) (see _bisect)
        self.split_weight = readonly(np.repeat(np.sqrt(np.arange(N, 0, -1, dtype=np.float64)), nu))
        # the nominal copy's rows and every scenario copy's, stacked (see _live_rows)
        self._rows = (RowStack(problem.nominal_rows), RowStack(problem.scenario_rows))
        self.upper = math.inf
        self.best: FloatArray | None = None
        self.best_error = 0.0
        self.nodes = self.leaves = self.certifications = self.cuts = 0
        self.max_leaf_unstable = 0
        self.unresolved = math.inf
        self.info: dict[str, Any] = {}
        self._certify: Certifier | None = None
        self._quick: Callable[[FloatArray], bool] | None = None
        # the triangle rule (see _watch_frontier)
        self._tri_on = not options.triangle_adaptive
        self._frontier: tuple[int, int] | None = None  # (cells processed, open cells) at the last look
        self._pool = None if options.executor is None else CellPool(self, options.executor, options.workers)

    # ------------------------------------------------------------------ scenarios
    def _add_shift(self, w: FloatArray) -> bool:
        for s in self.shifts[1:]:
            if np.allclose(s, w, rtol=0.0, atol=1e-12):
                return False
        self.shifts.append(readonly(np.array(w)))
        return True

    @property
    def scenarios(self) -> tuple[FloatArray, ...]:
        """The scenario shifts (without the nominal copy)."""
        return tuple(self.shifts[1:])

    # ------------------------------------------------------------------ incumbents
    def gap_tol(self) -> float:
        """The gap the search closes: ``max(gap_abs, gap_rel |upper|)``."""
        up = self.upper if math.isfinite(self.upper) else 0.0
        return max(self.o.gap_abs, self.o.gap_rel * abs(up))

    def offer(self, u: FloatArray, certify: Certifier | None = None, error: float = 0.0) -> str:
        """Offer a candidate; it becomes the incumbent if it is feasible, certified and better.

        Returns ``"accepted"``, ``"ignored"`` (not better, or infeasible), ``"cut"`` (the
        certifier rejected it and added scenarios) or ``"stuck"`` (rejected, but no new
        scenario came out of it).
        """
        v = np.clip(np.asarray(u, dtype=np.float64).reshape(-1), self.p.lower.reshape(-1), self.p.upper.reshape(-1))
        xs = self.p.rollout(v)
        return self._offer(v, xs, self.p.cost(v, xs), certify, error)

    def _offer(self, v: FloatArray, xs: FloatArray, value: float, certify: Certifier | None, error: float) -> str:
        """:meth:`offer` of controls ``v`` ``(d,)`` inside the box, with their rollout ``xs`` and cost ``value``."""
        if value >= self.upper:
            return "ignored"
        if self.p.violation(v, self.scenarios, xs) > self.p.feas_tol:
            return "ignored"
        if certify is not None:
            self.certifications += 1
            cert = certify(v.reshape(self.N, self.nu))
            if not cert.certified:
                added = [self._add_shift(np.asarray(w).reshape(self.N, self.nu)) for w in cert.scenarios]
                if any(added):
                    self.cuts += 1
                    return "cut"
                self.info["uncertified"] = self.info.get("uncertified", 0) + 1
                return "stuck"
        self.upper, self.best, self.best_error = value, v, error
        return "accepted"

    # ------------------------------------------------------------------ bounds
    def _bounds(self, lo: FloatArray, hi: FloatArray, shifts: Sequence[FloatArray]) -> list[list[CopyBounds]]:
        """Bounds of every cell (batch ``(B, N, n_u)``) for every copy in ``shifts``: ``[cell][copy]``."""
        B, S = lo.shape[0], len(shifts)
        # one CROWN call for every (cell, copy) pair: numpy's per-call overhead dominates small batches
        flat = cell_bounds(
            self.net,
            self.p.x,
            np.repeat(lo, S, axis=0),
            np.repeat(hi, S, axis=0),
            np.tile(np.stack(list(shifts)), (B, 1, 1)),
            backward=self.o.substitution == "backward",
        )
        return [flat[k * S : (k + 1) * S] for k in range(B)]

    def _linearized_lbs(
        self,
        lo: FloatArray,
        hi: FloatArray,
        noms: Sequence[CopyBounds],
        warm: tuple[FloatArray, FloatArray] | None,
        cut: float,
    ) -> Linearized:
        """:func:`~milpreach.control.highs.cell_bounds.linearized_lb` of cells ``(B, N, n_u)``.

        The first tangents and slopes are ``warm`` (the parents' last ones) when given,
        else the rollouts of the cells' centres and CROWN's slopes.
        """
        p = self.p
        slopes = None
        if warm is None:
            y0 = p.dyn.rollout(p.x, (lo + hi) / 2.0)
            rounds = self.o.linearized
        else:
            y0, slopes = warm
            rounds = max(1, self.o.linearized // 3)
        return linearized_lb(
            self.net,
            p.x,
            p.refs,
            self.cost.weights,
            self.cost.c0,
            self.cost.r_diag,
            lo,
            hi,
            nominal_pres(noms),
            y0,
            rounds,
            _TANGENT_DAMPING,
            cut,
            slopes,
        )

    def _infeasible(self, cell_lo: FloatArray, cell_hi: FloatArray, copies: Sequence[CopyBounds]) -> bool:
        """True when some row is violated on the whole cell (sound: boxes are outer bounds)."""
        return bool(self._infeasible_batch(cell_lo[None], cell_hi[None], [copies])[0])

    def _infeasible_batch(self, lo: FloatArray, hi: FloatArray, bounds: Sequence[Sequence[CopyBounds]]) -> Any:
        """Per cell of a batch ``(B, N, n_u)``, whether some row is violated on all of it: a bool array ``(B,)``."""
        B = lo.shape[0]
        out = self._controls_infeasible(lo, hi)
        tol = self.p.feas_tol
        for c in range(len(bounds[0]) if B else 0):
            stack = self._rows[0] if c == 0 else self._rows[1]
            if not len(stack):
                continue
            copies = [b[c] for b in bounds]
            low = stack.lower(gather(copies, "slo"), gather(copies, "shi"))  # (B, R)
            out |= np.any(low > stack.h + tol, axis=1)
        return out

    def _controls_infeasible(self, lo: FloatArray, hi: FloatArray) -> Any:
        """Per cell of a batch ``(B, N, n_u)``, whether some row of ``G u <= g`` is violated on all of it: ``(B,)``."""
        B = lo.shape[0]
        G, g = self.p.G, self.p.g
        if G is None or g is None or not G.shape[0]:
            return np.zeros(B, dtype=bool)
        lo2, hi2 = lo.reshape(B, -1), hi.reshape(B, -1)
        low = lo2 @ np.maximum(G, 0.0).T + hi2 @ np.minimum(G, 0.0).T
        return np.any(low > g + self.p.feas_tol, axis=1)

    def _live_rows(self, copies: Sequence[CopyBounds]) -> list[list[StateRows]]:
        """Per copy, the rows that some point of the cell may violate (the others hold on all of it).

        A row whose CROWN upper bound over the cell is at most ``h`` is implied there, so a
        leaf, a relaxation QP and the pattern count leave it out; a scenario copy with no
        such row is left out altogether (its neurons need no enumeration). The nominal copy
        always stays: the cost is on it. Sound: only implied constraints are dropped.
        """
        out: list[list[StateRows]] = []
        for c, cb in enumerate(copies):
            stack = self._rows[0] if c == 0 else self._rows[1]
            if not len(stack):
                out.append([])
                continue
            # one product over the copy's whole batch, kept with it: each of its cells asks
            key = "live_rows_nominal" if c == 0 else "live_rows_scenario"
            live = cb.batch.memo.get(key)
            if live is None:
                live = cb.batch.memo[key] = stack.upper(cb.batch.slo, cb.batch.shi) > stack.h
            keep = live[cb.k]
            out.append(stack.select(keep) if keep.any() else [])
        return out

    def _live_copies(self, cell: _Cell) -> tuple[list[int], list[list[StateRows]]]:
        """Indices of the copies that matter on ``cell`` (nominal first) and their live rows (cached on the cell)."""
        if cell.live is None or cell.live[0] != len(cell.copies):
            live = self._live_rows(cell.copies)
            keep = [c for c in range(len(cell.copies)) if c == 0 or live[c]]
            cell.live = (len(cell.copies), keep, [live[c] for c in keep])
        return cell.live[1], cell.live[2]

    def _qp_adds_nothing(self) -> bool:
        """True when the relaxation QP would only repeat the separable bound (no scenario, no ``G`` rows)."""
        G = self.p.G
        return len(self.shifts) == 1 and (G is None or G.shape[0] == 0)

    def _constraints_idle(self, cell: _Cell) -> bool:
        """True when only nominal rows can bind on ``cell``, the linearized bound on: no relaxation or triangle QP.

        With no live scenario copy and no ``G`` rows, the relaxation QP bounds the cost
        through CROWN's per-coordinate state bounds and the nominal rows. Without live
        nominal rows the linearized bound (optimized towards the triangle relaxation's
        minimum) already did as well when the cell was made; with them, when the rows
        bound coordinates (the separable bound applies), the separable bound holds the
        states in the rows' box, and the QP adds only the rows' coupling through the
        controls, which on the closed loops measured paid less than it cost (a raised
        bound pops the cell twice). Skipping it costs no soundness (a bound less)
        (benchmarks/README.md, "Design measurements"). The triangle QP is skipped on the
        same cells: there it bounds the same relaxation's minimum that the linearized
        bound went towards, at the cost of about 50 cells, and rarely prunes.
        """
        G = self.p.G
        if self.o.linearized is None or not self.cost.convex or (G is not None and G.shape[0]):
            return False
        keep, live = self._live_copies(cell)
        return len(keep) == 1 and (not live[0] or self.qps.coordinate_box is not None)

    def _relaxation_lb(self, cell: _Cell) -> float:
        """:meth:`CellQPs.crown_qp_lb` over the copies that matter on ``cell``."""
        keep, live = self._live_copies(cell)
        return self.qps.crown_qp_lb(cell.lo, cell.hi, [cell.copies[c] for c in keep], live)

    def _triangle_lb(self, cell: _Cell) -> float:
        """:meth:`CellQPs.triangle_qp_lb` over the copies that matter on ``cell``; its minimizer is offered."""
        keep, live = self._live_copies(cell)
        copies, shifts = [cell.copies[c] for c in keep], [self.shifts[c] for c in keep]
        lower, v = self.qps.triangle_qp_lb(cell.lo, cell.hi, copies, shifts, live)
        self.info["triangle_qps"] = self.info.get("triangle_qps", 0) + 1
        if v is not None and lower < self.upper - self.gap_tol():
            # the relaxation's minimizer is a candidate incumbent (primal heuristic); with a
            # bound above the incumbent no point of the cell can improve on it
            self._try_points(v[None])
        return lower

    # ------------------------------------------------------------------ leaves
    def _leaf(self, cell: _Cell) -> tuple[float, tuple[FloatArray, float, FloatArray] | None]:
        """Solve a leaf exactly (:meth:`CellQPs.leaf`, over the copies that matter on it).

        Returns the certified lower bound of the leaf and, unless no pattern has a
        solution, its best candidate ``(u, error, xs)``: the controls, the affine model's
        error against ``NNDM.rollout`` and that rollout.
        """
        keep, live = self._live_copies(cell)
        copies, shifts = [cell.copies[c] for c in keep], [self.shifts[c] for c in keep]
        leaf = self.qps.leaf(cell.lo, cell.hi, copies, shifts, live, self.upper - self.gap_tol(), cell.lb)
        self.info["leaf_patterns_skipped"] = self.info.get("leaf_patterns_skipped", 0) + leaf.skipped
        return leaf.lower, leaf.found

    # ------------------------------------------------------------------ the loop
    def run(self, certify: Certifier | None = None, quick: Callable[[FloatArray], bool] | None = None) -> CellResult:
        """Search until the gap closes (or a limit is hit).

        The search runs with BLAS limited to one thread
        (:func:`~milpreach.core.blas.blas_single_threaded`): its products are
        batches of matrices of a few dozen rows, where OpenBLAS's threads only cost, and
        on a loaded machine a lot. The numbers are the same; only the thread count changes.
        The first search of a process also tells glibc's malloc to keep freed memory
        (:func:`~milpreach.core.memory.keep_freed_memory`), so that its many numpy
        temporaries stop page-faulting.

        Parameters
        ----------
        certify : callable, optional
            ``u (N, n_u) -> Certification``, called on every candidate that would improve
            the incumbent; rejected candidates add their scenarios to the search.
        quick : callable, optional
            ``u -> bool``: a cheap sufficient robustness test for the cell centres (a
            centre that fails it is simply not offered).
        """
        keep_freed_memory()
        with blas_single_threaded():
            return self._run(certify, quick)

    def _run(self, certify: Certifier | None, quick: Callable[[FloatArray], bool] | None) -> CellResult:
        t0 = time.perf_counter()
        o = self.o
        self._certify, self._quick = certify, quick
        heap: list[tuple[float, int, _Cell]] = []
        counter = itertools.count()
        status, message = SolveStatus.OPTIMAL, "gap closed"
        deadline = math.inf if o.time_limit is None else t0 + o.time_limit
        timed_out = SolveStatus.TIME_LIMIT, "" if o.time_limit is None else f"time limit ({o.time_limit:g} s) reached"
        # the last split's duration: a split that would end past the deadline is not begun
        split_time = 0.0
        root_unstable = self._start(heap, counter, certify, quick)
        while heap:
            if heap[0][0] >= self.upper - self.gap_tol():
                break
            if time.perf_counter() > deadline:
                status, message = timed_out
                break
            if o.node_limit is not None and self.nodes >= o.node_limit:
                status, message = SolveStatus.NODE_LIMIT, f"node limit ({o.node_limit}) reached"
                break
            # a few of the best cells at once: their children are bounded in one batch, and a
            # large frontier takes larger batches (up to 4x) to spread numpy's per-call cost
            take = max(o.batch, min(4 * o.batch, len(heap) // 8))
            batch: list[_Cell] = []
            while heap and len(batch) < take and heap[0][0] < self.upper - self.gap_tol():
                batch.append(heapq.heappop(heap)[2])
            to_split: list[_Cell] = []
            for i, cell in enumerate(batch):
                if time.perf_counter() > deadline:
                    # the cells not processed stay open: their bounds are in the final gap
                    for rest in batch[i:]:
                        heapq.heappush(heap, (rest.lb, next(counter), rest))
                    break
                if cell.lb >= self.upper - self.gap_tol():
                    continue
                self.nodes += 1
                action = self._process(cell, certify)
                if action == "split":
                    to_split.append(cell)
                elif action == "push":
                    heapq.heappush(heap, (cell.lb, next(counter), cell))
            if to_split and time.perf_counter() + split_time > deadline:
                # splitting them would end past the limit: they stay open, bounds and all
                for cell in to_split:
                    heapq.heappush(heap, (cell.lb, next(counter), cell))
                status, message = timed_out
                break
            if to_split:
                t_split = time.perf_counter()
                self._split(to_split, heap, counter, certify, quick)
                split_time = time.perf_counter() - t_split
        open_lb = heap[0][0] if heap else math.inf
        # every cell dropped by its bound had it at least at the cut of its time, and the
        # cut only decreases with the incumbent: the proven bound is the final cut, not the
        # incumbent itself (cells within the gap tolerance of it were dropped unsolved)
        cut = self.upper - self.gap_tol()
        lower = min(open_lb, self.unresolved, cut)
        if status is SolveStatus.OPTIMAL:
            if self.best is None and not heap and self.unresolved == math.inf:
                status, message = SolveStatus.INFEASIBLE, "every cell is infeasible"
                lower = math.inf
            elif min(open_lb, self.unresolved) < cut:
                status = SolveStatus.GAP_LIMIT
                message = "some leaves could not be closed at the smallest cell width"
        u = None if self.best is None else self.best.reshape(self.N, self.nu)
        return CellResult(
            status=status,
            u=u,
            upper=self.upper,
            lower=lower,
            nodes=self.nodes,
            leaves=self.leaves,
            qps=self.qp.solves,
            qp_failures=self.qp.failures,
            scenarios=self.scenarios,
            certifications=self.certifications,
            root_unstable=root_unstable,
            max_leaf_unstable=self.max_leaf_unstable,
            state_error=self.best_error,
            time=time.perf_counter() - t0,
            message=message,
            iterations=1 + self.cuts,
            info={**self.info, "qp_retries": self.qp.retries},
        )

    def _start(
        self,
        heap: list[tuple[float, int, _Cell]],
        counter: Any,
        certify: Certifier | None,
        quick: Callable[[FloatArray], bool] | None,
    ) -> int:
        """Bound the root box and fill the heap; returns the root's unstable neurons over all copies.

        At ``N = 1`` the root is bounded in one batched CROWN call with the children its
        split would make (:meth:`_bisect`, as many as :meth:`_split` makes of a lone
        cell); at ``N > 1`` they are bounded after it. On the shipped models the root
        has far too many activation patterns for a leaf, and its
        separable bound, heuristic point and relaxation QP would only delay the split
        that follows (its children's bounds are at least as tight, and their heuristic
        points as good). The root is then split at once — counted as one processed cell
        — unless it is pruned (infeasible, or bounded above the incumbent by its state
        boxes) or is itself a leaf, which takes the ordinary path (the children's CROWN
        is then wasted: one batched call). A root that violates ``G u <= g`` everywhere
        is bounded alone (for its unstable count).
        """
        root_lo, root_hi = np.array(self.p.lower), np.array(self.p.upper)
        levels = self._levels(1, 0)
        kid_lo, kid_hi, _ = self._bisect(root_lo.reshape(1, -1), root_hi.reshape(1, -1), levels)
        kids = (kid_lo, kid_hi) if kid_lo.shape[0] else None
        if self._controls_infeasible(root_lo[None], root_hi[None])[0]:
            # nothing to search (the root's CROWN still counts its unstable neurons)
            kids = None
        # one CROWN call for the root and its children pays at N = 1 (short searches); at
        # N > 1 the root goes alone first, so that a root proven infeasible by its state
        # boxes (reach-linear's at N = 3) costs no children
        speculate = kids is not None and self.N == 1
        if kids is not None and speculate:
            lo_all = np.concatenate([root_lo.reshape(1, -1), kids[0]]).reshape(-1, self.N, self.nu)
            hi_all = np.concatenate([root_hi.reshape(1, -1), kids[1]]).reshape(-1, self.N, self.nu)
        else:
            lo_all, hi_all = root_lo[None], root_hi[None]
        bounds = self._bounds(lo_all, hi_all, self.shifts)
        root_unstable = sum(cb.unstable for cb in bounds[0])
        if quick is not None or certify is None:
            self._offer_centre(root_lo, root_hi, certify, quick)
        root = _Cell(root_lo, root_hi, -math.inf, bounds[0])
        if kids is None or self._n_patterns(root) <= self.o.max_patterns:
            for _, cell in self._new_cells(root_lo[None], root_hi[None], np.array([-math.inf]), bounds[:1]):
                heapq.heappush(heap, (cell.lb, next(counter), cell))
            return root_unstable
        lb = float(self.qps.box_lbs(root_lo[None], root_hi[None], [bounds[0][0]])[0])
        if lb >= self.upper - self.gap_tol() or self._infeasible(root_lo, root_hi, bounds[0]):
            return root_unstable
        self.nodes += 1
        kid_lo, kid_hi = kids[0].reshape(-1, self.N, self.nu), kids[1].reshape(-1, self.N, self.nu)
        kid_bounds = bounds[1:] if speculate else self._bounds(kid_lo, kid_hi, self.shifts)
        for k, child in self._new_cells(kid_lo, kid_hi, np.full(kid_lo.shape[0], lb), kid_bounds):
            child.splits = levels
            heapq.heappush(heap, (child.lb, next(counter), child))
            self._offer_centre(kid_lo[k], kid_hi[k], certify, quick)
        return root_unstable

    def _is_leaf(self, cell: _Cell) -> bool:
        """A cell is a leaf with at most ``max_patterns`` patterns, or ``_SMALL_CELL_PATTERNS`` times that once small.

        Small means narrower than ``_SMALL_CELL_WIDTH`` of the root box in every
        coordinate. Where several kinks meet at the optimum (a constrained optimum at a
        vertex of the network's linear regions) the cells around it keep the same few
        unstable neurons however often they are split; their bounds close only
        when the pattern QPs solve them.
        """
        n = self._n_patterns(cell)
        if n <= self.o.max_patterns:
            return True
        if n > _SMALL_CELL_PATTERNS * self.o.max_patterns:
            return False
        return float(((cell.hi - cell.lo).reshape(-1) / self.root_width).max()) <= _SMALL_CELL_WIDTH

    def _n_patterns(self, cell: _Cell) -> int:
        """Activation patterns of the unstable neurons of the copies that matter on ``cell`` (capped at ``2^62``)."""
        n_pat = 1
        keep, _ = self._live_copies(cell)
        for c in keep:
            n_pat <<= min(cell.copies[c].unstable, 62)
        return n_pat

    def _process(self, cell: _Cell, certify: Certifier | None) -> str:
        """Bound or solve one cell: ``"drop"`` (pruned or closed), ``"push"`` (back to the heap), ``"split"``."""
        o = self.o
        if len(cell.copies) < len(self.shifts):
            # scenarios were added since the cell was bounded
            new = self._bounds(cell.lo[None], cell.hi[None], self.shifts[len(cell.copies) :])[0]
            cell.copies = cell.copies + new
            if self._infeasible(cell.lo, cell.hi, cell.copies):
                return "drop"
        if not self._is_leaf(cell):
            n = len(cell.copies)
            raised = False
            if cell.relaxed < n and not self._constraints_idle(cell):
                cell.relaxed = n
                bound = self._relaxation_lb(cell)
                if bound == math.inf:
                    return "drop"
                raised = bound > cell.lb
                cell.lb = max(cell.lb, bound)
            after = o.triangle_after
            # the triangle QP only where CROWN's QP left the cell open (it costs 5-20 of
            # them) and some constraint can bind (elsewhere the linearized bound already
            # went towards the same relaxation's minimum), and at most one for every
            # _TRIANGLE_SHARE^-1 cells processed: where splitting closes the cells faster,
            # the QPs cannot take over the search
            if (
                self._tri_on
                and cell.triangle < n
                and after is not None
                and self.nodes > after
                and self.info.get("triangle_qps", 0) < _TRIANGLE_SHARE * self.nodes
                and cell.lb < self.upper - self.gap_tol()
                and not self._constraints_idle(cell)
            ):
                cell.triangle = n
                bound = self._triangle_lb(cell)
                if bound == math.inf:
                    return "drop"
                if bound > cell.lb:
                    cell.lb, raised = bound, True
            return "push" if raised else "split"
        self.leaves += 1
        keep, _ = self._live_copies(cell)
        self.max_leaf_unstable = max(self.max_leaf_unstable, sum(cell.copies[c].unstable for c in keep))
        lower, found = self._leaf(cell)
        if lower == math.inf:
            return "drop"
        cell.lb = max(cell.lb, lower)
        gap = self.gap_tol()
        # the leaf's point is inside the cell, hence the box: offer() would clip nothing
        if found is not None:
            u, err, xs = found
            cost = self.p.cost(u, xs)
            if cost < self.upper - gap and self._offer(u, xs, cost, certify, err) == "cut":
                # new scenarios: the leaf is solved again with them
                return "push"
        if cell.lb >= self.upper - self.gap_tol():
            return "drop"
        # the leaf's best point was not usable (infeasible by rounding at a kink, or not
        # certified without a new scenario): split it, or give up on it when too narrow
        return "split"

    def _watch_frontier(self, heap: list[tuple[float, int, _Cell]]) -> None:
        """The adaptive triangle rule: switch the triangle QP on once the open cells stop decreasing.

        From ``triangle_after`` cells on, every ``_FRONTIER_WINDOW`` cells, the queued
        cells whose bound is below the incumbent are counted. When they are at least as
        many as at the last count, splitting under CROWN's bounds opens cells as fast as
        it closes them, and the triangle QP bounds every large cell that CROWN's QP leaves
        open for the rest of the search. A search that converges under CROWN's bounds
        (its queue shrinking from its peak on) never pays for triangle QPs (each costs
        several cells' time), which save their cost only where CROWN's bounds stay loose.
        Decided on counts alone, so a search is reproducible.
        """
        after = self.o.triangle_after
        if self._tri_on or after is None or self.nodes < after:
            return
        if self._frontier is not None and self.nodes < self._frontier[0] + _FRONTIER_WINDOW:
            return
        cut = self.upper - self.gap_tol()
        n_open = sum(1 for item in heap if item[0] < cut)
        if self._frontier is not None and n_open >= self._frontier[1]:
            self._tri_on = True
            self.info["triangle_on_at"] = self.nodes
        self._frontier = (self.nodes, n_open)

    def _offer_centre(
        self, lo: FloatArray, hi: FloatArray, certify: Certifier | None, quick: Callable[[FloatArray], bool] | None
    ) -> None:
        # Centres only matter until a first incumbent exists: with one, best-first search
        # processes the same cells whatever its value, and leaves supply better points.
        if math.isfinite(self.upper):
            return
        u = (lo + hi) / 2.0
        if certify is None or (quick is not None and self.p.cost(u) < self.upper and quick(u)):
            self.offer(u)

    def _split(
        self,
        cells: list[_Cell],
        heap: list[tuple[float, int, _Cell]],
        counter: Any,
        certify: Certifier | None,
        quick: Callable[[FloatArray], bool] | None,
    ) -> None:
        """Bisect each cell along its widest weighted coordinate (:meth:`_bisect`), or more than once.

        While the frontier is small, each cell is bisected ``k <= 5`` times in one go
        (``2^k`` children, each level along the then widest coordinate) so that about
        ``4 * batch`` children are bounded in one batched CROWN call: a best-first dive
        from the root to a leaf then takes a few rounds instead of one per level (each
        round's numpy calls cost about the same for 2 cells as for 32). Children of
        splits that best-first search would not have made are bounded too, and pruned
        by their own bounds (a bound of a sub-cell is at least the parent's).

        Cells narrower than ``min_width`` everywhere are not split: their bound stays in
        the final gap.
        """
        levels = self._levels(len(cells), len(heap))
        kid_lo, kid_hi, of = self._bisect(
            np.stack([c.lo.reshape(-1) for c in cells]), np.stack([c.hi.reshape(-1) for c in cells]), levels
        )
        split = np.zeros(len(cells), dtype=bool)
        split[of] = True
        for k in np.flatnonzero(~split).tolist():
            self.unresolved = min(self.unresolved, cells[k].lb)
        if not of.size:
            return
        parents = [cells[k] for k in of.tolist()]
        self._watch_frontier(heap)
        lo_all = kid_lo.reshape(-1, self.N, self.nu)
        hi_all = kid_hi.reshape(-1, self.N, self.nu)
        lbs = np.array([c.lb for c in parents])
        if any(c.lin is not None for c in parents):
            # the parents' linearized bounds hold on their children: minimized over each
            # child's box they prune children before any CROWN pass
            coef = np.stack([np.zeros(self.d) if c.lin is None else c.lin[0] for c in parents])
            base = np.array([-np.inf if c.lin is None else c.lin[1] for c in parents])
            lbs = np.maximum(
                lbs, separable_min(coef, base, np.broadcast_to(self.cost.r_diag, coef.shape), kid_lo, kid_hi)
            )
            live = np.flatnonzero(lbs < self.upper - self.gap_tol())
            self.info["inherited_prunes"] = self.info.get("inherited_prunes", 0) + lbs.size - live.size
            if live.size < lbs.size:
                parents = [parents[k] for k in live.tolist()]
                lo_all, hi_all, lbs = lo_all[live], hi_all[live], lbs[live]
            if not parents:
                return
        warm = None
        if all(c.tangent is not None and c.slopes is not None for c in parents):
            warm = (np.stack([c.tangent for c in parents]), np.stack([c.slopes for c in parents]))
        for k, child in self._new_cells(lo_all, hi_all, lbs, warm=warm):
            child.splits = parents[k].splits + levels
            heapq.heappush(heap, (child.lb, next(counter), child))
            self._offer_centre(lo_all[k], hi_all[k], certify, quick)

    def _levels(self, n_cells: int, n_queued: int) -> int:
        """How many times :meth:`_split` bisects each of ``n_cells`` cells with ``n_queued`` cells in the heap."""
        target = _SPLIT_TARGET * self.o.batch
        if n_queued + 2 * n_cells < target:
            return max(1, min(_MAX_LEVELS, int(math.log2(target / n_cells))))
        return 1

    def _bisect(self, lo: FloatArray, hi: FloatArray, levels: int) -> tuple[FloatArray, FloatArray, FloatArray]:
        """The children of cells ``(P, d)``, each bisected ``k <= levels`` times along its widest coordinates.

        Returns the children's ``lo, hi`` ``(M, d)`` and the row of ``lo`` each came from
        ``(M,)``, a cell's ``2^k`` children together and in the order of its bisections.
        A coordinate's width is taken relative to the root box and weighted by
        ``split_weight``: ``sqrt(N - i)`` for the controls of step ``i``, which drive the
        neurons of ``N - i`` steps, so that the first steps' controls are split first
        among equally wide ones and finer overall (at ``N = 5``, a first-step coordinate
        of a quarter of the root's width is split before a last-step one of half).
        Other rules measured worse (benchmarks/README.md, "Design measurements").
        Only widths above ``min_width`` compete; a cell narrower than ``min_width``
        everywhere has no children (it is not split), one that becomes so stops there.
        """
        mw = self.o.min_width
        parent = np.flatnonzero(((hi - lo) / self.root_width).max(axis=1) > mw)
        lo, hi = lo[parent], hi[parent]
        n, d = lo.shape
        per_cell = 1  # rows per cell while every cell has split at every level (else 0)
        for _ in range(levels):
            # all children of a cell have the same widths: they split (or stop) together
            width = (hi - lo) / self.root_width
            split = width.max(axis=1) > mw
            rows = np.flatnonzero(split)
            if rows.size == 0:
                break
            j = np.argmax(np.where(width[rows] > mw, width[rows] * self.split_weight, -1.0), axis=1)
            at = np.arange(rows.size)
            mid = (lo[rows, j] + hi[rows, j]) / 2.0
            lo1, hi1, lo2, hi2 = lo[rows], hi[rows], lo[rows], hi[rows]  # (copies)
            hi1[at, j] = mid
            lo2[at, j] = mid
            # a cell's lower halves, then its upper halves, as one cell bisected alone
            if per_cell and rows.size == lo.shape[0]:
                # every cell has per_cell rows in a block: interleave the halves' blocks
                lo = np.concatenate([lo1.reshape(n, per_cell, d), lo2.reshape(n, per_cell, d)], axis=1)
                hi = np.concatenate([hi1.reshape(n, per_cell, d), hi2.reshape(n, per_cell, d)], axis=1)
                per_cell *= 2
                lo, hi = lo.reshape(-1, d), hi.reshape(-1, d)
                continue
            if per_cell:
                parent, per_cell = np.repeat(parent, per_cell), 0
            keep = ~split
            lo = np.concatenate([lo[keep], lo1, lo2])
            hi = np.concatenate([hi[keep], hi1, hi2])
            parent = np.concatenate([parent[keep], parent[rows], parent[rows]])
            order = np.argsort(parent, kind="stable")
            lo, hi, parent = lo[order], hi[order], parent[order]
        if per_cell:
            parent = np.repeat(parent, per_cell)
        return lo, hi, parent

    def _new_cells(
        self,
        lo_all: FloatArray,
        hi_all: FloatArray,
        lbs: FloatArray,
        bounds: list[list[CopyBounds]] | None = None,
        warm: tuple[FloatArray, FloatArray] | None = None,
    ) -> list[tuple[int, _Cell]]:
        """Bound a batch of cells ``(B, N, n_u)`` whose bounds are at least ``lbs`` ``(B,)``: the unpruned ones.

        :meth:`bound_batch` bounds them (spread over ``options.executor`` when one is
        given and the batch is large); the relaxations' minimizers it found are then
        offered as incumbents (:meth:`_try_points`) and the surviving cells made.
        ``bounds`` are the cells' CROWN bounds when already computed (:meth:`_bounds`);
        ``warm`` the parents' last tangents and slopes of the linearized bound.
        """
        cut = self.upper - self.gap_tol()
        if bounds is None and self._pool is not None and lo_all.shape[0] >= 2 * _PARALLEL_MIN:
            parts = self._pool.bound(lo_all, hi_all, lbs, warm, cut)
        else:
            parts = [(0, self.bound_batch(lo_all, hi_all, lbs, cut, bounds, warm))]
        # the linearized bounds' points first, then the separable ones (as one batch would)
        for _, part in parts:
            if part.lin_points is not None:
                self._try_points(part.lin_points)
        out = []
        for start, part in parts:
            for j, k in enumerate(part.kept):
                child = _Cell(lo_all[start + k], hi_all[start + k], float(part.lb[j]), part.bounds[j])
                if part.tangents is not None and part.linearized[j]:
                    child.tangent, child.slopes = part.tangents[j], part.slopes[j]
                    child.lin = (part.lin_coef[j], float(part.lin_base[j]))
                if part.inside is not None and part.inside[j] and self._qp_adds_nothing():
                    child.relaxed = len(part.bounds[j])
                out.append((start + k, child))
        for _, part in parts:
            if part.sep_points is not None and len(part.kept):
                self._try_points(part.sep_points)
        return out

    def bound_batch(
        self,
        lo_all: FloatArray,
        hi_all: FloatArray,
        lbs: FloatArray,
        cut: float,
        bounds: list[list[CopyBounds]] | None = None,
        warm: tuple[FloatArray, FloatArray] | None = None,
    ) -> BoundedCells:
        """Bound a batch of cells ``(B, N, n_u)`` whose bounds are at least ``lbs``; keep those below ``cut``.

        Each cell's bound is the best of ``lbs``, the state-box bound (:meth:`CellQPs.box_lbs`),
        with coordinate rows the separable one (:meth:`CellQPs.separable_lb`), and on
        the cells that are not leaves the linearized one (:meth:`_linearized_lbs`);
        cells proven infeasible or whose bound reaches ``cut`` are left out. Reads the
        problem and the scenarios only (not the incumbent): a worker holding a copy of
        the search computes the same (:class:`CellPool`).
        """
        if bounds is None:
            bounds = self._bounds(lo_all, hi_all, self.shifts)
        lb_all = np.maximum(lbs, self.qps.box_lbs(lo_all, hi_all, [b[0] for b in bounds]))
        alive = np.flatnonzero((lb_all < cut) & ~self._infeasible_batch(lo_all, hi_all, bounds)).tolist()
        sep, inside, sep_points = None, None, None
        if self.qps.coordinate_box is not None and alive:
            sep, inside, sep_points = self.qps.separable_lb(lo_all, hi_all, [b[0] for b in bounds], cut)
            lb_all = np.maximum(lb_all, sep)
        # leaves are solved exactly anyway (their QPs give the argmin, not only the bound)
        leaf_unstable = int(math.log2(self.o.max_patterns))
        open_ = [k for k in alive if lb_all[k] < cut and sum(cb.unstable for cb in bounds[k]) > leaf_unstable]
        lin = None
        # the linearized bound needs convex stage costs (a tangent below the cost)
        if open_ and self.o.linearized is not None and self.cost.convex:
            first = None if warm is None else (warm[0][open_], warm[1][open_])
            noms = [bounds[k][0] for k in open_]
            lin = self._linearized_lbs(lo_all[open_], hi_all[open_], noms, first, cut)
            lb_all[open_] = np.maximum(lb_all[open_], lin.lb)
        kept = [k for k in alive if lb_all[k] < cut]
        # each kept cell's last tangents and slopes (for its children's first round)
        row_of = {k: j for j, k in enumerate(open_)}
        linearized = np.array([k in row_of for k in kept], dtype=bool)
        rows = [row_of.get(k, 0) for k in kept]
        kept_bounds = [bounds[k] for k in kept]
        if len(kept) < _COMPACT_BELOW * len(bounds):
            # the kept cells' arrays on batches of their own: the pruned cells' rows are
            # freed now, not when the last kept cell of the batch is gone
            kept_bounds = _compact(kept_bounds)
        return BoundedCells(
            kept=kept,
            lb=lb_all[kept],
            bounds=kept_bounds,
            inside=None if inside is None else inside[kept],
            linearized=linearized,
            tangents=None if lin is None else lin.tangents[rows],
            slopes=None if lin is None else lin.slopes[rows],
            lin_points=None if lin is None else lin.u,
            sep_points=None if sep_points is None else sep_points[kept],
            lin_coef=None if lin is None else lin.coef[rows],
            lin_base=None if lin is None else lin.base[rows],
        )

    def _try_points(self, us: FloatArray) -> None:
        """Primal heuristic: offer the cheapest of candidate controls ``(B, d)`` that beats the incumbent.

        The candidates are the minimizers of the cells' relaxations: where a relaxation
        is tight they are near-optimal points of their cells, and a good incumbent early
        prunes most cells (on a deep random network the first incumbents, the centre of the
        box or IPOPT's local answer, were 1.5% above optima that the leaves reach only
        after 10^5 cells). Their true costs are one batched rollout; the best is offered
        when it is cheaper than the incumbent, and, with a certifier, only when the
        sufficient robustness test ``quick`` passes: the heuristic never calls the
        adversary (an uncertified point is simply not used).
        """
        p = self.p
        U = us.reshape(-1, self.N, self.nu)
        cost, xs = p.batch_cost(us)
        k = int(np.argmin(cost))
        if cost[k] >= self.upper - self.gap_tol():
            return
        certify, quick = self._certify, self._quick
        if certify is None or (quick is not None and quick(U[k])):
            # the points are inside their cells, hence the box (offer would clip nothing),
            # and xs[k] is their NNDM rollout already
            v = U[k].reshape(-1).copy()
            self._offer(v, xs[k], p.cost(v, xs[k]), None, 0.0)


# ====================================================================== parallel bounds
class CellPool:
    """Bounds the chunks of a batch of new cells on an executor's workers, and one chunk here.

    Each task carries the search's problem, options and scenarios, pickled once per
    scenario set (:meth:`_blob`), with a token that names them: a worker rebuilds the
    search from the first task of a token it has not seen (:func:`_bound_remote`) and
    reuses it for the next ones. The chunks' results are returned in order, so that the
    search merges them as it would one batch. A chunk whose future raises (a broken pool,
    a pickling error) is bounded here instead and counted in ``info["parallel_failures"]``.
    """

    def __init__(self, search: CellSearch, executor: Executor, workers: int) -> None:
        self.search, self.executor, self.workers = search, executor, workers
        self._id = uuid.uuid4().hex
        self._blobs: tuple[int, str, bytes] | None = None

    def _blob(self) -> tuple[str, bytes]:
        s = self.search
        n = len(s.shifts)
        if self._blobs is None or self._blobs[0] != n:
            options = dataclasses.replace(s.o, executor=None, workers=1)
            blob = pickle.dumps((s.p, options, s.scenarios), protocol=pickle.HIGHEST_PROTOCOL)
            self._blobs = (n, f"{self._id}:{n}", blob)
        return self._blobs[1], self._blobs[2]

    def bound(
        self,
        lo: FloatArray,
        hi: FloatArray,
        lbs: FloatArray,
        warm: tuple[FloatArray, FloatArray] | None,
        cut: float,
    ) -> list[tuple[int, BoundedCells]]:
        """:meth:`CellSearch.bound_batch` of ``lo, hi`` ``(B, N, n_u)`` in chunks: ``[(first row, result)]``."""
        B = lo.shape[0]
        n = max(1, min(self.workers + 1, B // _PARALLEL_MIN))
        edges = np.linspace(0, B, n + 1).round().astype(int).tolist()
        chunks = list(itertools.pairwise(edges))
        token, blob = self._blob()
        info = self.search.info
        info["parallel_batches"] = info.get("parallel_batches", 0) + 1

        def part(a: int, b: int) -> tuple[Any, ...]:
            w = None if warm is None else (warm[0][a:b], warm[1][a:b])
            return lo[a:b], hi[a:b], lbs[a:b], w

        def here(a: int, b: int) -> BoundedCells:
            la, ha, lba, wa = part(a, b)
            return self.search.bound_batch(la, ha, lba, cut, None, wa)

        futures: list[Future[BoundedCells] | None] = []
        for a, b in chunks[1:]:
            try:
                futures.append(self.executor.submit(_bound_remote, token, blob, *part(a, b), cut))
            except Exception:  # a pool that cannot take tasks: the chunk is bounded here
                futures.append(None)
        out = [(chunks[0][0], here(*chunks[0]))]
        for (a, b), fut in zip(chunks[1:], futures, strict=True):
            res = None
            if fut is not None:
                try:
                    res = fut.result()
                except Exception:  # any failure of the pool: the chunk is bounded here
                    res = None
            if res is None:
                info["parallel_failures"] = info.get("parallel_failures", 0) + 1
                res = here(a, b)
            out.append((a, res))
        return out


# The searches a worker rebuilt, by token (a few: a pool may serve several controllers),
# behind a lock for the threads of a thread pool.
_REMOTE: dict[str, CellSearch] = {}
_REMOTE_KEEP = 4
_REMOTE_LOCK = threading.Lock()


def _bound_remote(
    token: str,
    blob: bytes,
    lo: FloatArray,
    hi: FloatArray,
    lbs: FloatArray,
    warm: tuple[FloatArray, FloatArray] | None,
    cut: float,
) -> BoundedCells:
    """A worker's :meth:`CellSearch.bound_batch` for :class:`CellPool`: the search rebuilt once per token."""
    with _REMOTE_LOCK:
        search = _REMOTE.get(token)
        if search is None:
            problem, options, scenarios = pickle.loads(blob)
            search = CellSearch(problem, options, scenarios)
            while len(_REMOTE) >= _REMOTE_KEEP:
                _REMOTE.pop(next(iter(_REMOTE)))
            _REMOTE[token] = search
    keep_freed_memory()
    with blas_single_threaded():
        res = search.bound_batch(lo, hi, lbs, cut, None, warm)
    return dataclasses.replace(res, bounds=_compact(res.bounds))


def _compact(bounds: list[list[CopyBounds]]) -> list[list[CopyBounds]]:
    """The same copies on batches of their own cells only (what a worker sends back, what a pruned batch keeps)."""
    if not bounds:
        return bounds
    by_batch: dict[int, tuple[BoundsBatch, list[int]]] = {}
    for copies in bounds:
        for cb in copies:
            by_batch.setdefault(id(cb.batch), (cb.batch, []))[1].append(cb.k)
    # the batches with rows to drop, taken down to the kept ones (a batch kept whole stays)
    new: dict[int, tuple[BoundsBatch, dict[int, int]]] = {}
    for key, (batch, ks) in by_batch.items():
        rows = sorted(set(ks))
        if len(rows) < batch.slo.shape[0]:
            new[key] = (batch.take(rows), {k: j for j, k in enumerate(rows)})

    def moved(cb: CopyBounds) -> CopyBounds:
        if id(cb.batch) not in new:
            return cb
        batch, index = new[id(cb.batch)]
        return CopyBounds(batch, index[cb.k], cb.unstable)

    return [[moved(cb) for cb in copies] for copies in bounds]
