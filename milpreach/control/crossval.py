"""Cross-validation of the MPC formulations and solvers at one state (invariants 2-5 of docs/guide/cross-validation.md).

:func:`cross_validate` solves one step with every (formulation, solver) pair and checks that
the answers agree where the mathematics says they must; :func:`adversary` is the worst-case
analysis of given nominal controls that the robustness checks rest on.
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import ArrayLike

from milpreach.control.highs.adversary import AdversaryReport, AdversaryRow, adversary
from milpreach.control.highs.steps import IPOPT_PARTNER, formulation_violation
from milpreach.control.mpc import MPC, StepContext, available_formulations
from milpreach.control.polish import bounds_violation
from milpreach.control.problem import RobustTracking, state_constraint_blocks
from milpreach.control.results import StepResult, StepStatus
from milpreach.control.simulate import violation_tolerance
from milpreach.core import tolerances
from milpreach.core.errors import ValidationError
from milpreach.core.validation import FloatArray, check_positive_float, readonly

__all__ = [
    "AdversaryReport",
    "AdversaryRow",
    "CheckRecord",
    "CrossValidation",
    "adversary",
    "cross_validate",
]

#: Largest allowed ``|encoded - NNDM.rollout|`` of an exact solution (invariant 4).
RESIMULATION_TOL = tolerances.RESIMULATION

# Formulations whose feasible set lies inside exact's: every R_i is a sound outer bound of
# the perturbed states, so R_i ⊆ X makes every perturbed trajectory stay in X.
_ROBUST = ("reach", "reach-linear")

Pair = tuple[str, str]


class CheckRecord(NamedTuple):
    """One check of :func:`cross_validate`.

    Attributes
    ----------
    name : str
        What is checked, e.g. ``"2: highs <= ipopt (naive)"``.
    passed : bool
    detail : str
        The numbers the verdict rests on.
    """

    name: str
    passed: bool
    detail: str


@dataclass(frozen=True, eq=False)
class CrossValidation:
    """The outcome of :func:`cross_validate`.

    Attributes
    ----------
    x : ndarray, shape ``(n_x,)``
    refs : ndarray, shape ``(N + 1, n_x)``
    results : mapping of (formulation, solver) to StepResult
        Every pair's step (a pair whose solve raised is missing; its check says why).
    checks : tuple of CheckRecord
    cost_tol : float
        Costs are compared up to ``cost_tol * (1 + |cost|)``.
    feas_tol : float
        Constraints are re-checked up to this (absolute, in the units of ``X``).
    adversary : mapping of str to AdversaryReport
        The adversary's reports on the solutions it checked (``"exact/highs"``,
        ``"reach/ipopt"``, ...), every row by MILP.
    time : float
        Seconds for everything.
    """

    x: FloatArray
    refs: FloatArray
    results: Mapping[Pair, StepResult]
    checks: tuple[CheckRecord, ...]
    cost_tol: float
    feas_tol: float
    adversary: Mapping[str, AdversaryReport] = field(default_factory=dict)
    time: float = 0.0

    @property
    def ok(self) -> bool:
        """True when every check passed."""
        return all(c.passed for c in self.checks)

    @property
    def failures(self) -> tuple[CheckRecord, ...]:
        """The checks that failed."""
        return tuple(c for c in self.checks if not c.passed)

    def table(self) -> str:
        """The results and the checks as aligned plain text."""
        lines = ["pair                 status      cost              lower             upper             time"]
        for (f, s), r in sorted(self.results.items()):
            lo = "-" if r.lower_bound is None else f"{r.lower_bound:.10g}"
            up = "-" if r.upper_bound is None else f"{r.upper_bound:.10g}"
            t = r.solve_time + r.set_time
            lines.append(f"{f + '/' + s:<20} {r.status.value:<11} {r.cost:<17.10g} {lo:<17} {up:<17} {t:.3g}s")
        lines.append("")
        width = max((len(c.name) for c in self.checks), default=4)
        for c in self.checks:
            lines.append(f"{'PASS' if c.passed else 'FAIL'}  {c.name:<{width}}  {c.detail}")
        lines.append("")
        lines.append(
            f"{'OK' if self.ok else 'NOT OK'}: {sum(c.passed for c in self.checks)}/{len(self.checks)} checks passed"
        )
        return "\n".join(lines)

    def __repr__(self) -> str:
        n_failed = len(self.failures)
        return f"CrossValidation(ok={self.ok}, pairs={len(self.results)}, checks={len(self.checks)}, failed={n_failed})"


def _pairs(pairs: Iterable[Pair] | None) -> list[Pair]:
    allowed = available_formulations()
    if pairs is None:
        return allowed
    out: list[Pair] = []
    for p in pairs:
        if not (isinstance(p, tuple) and len(p) == 2) or tuple(p) not in allowed:
            listed = ", ".join(f"({f!r}, {s!r})" for f, s in allowed)
            raise ValidationError(f"`pairs` holds {p!r}, which is not a registered pair; the pairs are: {listed}.")
        if p not in out:
            out.append(p)
    return out


def cross_validate(
    prob: RobustTracking,
    x: ArrayLike,
    refs: ArrayLike,
    pairs: Iterable[Pair] | None = None,
    tol: float = tolerances.RESIMULATION,
    *,
    options: Mapping[Pair, Mapping[str, Any]] | None = None,
) -> CrossValidation:
    r"""Solve one step with every (formulation, solver) pair and check the cross-validation invariants.

    Each pair gets a fresh :class:`~milpreach.control.mpc.MPC` (so the tube linearizes at
    ``u = 0`` for both solvers) and solves at ``(x, refs)``. The IPOPT pairs run first, and
    each HiGHS pair is warm-started with its IPOPT partner's solution
    (:data:`~milpreach.control.highs.steps.IPOPT_PARTNER`: ``reach`` for ``exact``): the
    search takes it as its first incumbent when it is feasible (``exact``: certified by
    the adversary), so the HiGHS cost never exceeds the IPOPT cost then, not even by the
    search's gap tolerance; its lower bound and optimality claim are unaffected. Checks:

    2. **same formulation, two solvers** — the HiGHS lower bound is at most the IPOPT cost
       (a sound bound below a feasible point), and a closed HiGHS optimum is at most it:
       :math:`J_{highs} \le J_{ipopt} + \text{tol}`; each solution, re-evaluated in numpy
       in the formulation's constraints (:func:`~milpreach.control.highs.steps.formulation_violation`),
       is feasible for both (``feas_tol``). A HiGHS proof of infeasibility contradicts an
       IPOPT point feasible at the HiGHS search's own tolerance
       (:func:`~milpreach.control.simulate.violation_tolerance`), not one that IPOPT's looser
       re-check (``feas_tol``) accepts.
    3. **exact vs reach** — ``exact``'s feasible set holds ``reach``'s and ``reach-linear``'s,
       so its lower bound (and its closed optimum) is at most their feasible costs; the
       adversary MILP (every row, no CROWN shortcut) certifies their solutions and exact's.
       An ``exact`` proof of infeasibility contradicts a ``reach`` point only when the
       adversary certifies that point at exact's tolerance.
       A sample of perturbations (every vertex of ``W^N`` when there are at most 64, plus
       random ones) keeps exact's trajectory inside ``X``.
    4. **re-simulation** — every exact solution (the cells' affine models of the HiGHS
       pairs, the adversary's MILP solutions) matches ``NNDM.rollout`` to 1e-6.
    5. **certified gap** — a HiGHS step reported optimal has ``upper - lower`` within its
       gap tolerance and ``lower <= upper``.

    A check whose premises are missing (a pair not run, a solver that found nothing) passes
    with a detail saying so; a solve that raises fails a check named after the pair.

    Parameters
    ----------
    prob : RobustTracking
    x : array_like, shape ``(n_x,)``
    refs : array_like, shape ``(N + 1, n_x)``
    pairs : iterable of (formulation, solver), optional
        The pairs to run (default: every registered pair).
    tol : float
        Relative cost tolerance: costs agree when they differ by at most
        ``tol * (1 + |cost|)`` (default 1e-6). It covers what the solvers' tolerances
        allow, not modelling error: a HiGHS optimum is within its gap (``1e-8``
        relative) of its bound, and an IPOPT point may violate its rows by up to
        ``feas_tol`` (``1e-7``) where HiGHS allows ``1e-9`` of the scale of ``X``, which moves
        the optimum by at most the rows' multipliers times ``1e-7``.
    options : mapping, optional
        Controller options per pair, e.g. ``{("exact", "highs"): {"time_limit": 60}}``.

    Returns
    -------
    CrossValidation
    """
    t0 = time.perf_counter()
    if not isinstance(prob, RobustTracking):
        raise TypeError(f"`prob` must be a RobustTracking; got {type(prob).__name__}.")
    xv = prob.check_state(x)
    rv = prob.check_refs(refs)
    cost_tol = check_positive_float("tol", tol)
    run = _pairs(pairs)
    opts = dict(options or {})
    for key in opts:
        if key not in run:
            raise ValidationError(f"`options` has an entry for {key!r}, which is not among the pairs run.")
    # IPOPT re-checks at 1e-7; anything within 100x simulate's tolerance of X is feasible here
    feas_tol = max(1e-7, 100.0 * violation_tolerance(prob))
    # a HiGHS step proves infeasibility, and certifies robustness, at this tolerance
    strict_tol = violation_tolerance(prob)
    checks: list[CheckRecord] = []
    results: dict[Pair, StepResult] = {}
    # IPOPT first: each HiGHS pair starts from its partner's solution (see the docstring)
    for f, s in sorted(run, key=lambda p: p[1] != "ipopt"):
        try:
            ctl = MPC(prob, f, s, **dict(opts.get((f, s), {})))
            partner = results.get((IPOPT_PARTNER.get(f, f), "ipopt")) if s == "highs" else None
            if partner is not None and partner.status.solved:
                guess = np.array(partner.u_nominal)
                context = StepContext(0, None, guess, np.zeros(prob.control_dim))
                results[(f, s)] = ctl.implementation.solve(xv, rv, context)
            else:
                results[(f, s)] = ctl.solve(xv, rv)
        except Exception as exc:  # a diagnostic: report the failure instead of raising it
            checks.append(CheckRecord(f"solve: {f}/{s}", False, f"{type(exc).__name__}: {exc}"))
    results = {p: results[p] for p in run if p in results}

    def close(a: float, b: float) -> float:
        return cost_tol * (1.0 + max(abs(a), abs(b)))

    def viol(f: str, u: FloatArray) -> float:
        return formulation_violation(prob, f, xv, u)

    # ------------------------------------------------------------------ invariant 2
    for f in sorted({f for f, _ in results}):
        hi, ip = results.get((f, "highs")), results.get((f, "ipopt"))
        if hi is None or ip is None:
            continue
        name = f"2: highs <= ipopt ({f})"
        ip_violation = viol(f, ip.u_nominal) if ip.status.solved else math.inf
        ip_feasible = ip_violation <= feas_tol
        if not ip.status.solved:
            checks.append(CheckRecord(name, True, f"IPOPT has no solution ({ip.status.value}); nothing to compare"))
        elif hi.status is StepStatus.INFEASIBLE:
            # HiGHS proves that no point violates the rows by at most `strict_tol`; an IPOPT
            # point between that and `feas_tol` does not contradict it
            contradiction = ip_violation <= strict_tol
            checks.append(
                CheckRecord(
                    name,
                    not contradiction,
                    f"HiGHS proved the step infeasible (at tolerance {strict_tol:.2g}); IPOPT's point violates "
                    f"its constraints by {ip_violation:.3g}" + (": contradiction" if contradiction else ""),
                )
            )
        elif hi.lower_bound is None or not ip_feasible:
            checks.append(CheckRecord(name, True, "no HiGHS bound or no feasible IPOPT point to compare"))
        else:
            slack = close(hi.lower_bound, ip.cost)
            ok = hi.lower_bound <= ip.cost + slack
            detail = f"lower {hi.lower_bound:.12g} <= ipopt {ip.cost:.12g}"
            if hi.status is StepStatus.OPTIMAL:
                ok = ok and hi.cost <= ip.cost + close(hi.cost, ip.cost)
                detail = f"highs {hi.cost:.12g} (lower {hi.lower_bound:.12g}) <= ipopt {ip.cost:.12g}"
            checks.append(CheckRecord(name, ok, f"{detail} + {slack:.2g}"))
        name = f"2: cross-feasible ({f})"
        parts, ok = [], True
        for sol, r in (("highs", hi), ("ipopt", ip)):
            if not r.status.solved:
                continue
            v = viol(f, r.u_nominal)
            ok = ok and v <= feas_tol
            parts.append(f"{sol} violation {v:.3g}")
        checks.append(CheckRecord(name, ok, (", ".join(parts) or "no solution") + f" (tol {feas_tol:.2g})"))

    # ------------------------------------------------------------------ invariant 3
    reports: dict[str, AdversaryReport] = {}
    ex = results.get(("exact", "highs"))
    for (f, s), r in sorted(results.items()):
        if f not in _ROBUST or not r.status.solved:
            continue
        rep = adversary(prob, xv, r.u_nominal, precheck=False, tol=feas_tol)
        reports[f"{f}/{s}"] = rep
        checks.append(
            CheckRecord(
                f"3: adversary certifies {f}/{s}",
                rep.certified,
                f"worst row bound - h = {rep.bound_violation:.3g} over {rep.milps} MILPs (tol {feas_tol:.2g})",
            )
        )
        if ex is None:
            continue
        name = f"3: exact <= {f}/{s}"
        if ex.status is StepStatus.INFEASIBLE:
            # exact's proof holds at its own tolerance: only a point certified at it contradicts it
            contradiction = (
                rep.bound_violation <= strict_tol
                and bounds_violation(r.u_nominal, prob.tightened_controls()) <= strict_tol
            )
            checks.append(
                CheckRecord(
                    name,
                    not contradiction,
                    f"exact proved infeasible (at tolerance {strict_tol:.2g}); {f}'s point has worst row "
                    f"bound - h = {rep.bound_violation:.3g}" + (": contradiction" if contradiction else ""),
                )
            )
        elif ex.lower_bound is None:
            checks.append(CheckRecord(name, True, f"exact found no bound ({ex.status.value})"))
        else:
            ok = ex.lower_bound <= r.cost + close(ex.lower_bound, r.cost)
            detail = f"exact lower {ex.lower_bound:.12g} <= {r.cost:.12g}"
            if ex.status is StepStatus.OPTIMAL:
                ok = ok and ex.cost <= r.cost + close(ex.cost, r.cost)
                detail = f"exact {ex.cost:.12g} <= {r.cost:.12g}"
            checks.append(CheckRecord(name, ok, detail))
    if ex is not None and ex.status.solved:
        rep = adversary(prob, xv, ex.u_nominal, precheck=False, tol=violation_tolerance(prob))
        reports["exact/highs"] = rep
        checks.append(
            CheckRecord(
                "3: adversary certifies exact/highs",
                rep.certified,
                f"worst row bound - h = {rep.bound_violation:.3g} over {rep.milps} MILPs",
            )
        )
        worst = _sampled_worst(prob, xv, ex.u_nominal)
        checks.append(
            CheckRecord(
                "3: sampled perturbations stay in X (exact)",
                worst <= violation_tolerance(prob),
                f"worst sampled row excess {worst:.3g} (adversary bound {rep.bound_violation:.3g})",
            )
        )

    # ------------------------------------------------------------------ invariant 4
    for (f, s), r in sorted(results.items()):
        if s != "highs" or not r.status.solved:
            continue
        err = float(r.info.get("state_error", 0.0))
        checks.append(
            CheckRecord(f"4: re-simulation {f}/{s}", err <= RESIMULATION_TOL, f"|model - rollout| = {err:.3g}")
        )
    for name, rep in sorted(reports.items()):
        checks.append(
            CheckRecord(
                f"4: re-simulation adversary on {name}",
                rep.state_error <= RESIMULATION_TOL,
                f"|encoded - rollout| = {rep.state_error:.3g} over {rep.milps} MILPs",
            )
        )

    # ------------------------------------------------------------------ invariant 5
    for (f, s), r in sorted(results.items()):
        if s != "highs" or r.status is not StepStatus.OPTIMAL or r.lower_bound is None or r.upper_bound is None:
            continue
        gap = r.upper_bound - r.lower_bound
        allowed = _gap_allowed(r)
        checks.append(
            CheckRecord(
                f"5: certified gap {f}/{s}",
                -allowed <= gap <= allowed,
                f"upper - lower = {gap:.3g} (allowed {allowed:.3g})",
            )
        )
    return CrossValidation(
        x=readonly(np.array(xv)),
        refs=readonly(np.array(rv)),
        results=results,
        checks=tuple(checks),
        cost_tol=cost_tol,
        feas_tol=feas_tol,
        adversary=reports,
        time=time.perf_counter() - t0,
    )


def _gap_allowed(r: StepResult) -> float:
    """The gap a closed HiGHS step may report: its search tolerance plus rounding of the cost."""
    up = abs(r.upper_bound or 0.0)
    return float(r.info.get("gap_tol", 0.0)) + tolerances.ROUNDING * (1.0 + up)


def _sampled_worst(prob: RobustTracking, x: FloatArray, us: FloatArray, samples: int = 256, seed: int = 0) -> float:
    """Largest row excess ``H x_i - h`` over the vertices of ``W^N`` (when few) and random perturbations."""
    N, nu = us.shape
    rng = np.random.default_rng(seed)
    ws = [rng.uniform(-prob.eps, prob.eps, size=(samples, N, nu))]
    if N * nu <= 6:
        corners = np.array(np.meshgrid(*[[-1.0, 1.0]] * (N * nu), indexing="ij")).reshape(N * nu, -1).T
        ws.append(corners.reshape(-1, N, nu) * prob.eps)
    W = np.concatenate(ws)
    traj = prob.dyn.rollout(np.broadcast_to(x, (W.shape[0], x.size)), us[None] + W)
    worst = -math.inf
    for P, i in state_constraint_blocks(prob):
        worst = max(worst, float((traj[:, i] @ P.H.T - P.h).max()))
    return worst
