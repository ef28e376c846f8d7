r"""The step problem as ONE big-M MILP on HiGHS, with outer approximation and scenarios in one loop.

The alternative to the cell search (``method="milp"``), and the formulation the cell
search enumerates. The master problem holds, in one HiGHS model built once per step:

- the nominal trajectory, big-M encoded over the control box (:func:`~milpreach.encoders.encode`);
- one copy per scenario :math:`w^s`, encoded over the shifted box, linked by
  :math:`v^s_i = \hat u_i + w^s_i`, with the state rows on its states;
- an epigraph variable :math:`t_j \ge (L_j z - c_j)^2` per factor row of the quadratic cost
  (:math:`Q = L^\top L` per stage), bounded below by tangent cuts — HiGHS never sees a
  Hessian with integer columns.

Each iteration solves the master once (its dual bound is the lower bound: fewer scenarios
and fewer tangents only relax it), then (Duran and Grossmann) solves the QP of the linear
region at the master's solution exactly, offers both points to the certifier (the adversary
for ``exact``), adds tangents where an epigraph is short and scenario copies for the
perturbations the adversary found, and stops when the best certified cost is within the gap
tolerance of the master's bound. Rows and columns are added to the live model; nothing is
rebuilt.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import highspy
import numpy as np
import scipy.sparse as sp

from milpreach.control.highs.cell_bounds import Net
from milpreach.control.highs.cell_problem import CellProblem
from milpreach.control.highs.patterns import region_at
from milpreach.control.highs.search_types import CellOptions, CellResult, Certification
from milpreach.core import tolerances as tol
from milpreach.core.sets import Box
from milpreach.core.validation import FloatArray
from milpreach.encoders.encoding import Encoding, encode
from milpreach.milp.status import SolveStatus
from milpreach.solvers.highs import EXACT_MILP_OPTIONS, HighsSolver
from milpreach.solvers.qp import SmallQP

__all__ = ["MilpSearch"]

_INF = highspy.kHighsInf

#: HiGHS options of the master (its solutions are re-simulated).
MASTER_OPTIONS: Mapping[str, Any] = EXACT_MILP_OPTIONS

Certifier = Callable[[FloatArray], Certification]


def _factor(M: FloatArray) -> FloatArray:
    """Rows ``L`` with ``L' L = M`` for a PSD block (zero eigenvalues dropped)."""
    lam, V = np.linalg.eigh((M + M.T) / 2.0)
    keep = lam > tol.ROUNDING * max(1.0, float(np.abs(lam).max()))
    return np.sqrt(lam[keep])[:, None] * V[:, keep].T


class MilpSearch:
    """The one-loop MILP master (module docstring) for one :class:`CellProblem`.

    Same interface as :class:`~milpreach.control.highs.cells.CellSearch`: ``offer``,
    ``run(certify, quick)`` -> :class:`CellResult`, ``gap_tol``, ``scenarios``.
    """

    def __init__(self, problem: CellProblem, options: CellOptions, scenarios: Sequence[FloatArray] = ()) -> None:
        self.p = problem
        self.o = options
        self.net = Net(problem.dyn)
        N, nu = problem.lower.shape
        self.N, self.nu, self.d = N, nu, N * nu
        self.qp = SmallQP(options.qp)
        self.upper = math.inf
        self.best: FloatArray | None = None
        self.best_error = 0.0
        self.certifications = 0
        self.cuts = 0
        self.shifts: list[FloatArray] = [np.zeros((N, nu))]
        self._pending = [np.asarray(w, dtype=np.float64).reshape(N, nu) for w in scenarios]
        self.info: dict[str, Any] = {}
        self._build()

    # ------------------------------------------------------------------ the master model
    def _build(self) -> None:
        p, N = self.p, self.N
        boxes = [Box._trusted(p.lower[i], p.upper[i]) for i in range(N)]
        self.nominal = encode(p.dyn, N, p.x, boxes, bounds="crown")
        self.solver = HighsSolver(self.nominal.model, MASTER_OPTIONS)
        self.u_cols = np.concatenate([self.nominal.map.columns("u", i) for i in range(N)])
        self.copies: list[tuple[Encoding, int]] = [(self.nominal, 0)]
        self.n_binaries = self.nominal.n_binaries
        self._state_rows(self.nominal, 0, p.nominal_rows)
        if p.G is not None and p.g is not None and p.G.shape[0]:
            A = sp.lil_array((p.G.shape[0], self.solver.n_cols))
            A[:, self.u_cols] = p.G
            self.solver.add_rows(A.tocsr(), np.full(p.G.shape[0], -_INF), p.g)
        # the epigraph of every stage cost: t >= (L z - L r)^2 for each factor row
        self.epi: list[tuple[FloatArray, FloatArray, float]] = []  # (row over columns, t column, offset)
        cols = self.solver.n_cols
        terms: list[tuple[FloatArray, Any, FloatArray]] = []  # (L, z columns, reference)
        for i, W in enumerate(p.stage_weights(), start=1):
            terms.append((_factor(W), self.nominal.state_columns(i), p.refs[i]))
        LR = _factor(p.R)
        for i in range(N):
            terms.append((LR, self.nominal.map.columns("u", i), np.zeros(self.nu)))
        rows = [(L[r], zc, float(L[r] @ ref)) for L, zc, ref in terms for r in range(L.shape[0])]
        t_cols = self.solver.add_cols(np.zeros(len(rows)), np.full(len(rows), _INF), cost=1.0)
        self.t_cols = t_cols
        for (coef, zc, off), tc in zip(rows, t_cols, strict=True):
            vec = np.zeros(cols)
            vec[zc] = coef
            self.epi.append((vec, np.array([tc]), off))
        e0 = p.x - p.refs[0]
        self.offset = float(e0 @ p.Q @ e0)
        self.solver.set_objective(self._objective(), self.offset)
        # initial tangents at the ends and middle of each argument's range over the column bounds
        lo, hi = self.solver.col_lower, self.solver.col_upper
        for pts in ("lo", "hi", "mid"):
            s = []
            for vec, _, off in self.epi:
                a_lo = float(np.maximum(vec, 0) @ lo[: vec.size] + np.minimum(vec, 0) @ hi[: vec.size]) - off
                a_hi = float(np.maximum(vec, 0) @ hi[: vec.size] + np.minimum(vec, 0) @ lo[: vec.size]) - off
                s.append({"lo": a_lo, "hi": a_hi, "mid": (a_lo + a_hi) / 2.0}[pts])
            self._tangents(np.arange(len(self.epi)), np.array(s))
        for w in self._pending:
            self._add_copy(w)
        self._pending = []

    def _objective(self) -> FloatArray:
        c = np.zeros(self.solver.n_cols)
        c[self.t_cols] = 1.0
        return c

    def _state_rows(self, enc: Encoding, base: int, rows: Sequence[Any]) -> None:
        for r in rows:
            A = sp.lil_array((r.H.shape[0], self.solver.n_cols))
            A[:, base + enc.state_columns(r.step)] = r.H
            self.solver.add_rows(A.tocsr(), np.full(r.H.shape[0], -_INF), r.h)

    def _tangents(self, which: Any, points: FloatArray) -> int:
        r"""Tangents :math:`t_j \ge 2 s (a_j - c_j) - s^2` of :math:`t_j \ge (a_j - c_j)^2` at :math:`a_j - c_j = s`."""
        n = self.solver.n_cols
        A = sp.lil_array((len(which), n))
        lo = np.empty(len(which))
        for k, (j, s) in enumerate(zip(which, points, strict=True)):
            vec, tc, off = self.epi[int(j)]
            A[k, : vec.size] = -2.0 * s * vec
            A[k, int(tc[0])] = 1.0
            lo[k] = -2.0 * s * off - s * s
        self.solver.add_rows(A.tocsr(), lo, np.full(len(which), _INF))
        return len(which)

    def _add_copy(self, w: FloatArray) -> bool:
        for s in self.shifts[1:]:
            if np.allclose(s, w, rtol=0.0, atol=tol.ROUNDING):
                return False
        p, N = self.p, self.N
        boxes = [Box._trusted(p.lower[i] + w[i], p.upper[i] + w[i]) for i in range(N)]
        enc = encode(p.dyn, N, p.x, boxes, bounds="crown")
        m = enc.model
        base = self.solver.n_cols
        new = self.solver.add_cols(np.asarray(m.col_lower), np.asarray(m.col_upper))
        ints = np.flatnonzero(m.integrality)
        if ints.size:
            self.solver.set_integrality(new[ints], True)
        A = sp.hstack([sp.csr_array((m.n_rows, base)), m.A], format="csr")
        self.solver.add_rows(A, np.asarray(m.row_lower), np.asarray(m.row_upper))
        # the copy's controls are the nominal ones shifted: v_i - u_i = w_i
        v_cols = base + np.concatenate([enc.map.columns("u", i) for i in range(N)])
        link = sp.lil_array((v_cols.size, self.solver.n_cols))
        for k, (vc, uc) in enumerate(zip(v_cols, self.u_cols, strict=True)):
            link[k, vc] = 1.0
            link[k, uc] = -1.0
        wv = w.reshape(-1)
        self.solver.add_rows(link.tocsr(), wv, wv)
        self._state_rows(enc, base, p.scenario_rows)
        self.copies.append((enc, base))
        self.shifts.append(np.array(w))
        self.n_binaries += enc.n_binaries
        self.solver.set_objective(self._objective(), self.offset)
        return True

    # ------------------------------------------------------------------ interface
    @property
    def scenarios(self) -> tuple[FloatArray, ...]:
        """The scenario shifts (without the nominal copy)."""
        return tuple(self.shifts[1:])

    def gap_tol(self) -> float:
        """``max(gap_abs, gap_rel |upper|)``."""
        up = self.upper if math.isfinite(self.upper) else 0.0
        return max(self.o.gap_abs, self.o.gap_rel * abs(up))

    def offer(self, u: FloatArray, certify: Certifier | None = None, error: float = 0.0) -> str:
        """As :meth:`CellSearch.offer`: ``"accepted"``, ``"ignored"``, ``"cut"`` or ``"stuck"``."""
        v = np.clip(np.asarray(u, dtype=np.float64).reshape(-1), self.p.lower.reshape(-1), self.p.upper.reshape(-1))
        value = self.p.cost(v)
        if value >= self.upper or self.p.violation(v, self.scenarios) > self.p.feas_tol:
            return "ignored"
        if certify is not None:
            self.certifications += 1
            cert = certify(v.reshape(self.N, self.nu))
            if not cert.certified:
                added = [self._add_copy(np.asarray(w).reshape(self.N, self.nu)) for w in cert.scenarios]
                if any(added):
                    self.cuts += 1
                    return "cut"
                self.info["uncertified"] = self.info.get("uncertified", 0) + 1
                return "stuck"
        self.upper, self.best, self.best_error = value, v, error
        return "accepted"

    def _assignment(self, u: FloatArray) -> FloatArray:
        """A full column vector of the master at controls ``u`` (feasible when ``u`` is)."""
        x = np.zeros(self.solver.n_cols)
        us = u.reshape(self.N, self.nu)
        for (enc, base), w in zip(self.copies, self.shifts, strict=True):
            col = enc.assignment(self.p.x, us + w)
            x[base : base + col.size] = col
        for vec, tc, off in self.epi:
            a = float(vec @ x[: vec.size]) - off
            x[int(tc[0])] = a * a
        return x

    def _region_qp(self, u: FloatArray) -> tuple[FloatArray | None, float]:
        """The exact optimum over the linear region at ``u`` (every copy's pattern kept)."""
        p = self.p
        chosen = [(region_at(p.dyn, p.x, w, u), 0) for w in self.shifts]
        nom, k0 = chosen[0]
        d = self.d
        Hq = np.array(np.kron(np.eye(self.N), p.R), dtype=np.float64)
        gq = np.zeros(d)
        e0 = p.x - p.refs[0]
        cq = float(e0 @ p.Q @ e0)
        for i, W in enumerate(p.stage_weights(), start=1):
            Mi, ei = nom.M[k0, i], nom.m[k0, i] - p.refs[i]
            Hq += Mi.T @ W @ Mi
            gq += 2.0 * Mi.T @ W @ ei
            cq += float(ei @ W @ ei)
        part_A = [pt.SA[k] for pt, k in chosen]
        part_b = [pt.Sb[k] for pt, k in chosen]
        prob_A, prob_b = [], []
        for c, (pt, k) in enumerate(chosen):
            for r in p.nominal_rows if c == 0 else p.scenario_rows:
                prob_A.append(r.H @ pt.M[k, r.step])
                prob_b.append(r.h - r.H @ pt.m[k, r.step])
        if p.G is not None and p.g is not None and p.G.shape[0]:
            prob_A.append(p.G)
            prob_b.append(p.g)
        A = np.concatenate(part_A + prob_A)
        b_true = np.concatenate(part_b + prob_b)
        b_tight = b_true.copy()
        b_tight[sum(a.shape[0] for a in part_A) :] -= p.feas_tol / 10.0
        out = self.qp.solve(Hq, gq, cq, p.lower.reshape(-1), p.upper.reshape(-1), A, b_tight, b_true)
        if out.u is None:
            return None, 0.0
        pred = nom.M[k0] @ out.u + nom.m[k0]
        return out.u, float(np.abs(pred - p.rollout(out.u)).max())

    # ------------------------------------------------------------------ the loop
    def run(self, certify: Certifier | None = None, quick: Callable[[FloatArray], bool] | None = None) -> CellResult:
        """Iterate master MILP, region QP, tangents, adversary and scenarios until the gap closes."""
        t0 = time.perf_counter()
        o = self.o
        lower = -math.inf
        nodes = 0
        it = 0
        status, message = SolveStatus.ITERATION_LIMIT, "iteration limit (200) reached"
        max_error = 0.0
        while it < 200:
            left = None if o.time_limit is None else o.time_limit - (time.perf_counter() - t0)
            if left is not None and left <= 0:
                status, message = SolveStatus.TIME_LIMIT, f"time limit ({o.time_limit:g} s) reached"
                break
            it += 1
            warm = self._assignment(self.best) if self.best is not None else None
            res = self.solver.solve(
                time_limit=left,
                mip_rel_gap=o.gap_rel / 4.0,
                mip_abs_gap=o.gap_abs / 4.0,
                node_limit=o.node_limit,
                warm_start=warm,
            )
            nodes += res.nodes
            if res.status is SolveStatus.INFEASIBLE:
                status, message = SolveStatus.INFEASIBLE, "the master MILP is infeasible"
                lower = math.inf
                break
            if math.isfinite(res.dual_bound):
                lower = max(lower, res.dual_bound)
            if res.x is None:
                status, message = res.status, f"the master MILP stopped without a point: {res.message}"
                break
            xm = np.asarray(res.x)
            u_m = xm[self.u_cols]
            max_error = max(max_error, float(self.nominal.state_error(xm[: self.nominal.model.n_cols])))
            u_q, err_q = self._region_qp(u_m)
            before = len(self.shifts)
            for cand, err in ((u_q, err_q), (u_m, 0.0)):
                if cand is not None and self.p.cost(cand) < self.upper - self.gap_tol():
                    self.offer(cand, certify, err)
            if self.upper - lower <= self.gap_tol():
                status, message = SolveStatus.OPTIMAL, "master bound and certified cost met"
                break
            if res.status is not SolveStatus.OPTIMAL:
                status, message = res.status, f"a master MILP stopped: {res.message}"
                break
            # tangents where the master's epigraphs are short, at its point and the region optimum
            added = 0
            slack = self.gap_tol() / (2.0 * max(1, len(self.epi)))
            for point in (xm, None if u_q is None else self._assignment(u_q)):
                if point is None:
                    continue
                a = np.array([float(vec @ point[: vec.size]) - off for vec, _, off in self.epi])
                t = xm[self.t_cols]
                short = np.flatnonzero(a * a - t > slack) if point is xm else np.arange(len(self.epi))
                if short.size:
                    added += self._tangents(short, a[short])
            if added == 0 and len(self.shifts) == before:
                status, message = SolveStatus.GAP_LIMIT, "epigraphs tight and no new scenario; the MILP gap remains"
                break
        if status is SolveStatus.INFEASIBLE and self.best is not None:
            # the master is a relaxation: it cannot be infeasible with a feasible incumbent
            status, message = SolveStatus.UNKNOWN, "the master MILP reported infeasible despite an incumbent"
            lower = -math.inf
        u = None if self.best is None else self.best.reshape(self.N, self.nu)
        n_bin = self.n_binaries
        return CellResult(
            status=status,
            u=u,
            upper=self.upper,
            lower=min(lower, self.upper) if status is not SolveStatus.INFEASIBLE else math.inf,
            nodes=nodes,
            leaves=0,
            qps=self.qp.solves,
            qp_failures=self.qp.failures,
            scenarios=self.scenarios,
            certifications=self.certifications,
            root_unstable=n_bin,
            max_leaf_unstable=n_bin,
            state_error=max(self.best_error, max_error),
            time=time.perf_counter() - t0,
            message=message,
            iterations=it,
            info={**self.info, "method": "milp", "master_cols": self.solver.n_cols, "master_rows": self.solver.n_rows},
        )
