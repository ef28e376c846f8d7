"""The robust MPC steps IPOPT solves through CasADi: reach (the paper's Problem 3), reach-linear, naive, tube.

One CasADi ``nlpsol`` per controller, built once and re-solved every step with new
numbers; each step follows the template of :mod:`milpreach.control.step`.
"""

from __future__ import annotations

import functools
import threading
import time
from abc import abstractmethod
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any, ClassVar

import numpy as np

from milpreach.bounds.recursion import ReachResult
from milpreach.control.ipopt.casadi_crown import nominal_rollout_sx, reach_function
from milpreach.control.mpc import StepContext, register
from milpreach.control.polish import (
    AffinePiece,
    bounds_violation,
    kink_probe,
    n_state_rows,
    polish_piecewise,
    qp_highs,
    state_rows_on_piece,
    state_violation,
)
from milpreach.control.problem import (
    RobustTracking,
    box_in_polytope_violation,
    reach_linear_bounds,
    reach_linear_constraints,
    state_constraint_blocks,
)
from milpreach.control.results import StepResult, StepStatus
from milpreach.control.scp import ReachRows, reach_at, scp_reach
from milpreach.control.step import Candidate, Check, PreparedStep, TemplateStep, nominal_rollout
from milpreach.control.tube.step import TubeStep
from milpreach.core import tolerances as tol
from milpreach.core.errors import ValidationError
from milpreach.core.sets import Box
from milpreach.core.validation import FloatArray, check_positive_float, check_positive_int

__all__ = [
    "AUTO_IPOPT_SIZE",
    "REACH_METHODS",
    "IpoptPrepared",
    "IpoptStep",
    "NaiveIpopt",
    "ReachIpopt",
    "ReachLinearIpopt",
    "TubeIpopt",
]

# IPOPT return statuses (CasADi's ``stats()["return_status"]``) that mean "converged".
_IPOPT_CONVERGED = frozenset({"Solve_Succeeded", "Solved_To_Acceptable_Level"})
_IPOPT_INFEASIBLE = frozenset({"Infeasible_Problem_Detected"})

_IPOPT_DEFAULTS: dict[str, Any] = {
    "print_level": 0,
    "sb": "yes",
    # IPOPT's gradient-based scaling evaluates the Jacobian once more per solve only to
    # find that no gradient exceeds 100 on the shipped models (then it scales by 1)
    "nlp_scaling_method": "none",
    # the re-check is at 1e-7; leave IPOPT's own feasibility far below it
    "constr_viol_tol": tol.STATE_CONSTRAINT,
    "tol": 1e-8,
}


_HESSIANS = ("limited-memory", "exact", "objective")

#: IPOPT iterations beyond which a converged step is polished too (typical steps take 1-4).
_POLISH_AFTER = 10

_IPOPT_WARM: dict[str, Any] = {
    "warm_start_init_point": "yes",
    "mu_init": 1e-9,
    "warm_start_bound_push": 1e-9,
    "warm_start_mult_bound_push": 1e-9,
}


@dataclass(kw_only=True)
class IpoptPrepared(PreparedStep):
    """A prepared IPOPT step: the constraint bounds and parameters of the NLP.

    Attributes
    ----------
    ubg : ndarray, shape ``(m,)``
        Upper bounds of the constraint expressions (lower bounds are ``-inf``).
    q : ndarray
        Values of the formulation's extra parameters (empty for most).
    """

    ubg: FloatArray
    q: FloatArray = field(default_factory=lambda: np.zeros(0))


# Every IPOPT controller builds, solves and frees its CasADi objects under this lock;
# processes, the default for sweeps, do not share it.
_CASADI_LOCK = threading.RLock()


def _casadi_serialized(method: Callable[..., Any]) -> Callable[..., Any]:
    """Run ``method`` holding ``_CASADI_LOCK`` (threads take turns with CasADi and IPOPT)."""

    @functools.wraps(method)
    def locked(*args: Any, **kwargs: Any) -> Any:
        with _CASADI_LOCK:
            return method(*args, **kwargs)

    return locked


class _BufferedFunction:
    """A CasADi ``Function`` evaluated through its ``FunctionBuffer`` on preallocated arrays.

    Every input and the named outputs live in float64 arrays the buffer points at, so a
    call converts nothing (a keyword call converts numpy arrays into ``DM`` and back on
    every call, a noticeable part of a small step). Write the inputs
    into ``inputs[name]`` in place, call, read ``outputs[name]`` (flat, column-major).
    Errors inside CasADi raise ``RuntimeError`` as a keyword call does. Not picklable
    (the buffer holds raw pointers): owners drop it when pickled and rebuild it.
    """

    def __init__(self, fn: Any, outputs: tuple[str, ...]) -> None:
        self.buffer, self._trigger = fn.buffer()
        names = fn.name_in()
        self.inputs = {name: np.zeros(fn.nnz_in(i)) for i, name in enumerate(names)}
        self.outputs = {name: np.zeros(fn.nnz_out(name)) for name in outputs}
        for i, name in enumerate(names):
            self.buffer.set_arg(i, self.inputs[name].data)
        for name, arr in self.outputs.items():
            if not fn.sparsity_out(name).is_dense():
                raise ValueError(f"output {name!r} of {fn.name()} is sparse; a buffer reads dense outputs only.")
            self.buffer.set_res(fn.index_out(name), arr.data)

    def __call__(self) -> None:
        self._trigger()

    def stats(self) -> dict[str, Any]:
        """Solver statistics of the buffer's own memory.

        ``return_status``, ``iter_count`` and ``iterations`` are the last call's; the call
        counters and timers (``n_call_*``, ``t_wall_*``) add up over every call through the
        buffer.
        """
        return dict(self.buffer.stats())


class IpoptStep(TemplateStep):
    r"""Base of the IPOPT formulations: one CasADi ``nlpsol`` per controller.

    Decision variables are the stacked nominal controls ``û`` (``N n_u``); the nominal
    states are the NNDM rolled out from ``x_k`` (single shooting, ReLU as ``fmax``); the
    parameters are ``x_k``, the references and the formulation's extra data, so the NLP
    is built once and re-solved every step with new numbers.

    Parameters
    ----------
    prob : RobustTracking
    hessian : {"objective", "limited-memory", "exact"}
        IPOPT's Hessian of the Lagrangian. ``"objective"`` (default): the cost's own
        Hessian, exact almost everywhere since the rollout is piecewise affine in ``û``;
        the constraints' curvature is left out (none for naive and tube, whose constraints
        are piecewise affine too; the CROWN boxes of reach have some). With the warm start
        at ``mu_init = 1e-9`` it takes 1-2 iterations a step, against 2-3 for L-BFGS
        (``"limited-memory"``), whose every iteration also costs more. ``"exact"``: CasADi's
        full Hessian (slow on the reach sets).
    max_iter : int
        IPOPT iteration limit (default 50). Converging steps take a few iterations; one
        stalled at a ReLU kink runs into the limit and is finished by the polish.
    warm_start : bool
        Start from the previous solution shifted by one step, with the previous
        multipliers (IPOPT ``warm_start_init_point``, ``mu_init = 1e-9``: the barrier
        starts at its final value, so a step whose active set does not change converges in
        one Newton step); default True.
    check_tol : float
        Tolerance of the numpy re-check of the constraints (default 1e-7).
    polish : bool
        When IPOPT stops without converging or after more than 10 iterations (a ReLU kink
        at the optimum: the gradient jumps there and IPOPT oscillates), finish the step by
        :func:`polish_piecewise`; when it converged next to a kink, look across the
        nearest kinks (:func:`kink_probe`) and descend from a better point found there.
        The polished point is taken when it is better and passes the re-check (default
        True). ``info["polish"]`` and ``info["probe"]`` record what happened.
    ipopt : dict
        More IPOPT options by name (``{"mu_init": 1e-3}``); unknown names are errors.
    """

    #: Names of the options the class accepts (subclasses extend it).
    options: ClassVar[tuple[str, ...]] = ("check_tol", "hessian", "ipopt", "max_iter", "polish", "warm_start")
    #: CasADi expression graph of the NLP: ``"SX"`` (scalar operations, fast for the small
    #: graphs of naive, tube and reach-linear) or ``"MX"`` (matrix operations, for reach's
    #: CROWN boxes).
    symbolic: ClassVar[str] = "SX"

    @_casadi_serialized
    def __init__(
        self,
        prob: RobustTracking,
        *,
        hessian: str = "objective",
        max_iter: int = 50,
        warm_start: bool = True,
        check_tol: float = tol.IPOPT_RECHECK,
        polish: bool = True,
        ipopt: dict[str, Any] | None = None,
        **unknown: Any,
    ) -> None:
        self._reject_unknown(unknown)
        super().__init__(prob)
        if hessian not in _HESSIANS:
            raise ValidationError(f"`hessian` must be one of {', '.join(map(repr, _HESSIANS))}; got {hessian!r}.")
        if not isinstance(warm_start, bool):
            raise ValidationError(f"`warm_start` must be True or False; got {warm_start!r}.")
        if not isinstance(polish, bool):
            raise ValidationError(f"`polish` must be True or False; got {polish!r}.")
        self.polish = polish
        if ipopt is not None and not isinstance(ipopt, dict):
            raise TypeError(f"`ipopt` must be a dict of IPOPT options; got {type(ipopt).__name__}.")
        self.hessian = hessian
        self.max_iter = check_positive_int("max_iter", max_iter)
        self.warm_start = warm_start
        self.check_tol = check_positive_float("check_tol", check_tol)
        # per-problem constants, computed once rather than every step
        self.blocks = state_constraint_blocks(prob)
        self.tight_controls = prob.tightened_controls()
        self.h = np.concatenate([P.h for P, _ in self.blocks])
        self._ipopt_options = ipopt
        self._nlp: Any = None
        self._call: _BufferedFunction | None = None  # made on first solve (and after unpickling)
        self._lam_x: FloatArray | None = None
        self._lam_g: FloatArray | None = None
        self._qp: Any = None  # the polish's HiGHS instance, made on first use
        if self._builds_nlp():
            self._build_nlp()

    def _builds_nlp(self) -> bool:
        """Whether the constructor builds the NLP (ReachIpopt's SCP path does without it)."""
        return True

    def _build_nlp(self) -> None:
        """Build the CasADi ``nlpsol`` of the step (once per controller)."""
        import casadi as ca

        prob, ipopt, warm_start, hessian = self.prob, self._ipopt_options, self.warm_start, self.hessian
        N, nx, nu = prob.horizon, prob.state_dim, prob.control_dim
        Sym = getattr(ca, self.symbolic)
        u = Sym.sym("u", N * nu)
        x = Sym.sym("x", nx)
        r = Sym.sym("r", (N + 1) * nx)
        q = Sym.sym("q", self._n_extra())
        us = [u[i * nu : (i + 1) * nu] for i in range(N)]
        refs = [r[i * nx : (i + 1) * nx] for i in range(N + 1)]
        xs = nominal_rollout_sx(prob.dyn, x, us)
        Q, R, Qf = (ca.DM(np.array(M)) for M in (prob.Q, prob.R, prob.Qf))
        cost = 0
        for i in range(N):
            e = xs[i] - refs[i]
            cost += ca.bilin(Q, e, e) + ca.bilin(R, us[i], us[i])
        e = xs[N] - refs[N]
        cost += ca.bilin(Qf, e, e)
        g = self._constraints(x, us, xs, q)
        # No multipliers of the parameters: CasADi would compute them after every solve by
        # one more reverse sweep of the whole graph.
        opts: dict[str, Any] = {"print_time": False, "calc_lam_p": False}
        ipopt_opts = {**_IPOPT_DEFAULTS, "max_iter": self.max_iter}
        if warm_start:
            # Restart from the previous primal-dual point, close to the bounds it ended at,
            # with the barrier at its final value: a step whose active set does not change
            # converges in about one iteration.
            ipopt_opts.update(_IPOPT_WARM)
        if hessian == "limited-memory":
            ipopt_opts["hessian_approximation"] = "limited-memory"
        ipopt_opts.update(ipopt or {})
        self._warm_duals = str(ipopt_opts.get("warm_start_init_point", "no")) == "yes"
        opts.update({f"ipopt.{k}": v for k, v in ipopt_opts.items()})
        params = ca.vertcat(x, r, q)
        nlp = {"x": u, "p": params, "f": cost, "g": g}
        if hessian == "objective":
            # IPOPT's Hessian of the Lagrangian without the constraints' curvature: the
            # cost's own Hessian (exact a.e.: the rollout is piecewise affine in û)
            sigma, lam = Sym.sym("sigma"), Sym.sym("lam", g.shape[0])
            H = ca.triu(sigma * ca.hessian(cost, u)[0])
            opts["hess_lag"] = ca.Function("nlp_hess_l", [u, params, sigma, lam], [H])
        try:
            self._nlp = ca.nlpsol(f"{type(self).__name__}", "ipopt", nlp, opts)
        except RuntimeError as exc:
            msg = str(exc).strip().splitlines()[-1]
            raise ValidationError(f"IPOPT rejected the options {sorted(ipopt or {})}: {msg}") from None
        self._n_g = int(g.shape[0])

    # ------------------------------------------------------------------ formulation hooks
    def _n_extra(self) -> int:
        """Number of extra parameters ``q`` (per-step numbers in the constraints)."""
        return 0

    @abstractmethod
    def _constraints(self, x: Any, us: list[Any], xs: list[Any], q: Any) -> Any:
        """The constraint expressions ``g`` (a column of the class's ``symbolic`` kind), imposed as ``g <= ubg``."""

    def _polish_rows(self, piece: AffinePiece, prep: IpoptPrepared) -> tuple[FloatArray, FloatArray] | None:
        """The formulation's constraints as ``A û <= b`` on an activation region (None: box only).

        Used by the polish (:func:`polish_piecewise`); constraints left out are enforced by
        the re-check, which rejects a polished point that breaks them.
        """
        return None

    # ------------------------------------------------------------------ one step
    def reset(self) -> None:
        self._lam_x = None
        self._lam_g = None

    def __getstate__(self) -> dict[str, Any]:
        # FunctionBuffers hold raw pointers into this process: rebuilt on first use
        return {k: (None if isinstance(v, _BufferedFunction) else v) for k, v in self.__dict__.items()}

    def _nlp_call(self) -> _BufferedFunction:
        if self._call is None:
            self._call = _BufferedFunction(self._nlp, ("x", "f", "lam_x", "lam_g"))
            self._call.inputs["lbg"].fill(-np.inf)
        return self._call

    def __del__(self) -> None:
        # The last reference may go in any thread: free the CasADi graph under the lock.
        lock = _CASADI_LOCK
        if lock is None:  # pragma: no cover - interpreter shutdown
            return
        with lock:
            self.__dict__.clear()

    @_casadi_serialized
    def solve(self, x: FloatArray, refs: FloatArray, context: StepContext) -> StepResult:
        return super().solve(x, refs, context)

    def _search(self, x: FloatArray, refs: FloatArray, context: StepContext, prep: PreparedStep) -> Candidate:
        assert isinstance(prep, IpoptPrepared) and prep.controls is not None
        N, nu = self.prob.horizon, self.prob.control_dim
        box = prep.controls
        call = self._nlp_call()
        args = call.inputs
        lbx, ubx = args["lbx"].reshape(N, nu), args["ubx"].reshape(N, nu)
        lbx[:], ubx[:] = box.lower, box.upper
        guess = context.guess if (self.warm_start and context.guess is not None) else np.zeros((N, nu))
        x0 = np.clip(guess, lbx, ubx)
        args["x0"][:] = x0.reshape(-1)
        args["p"][:] = np.concatenate([x, refs.reshape(-1), prep.q])
        args["ubg"][:] = prep.ubg
        if self._warm_duals and context.guess is not None and self._lam_x is not None:
            args["lam_x0"][:], args["lam_g0"][:] = self._lam_x, self._lam_g
        else:
            args["lam_x0"].fill(0.0)
            args["lam_g0"].fill(0.0)
        t0 = time.perf_counter()
        try:
            call()
        except RuntimeError as exc:  # an evaluation error inside CasADi
            failure = {"reason": f"CasADi/IPOPT raised: {exc}", "return_status": "exception"}
            return Candidate(None, StepStatus.FALLBACK, failure, time.perf_counter() - t0)
        solve_time = time.perf_counter() - t0
        stats = call.stats()
        ret = str(stats.get("return_status", "unknown"))
        sol = {k: v.copy() for k, v in call.outputs.items()}
        u = sol["x"].reshape(N, nu)
        info: dict[str, Any] = {
            "return_status": ret,
            "iterations": int(stats.get("iter_count", -1)),
            "objective_ipopt": float(sol["f"][0]),
            "initial_guess": x0,
        }
        check = self._check(x, u, prep)
        stationary = ret in _IPOPT_CONVERGED
        if self.polish:
            t1 = time.perf_counter()
            known: float | None = info["objective_ipopt"]
            if ret != "Solve_Succeeded" or info["iterations"] > _POLISH_AFTER:
                u, check, stationary = self._polished(x, refs, u, u, check, box, prep, stationary, info, "polish")
                known = None
            start = kink_probe(self.prob, x, refs, u, box, known)
            if start is not None:
                u, check, stationary = self._polished(x, refs, u, start, check, box, prep, stationary, info, "probe")
            solve_time += time.perf_counter() - t1
        self._duals = (sol["lam_x"], sol["lam_g"])
        return Candidate(
            u,
            StepStatus.LOCAL if stationary else StepStatus.FEASIBLE,
            info,
            solve_time,
            check=check,
            rejected=StepStatus.INFEASIBLE if ret in _IPOPT_INFEASIBLE else StepStatus.FALLBACK,
            source=f"IPOPT ({ret})",
        )

    def _accepted(self, candidate: Candidate) -> None:
        # the multipliers of an applied solution warm-start the next step
        self._lam_x, self._lam_g = self._duals

    def _polished(
        self,
        x: FloatArray,
        refs: FloatArray,
        u: FloatArray,
        start: FloatArray,
        check: Check,
        box: Box,
        prep: IpoptPrepared,
        stationary: bool,
        info: dict[str, Any],
        key: str,
    ) -> tuple[FloatArray, Check, bool]:
        """``u`` or, when better and passing the re-check, :func:`polish_piecewise`'s point from ``start``.

        Records ``info[key]`` (``"polish"`` from IPOPT's point, ``"probe"`` from a
        :func:`kink_probe`): QPs solved, objective before and after, whether the polished
        point was taken.
        """
        n = u.size

        def rows(piece: AffinePiece) -> tuple[FloatArray, FloatArray]:
            out = self._polish_rows(piece, prep)
            return (np.zeros((0, n)), np.zeros(0)) if out is None else out

        before = self.prob.objective(nominal_rollout(self.prob.dyn, x, u), u, refs)
        if self._qp is None:
            self._qp = qp_highs()
        cand, obj, pieces, local = polish_piecewise(self.prob, x, refs, start, box, rows, highs=self._qp)
        record: dict[str, Any] = {
            "pieces": pieces,
            "objective_before": before,
            "objective_after": obj,
            "taken": False,
        }
        info[key] = record
        if obj > before or (obj == before and not local):
            return u, check, stationary
        cand_check = self._check(x, cand, prep)
        if cand_check.info.get("casadi_matches_numpy") is False:
            # The point sits on a kink, where a first-step neuron's CROWN bounds are
            # symmetric about 0 and its adaptive lower slope (1 iff u > -l) is a tie that
            # CasADi and numpy may round apart. A step of 1e-8 of the way back to IPOPT's
            # point settles the tie, at a cost change of that order.
            cand = cand + 1e-8 * (u - cand)
            obj = self.prob.objective(nominal_rollout(self.prob.dyn, x, cand), cand, refs)
            cand_check = self._check(x, cand, prep)
            record["nudged"], record["objective_after"] = True, obj
            if cand_check.info.get("casadi_matches_numpy") is False or obj > before:
                record["rejected_gap"] = cand_check.info.get("casadi_numpy_gap")
                return u, check, stationary
        if not cand_check.violation <= self.check_tol:
            record["rejected_violation"] = cand_check.violation
            return u, check, stationary
        record["taken"] = True
        return cand, cand_check, local


#: Paths of the reach step (:class:`ReachIpopt`'s ``method``).
REACH_METHODS = ("auto", "scp", "ipopt")

#: ``method="auto"`` starts with IPOPT when the network's hidden neurons times the horizon
#: are at most this (the shipped 2x32 models up to N = 5, where IPOPT converges in 1-4
#: iterations a step); larger steps, and a controller whose IPOPT step ran into its
#: iteration limit, take the SCP path (benchmarks/results.md, "reach step scaling").
AUTO_IPOPT_SIZE = 320


@register("reach", "ipopt")
class ReachIpopt(IpoptStep):
    r"""The paper's Problem 3: :math:`R_i(x_k, \hat u) \subseteq X`, :math:`\hat u_i \in U \ominus W`.

    .. math::
        \min_{\hat u}\ \text{(Problem 3 cost on } \hat x = \text{NNDM rollout)}
        \quad\text{s.t.}\quad H_+ \overline R_i + H_- \underline R_i \le h\ (i = 1..N),
        \quad \hat u_i \in U \ominus W

    with ``R_i`` the recursion boxes (Theorem 1 + Corollary 1) over ``[û ± eps]``; ``X_f``
    adds its rows at ``i = N``. Two paths solve it:

    * ``"ipopt"``: the boxes as CasADi expressions
      (:mod:`milpreach.control.ipopt.casadi_crown`), differentiated by IPOPT at every
      iterate. ``info["casadi_numpy_gap"]`` (expected <= 1e-9) compares them with numpy's
      at the solution. The NLP is a CasADi ``MX`` graph: against the scalar ``SX`` graph
      (shipped models, same answers to 1e-13) a step takes 0.7-0.8x the time at N = 1 and
      0.4-0.5x at N = 3, and the controller builds 3-20x faster.
    * ``"scp"``: sequential convex programming (:func:`milpreach.control.scp.scp_reach`):
      one numpy recursion per iteration linearizes the constraints (relaxations frozen),
      the rollout's activation region gives the cost as a QP, and a point is taken only
      when the numpy recursion there is feasible and the cost lower. Its cost grows with
      the CROWN passes it needs, not with a differentiated graph of them; no CasADi graph
      is built.

    Either way the sets in the result are numpy's recursion at the returned controls,
    ``info["violation"]`` is the worst ``H_+ \overline R + H_- \underline R - h`` there,
    and a solution violating by more than ``check_tol`` is not applied (fallback).
    ``info["path"]`` says which path the step took; ``info["iterations"]`` its iterations
    (IPOPT's, or the SCP's QP iterations with ``info["scp_status"]``: ``"converged"``,
    ``"stalled"``, ``"infeasible"`` or ``"iteration_limit"``).

    Parameters
    ----------
    prob : RobustTracking
    method : {"auto", "scp", "ipopt"}
        The path. ``"auto"`` (default): IPOPT when the network's hidden neurons times the
        horizon are at most :data:`AUTO_IPOPT_SIZE`, until an IPOPT step of this controller
        ends at its iteration limit; SCP otherwise (then no CasADi graph is built).
    **options
        Those of :class:`IpoptStep`; ``max_iter`` and ``warm_start`` serve both paths.
    """

    symbolic = "MX"
    options: ClassVar[tuple[str, ...]] = tuple(sorted((*IpoptStep.options, "method")))

    def __init__(self, prob: RobustTracking, *, method: str = "auto", **options: Any) -> None:
        if method not in REACH_METHODS:
            raise ValidationError(f"`method` must be one of {', '.join(map(repr, REACH_METHODS))}; got {method!r}.")
        self.method = method
        size = prob.dyn.net.n_relu * prob.horizon
        self._ipopt_path = method == "ipopt" or (method == "auto" and size <= AUTO_IPOPT_SIZE)
        self._scp_rows = ReachRows(prob)
        super().__init__(prob, **options)

    def _builds_nlp(self) -> bool:
        return self._ipopt_path

    def _constraints(self, x: Any, us: list[Any], xs: list[Any], q: Any) -> Any:
        import casadi as ca

        prob = self.prob
        self._reach_fn = reach_function(prob.dyn, prob.horizon, prob.eps, symbolic="MX")
        self._reach_call: _BufferedFunction | None = None  # the re-check's, made on first use
        # Inlined (always_inline): the Jacobian of a call node re-evaluates the boxes inside
        # its derivative function; inlined, one graph computes them once for g and its
        # Jacobian
        lower, upper = self._reach_fn.call([x, ca.vertcat(*us)], True, False)
        rows = []
        for P, i in self.blocks:
            Hp, Hn = ca.DM(np.maximum(P.H, 0.0)), ca.DM(np.minimum(P.H, 0.0))
            rows.append(ca.mtimes(Hp, upper[:, i - 1]) + ca.mtimes(Hn, lower[:, i - 1]))
        return ca.vertcat(*rows)

    def _prepare(self, x: FloatArray, refs: FloatArray, context: StepContext) -> IpoptPrepared:
        return IpoptPrepared(controls=self.tight_controls, ubg=self.h)

    def _search(self, x: FloatArray, refs: FloatArray, context: StepContext, prep: PreparedStep) -> Candidate:
        if self._ipopt_path:
            found = super()._search(x, refs, context, prep)
            found.info["path"] = "ipopt"
            if self.method == "auto" and found.info.get("return_status") == "Maximum_Iterations_Exceeded":
                # IPOPT stalls on this network (ReLU kinks at every iterate): SCP from now on
                self._ipopt_path = False
            return found
        assert prep.controls is not None
        N, nu = self.prob.horizon, self.prob.control_dim
        start = context.guess if (self.warm_start and context.guess is not None) else np.zeros((N, nu))
        t0 = time.perf_counter()
        out = scp_reach(
            self.prob,
            self._scp_rows,
            prep.controls,
            x,
            refs,
            start,
            max_iter=self.max_iter,
            feas_tol=self.check_tol / 10,
        )
        solve_time = time.perf_counter() - t0
        converged = out.status == "converged"
        return Candidate(
            out.u,
            StepStatus.LOCAL if converged else StepStatus.FEASIBLE,
            {"path": "scp", **out.info()},
            solve_time,
            check=self._reach_check(out.u, prep, out.reach, casadi=None),
            rejected=StepStatus.INFEASIBLE if out.status == "infeasible" else StepStatus.FALLBACK,
            source=f"the SCP ({out.status})",
        )

    def _accepted(self, candidate: Candidate) -> None:
        if candidate.info.get("path") == "ipopt":
            super()._accepted(candidate)

    def _casadi_boxes(self, x: FloatArray, u: FloatArray) -> tuple[FloatArray, FloatArray]:
        """The CasADi boxes ``R_1..R_N`` at ``(x, u)``: ``(lower, upper)``, each ``(N, n_x)`` (views)."""
        call = self._reach_call
        if call is None:
            call = self._reach_call = _BufferedFunction(self._reach_fn, ("lower", "upper"))
        call.inputs["x"][:] = x
        call.inputs["u"][:] = u.reshape(-1)
        call()
        # column i of the (n_x, N) outputs bounds x_{i+1}; flat column-major, so row i here
        shape = (self.prob.horizon, self.prob.state_dim)
        return call.outputs["lower"].reshape(shape), call.outputs["upper"].reshape(shape)

    def _check(self, x: FloatArray, u: FloatArray, prep: IpoptPrepared) -> Check:
        t0 = time.perf_counter()
        rec = reach_at(self.prob, x, u)
        set_time = time.perf_counter() - t0
        # the CasADi boxes are compared when IPOPT saw them (the NLP exists)
        casadi = self._casadi_boxes(x, u) if self._nlp is not None and self._ipopt_path else None
        return replace(self._reach_check(u, prep, rec, casadi), set_time=set_time)

    def _reach_check(
        self, u: FloatArray, prep: PreparedStep, rec: ReachResult, casadi: tuple[FloatArray, FloatArray] | None
    ) -> Check:
        """The re-check of ``u`` on numpy's recursion ``rec`` at it (and the gap to the CasADi boxes, if given)."""
        boxes = rec.boxes
        lo = np.stack([b.lower for b in boxes])
        hi = np.stack([b.upper for b in boxes])
        worst = bounds_violation(u, prep.controls)
        for P, i in self.blocks:
            worst = max(worst, float(box_in_polytope_violation(P, lo[i - 1], hi[i - 1]).max()))
        info: dict[str, Any] = {}
        if casadi is not None:
            # The violation is measured on the numpy boxes; the gap says whether IPOPT saw them.
            c_lo, c_hi = casadi
            gap = float(max(np.abs(c_lo - lo).max(), np.abs(c_hi - hi).max()))
            scale = 1.0 + float(max(np.abs(lo).max(), np.abs(hi).max()))
            info = {"casadi_numpy_gap": gap, "casadi_matches_numpy": gap <= tol.BACKENDS_AGREE * scale}
        return Check(worst, tuple(boxes), info)


@register("reach-linear", "ipopt")
class ReachLinearIpopt(IpoptStep):
    r"""``reach-linear`` by IPOPT: the affine constraints ``G û <= g`` of :func:`reach_linear_constraints`.

    The recursion's relaxations are fixed over the whole control range ``U`` at ``x_k``, so
    ``R_i`` is affine in ``û`` (:func:`milpreach.control.problem.reach_linear_bounds`);
    ``G`` enters the NLP as a parameter, so one ``nlpsol`` serves every step. The cost
    is Problem 3's on the NNDM rollout; ``û_i ∈ U ⊖ W``.
    """

    def _n_extra(self) -> int:
        return n_state_rows(self.prob) * self.prob.horizon * self.prob.control_dim

    def _constraints(self, x: Any, us: list[Any], xs: list[Any], q: Any) -> Any:
        import casadi as ca

        m, n = n_state_rows(self.prob), self.prob.horizon * self.prob.control_dim
        # q holds G row-major; CasADi reshapes column-major, hence the transpose
        G = ca.reshape(q, n, m).T
        return ca.mtimes(G, ca.vertcat(*us))

    def _prepare(self, x: FloatArray, refs: FloatArray, context: StepContext) -> IpoptPrepared:
        t0 = time.perf_counter()
        G, g = reach_linear_constraints(self.prob, x)
        lin = reach_linear_bounds(self.prob, x)
        set_time = time.perf_counter() - t0
        data = {"G": G, "g": g, "lin": lin}
        return IpoptPrepared(controls=self.tight_controls, ubg=g, q=G.reshape(-1), set_time=set_time, data=data)

    def _polish_rows(self, piece: AffinePiece, prep: IpoptPrepared) -> tuple[FloatArray, FloatArray] | None:
        return prep.data["G"], prep.data["g"]

    def _check(self, x: FloatArray, u: FloatArray, prep: IpoptPrepared) -> Check:
        G, g, lin = prep.data["G"], prep.data["g"], prep.data["lin"]
        lo, hi = lin.boxes(u)
        worst = max(float(np.max(G @ u.reshape(-1) - g)), bounds_violation(u, prep.controls))
        boxes = tuple(Box._trusted(np.minimum(lo[i], hi[i]), np.maximum(lo[i], hi[i])) for i in range(lo.shape[0]))
        return Check(worst, boxes, {})


@register("naive", "ipopt")
class NaiveIpopt(IpoptStep):
    r"""The disturbance ignored: :math:`\hat x_i \in X` (``i = 1..N``, ``X_f`` at ``N``), :math:`\hat u_i \in U`.

    The baseline of the paper's Table 3: it tracks aggressively and, near the
    constraints, the perturbed state leaves ``X``.
    """

    def _constraints(self, x: Any, us: list[Any], xs: list[Any], q: Any) -> Any:
        import casadi as ca

        return ca.vertcat(*[ca.mtimes(ca.DM(np.array(P.H)), xs[i]) for P, i in self.blocks])

    def _prepare(self, x: FloatArray, refs: FloatArray, context: StepContext) -> IpoptPrepared:
        return IpoptPrepared(controls=self.prob.U, ubg=self.h)

    def _polish_rows(self, piece: AffinePiece, prep: IpoptPrepared) -> tuple[FloatArray, FloatArray] | None:
        return state_rows_on_piece(self.blocks, piece, prep.ubg)

    def _check(self, x: FloatArray, u: FloatArray, prep: IpoptPrepared) -> Check:
        xs = nominal_rollout(self.prob.dyn, x, u)
        worst = max(state_violation(self.prob, xs), bounds_violation(u, prep.controls))
        return Check(worst, (), {})


@register("tube", "ipopt")
class TubeIpopt(TubeStep, IpoptStep):
    r"""The tube baseline (Problem 2) by IPOPT.

    .. math::
        \min_{\hat u}\ \text{(Problem 2 cost)} \quad\text{s.t.}\quad
        \hat x_{i+1} = \hat x_i + dt\, f(\hat x_i, \hat u_i),\ \hat x_0 = x_k,\quad
        \hat x_i \in X \ominus Z_k\ (i = 1..N),\quad
        \hat u_i \in U \ominus K Z_k \ominus W

    with the nominal dynamics the NNDM itself and :math:`K, Z_k` from
    :func:`~milpreach.control.tube.sets.tube_sets_at`. The applied control is
    :math:`u = \hat u_0 + K(x_k - \hat x_0)`, which is :math:`\hat u_0` since
    :math:`\hat x_0 = x_k`. ``sets`` is ``(Z_k,)``.

    Parameters
    ----------
    prob : RobustTracking
    mrpi_epsilon, mrpi_relative, mrpi_max_terms, set_cache
        See :class:`~milpreach.control.tube.step.TubeStep`.
    **options
        Those of :class:`IpoptStep`.
    """

    options: ClassVar[tuple[str, ...]] = (*IpoptStep.options, *TubeStep.tube_options)

    def _constraints(self, x: Any, us: list[Any], xs: list[Any], q: Any) -> Any:
        import casadi as ca

        return ca.vertcat(*[ca.mtimes(ca.DM(np.array(P.H)), xs[i]) for P, i in self.blocks])

    def _prepare(self, x: FloatArray, refs: FloatArray, context: StepContext) -> IpoptPrepared:
        found, set_time, cached = self._tube_sets(x, context.u_prev)
        if isinstance(found, str):
            return IpoptPrepared(controls=None, ubg=np.zeros(0), set_time=set_time, failed=found)
        tube = found
        ubg = np.concatenate([P.h - s for (P, _), s in zip(self.blocks, tube.state_shrink, strict=True)])
        data = {"tube": tube, "sets_cached": cached}
        return IpoptPrepared(
            controls=tube.controls, ubg=ubg, set_time=set_time, infeasible=self._tube_infeasible(tube), data=data
        )

    def _polish_rows(self, piece: AffinePiece, prep: PreparedStep) -> tuple[FloatArray, FloatArray] | None:
        assert isinstance(prep, IpoptPrepared)
        return state_rows_on_piece(self.blocks, piece, prep.ubg)
