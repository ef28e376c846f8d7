"""Robust tracking MPC: the controller, the formulation registry and the IPOPT formulations.

``MPC(prob, formulation, solver)`` looks up one implementation per (formulation, solver)
pair; a new pair is one class decorated with :func:`register` in any module.
"""

from __future__ import annotations

import functools
import importlib
import threading
import time
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np
from numpy.typing import ArrayLike

from milpreach.bounds.reach import reach_boxes
from milpreach.control.problem import (
    RobustTracking,
    box_in_polytope_violation,
    reach_linear_bounds,
    reach_linear_constraints,
    state_constraint_blocks,
)
from milpreach.control.results import StepResult, StepStatus
from milpreach.core.errors import ValidationError
from milpreach.core.sets import Box
from milpreach.core.validation import FloatArray, check_positive_float, check_positive_int

__all__ = [
    "FORMULATIONS",
    "MPC",
    "AffinePiece",
    "Check",
    "IpoptStep",
    "NaiveIpopt",
    "PreparedStep",
    "ReachIpopt",
    "ReachLinearIpopt",
    "StepContext",
    "StepSolver",
    "affine_piece",
    "available_formulations",
    "bounds_violation",
    "fallback_controls",
    "kink_probe",
    "polish_piecewise",
    "register",
    "shift_controls",
    "state_rows_on_piece",
    "state_violation",
]

# ====================================================================== registry
#: (formulation, solver) -> implementation class. Filled by :func:`register`.
FORMULATIONS: dict[tuple[str, str], type[StepSolver]] = {}

# Modules that register more pairs when imported; a missing one (not written yet, or an
# optional backend) is skipped, any other import error is raised.
_PLUGIN_MODULES = ("milpreach.control.tube.sets", "milpreach.control.highs.steps")
_loaded_plugins: set[str] = set()


def register(formulation: str, solver: str) -> Callable[[type[StepSolver]], type[StepSolver]]:
    """Class decorator: make ``cls`` the implementation of ``(formulation, solver)``.

    ``cls`` must subclass :class:`StepSolver`. Registering a taken pair is an error
    (re-registering the same class, as on a module reload, is allowed).
    """

    def deco(cls: type[StepSolver]) -> type[StepSolver]:
        if not (isinstance(cls, type) and issubclass(cls, StepSolver)):
            raise TypeError(f"@register({formulation!r}, {solver!r}) expects a StepSolver subclass; got {cls!r}.")
        key = (formulation, solver)
        old = FORMULATIONS.get(key)
        if old is not None and old.__qualname__ != cls.__qualname__:
            raise ValidationError(
                f"{key} is already registered to {old.__qualname__}; cannot register {cls.__qualname__}."
            )
        cls.formulation, cls.solver = formulation, solver
        FORMULATIONS[key] = cls
        return cls

    return deco


def _load_plugins() -> None:
    for name in _PLUGIN_MODULES:
        if name in _loaded_plugins:
            continue
        try:
            importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name != name:
                raise
        _loaded_plugins.add(name)


def available_formulations() -> list[tuple[str, str]]:
    """Every registered ``(formulation, solver)`` pair, sorted."""
    _load_plugins()
    return sorted(FORMULATIONS)


# ====================================================================== step interface
@dataclass(frozen=True)
class StepContext:
    """What the controller remembers between steps, handed to every step solver.

    Attributes
    ----------
    k : int
        Number of steps solved since the last reset.
    previous : ndarray, shape ``(N, n_u)``, or None
        The previous step's nominal controls (None on the first step).
    guess : ndarray, shape ``(N, n_u)``, or None
        The warm start: ``previous`` shifted by one step (None on the first step or when
        warm starting is off).
    u_prev : ndarray, shape ``(n_u,)``
        The control applied at the previous step (zeros on the first step); the tube
        formulation linearizes at ``(x_k, u_prev)``.
    """

    k: int
    previous: FloatArray | None
    guess: FloatArray | None
    u_prev: FloatArray


def shift_controls(u_nominal: FloatArray) -> FloatArray:
    """``[û_1, ..., û_{N-1}, û_{N-1}]``: a nominal sequence moved on by one step, shape ``(N, n_u)``."""
    return np.concatenate([u_nominal[1:], u_nominal[-1:]], axis=0)


def fallback_controls(
    prob: RobustTracking, previous: FloatArray | None, box: Box | None = None
) -> tuple[str, FloatArray]:
    """The documented fallback sequence for a step without a usable solution.

    * ``"shifted"``: the previous step's nominal controls shifted by one step
      (:func:`shift_controls`), clipped to ``box``;
    * ``"zero"`` (first step, nothing to shift): the zero control clipped to ``box``.

    ``box`` defaults to ``U ⊖ W``, or ``U`` when ``U ⊖ W`` is empty, so ``u + w`` stays in
    ``U`` whenever that is possible at all.

    Returns
    -------
    name : str
    controls : ndarray, shape ``(N, n_u)``
    """
    if box is None:
        box = prob.tightened_controls() or prob.U
    if previous is not None:
        return "shifted", np.clip(shift_controls(previous), box.lower, box.upper)
    zero = np.zeros((prob.horizon, prob.control_dim))
    return "zero", np.clip(zero, box.lower, box.upper)


class StepSolver(ABC):
    """One (formulation, solver) implementation: solves the step problem at ``x_k``.

    Subclasses are built once per controller (``__init__(prob, **options)``; unknown
    options are errors) and called once per step. Register them with :func:`register`.
    """

    formulation: ClassVar[str] = ""
    solver: ClassVar[str] = ""

    def __init__(self, prob: RobustTracking, **options: Any) -> None:
        self.prob = prob

    @abstractmethod
    def solve(self, x: FloatArray, refs: FloatArray, context: StepContext) -> StepResult:
        """Solve at state ``x`` ``(n_x,)`` with references ``refs`` ``(N + 1, n_x)`` (both validated)."""

    def reset(self) -> None:  # noqa: B027 - a hook, most solvers keep no state
        """Forget any state kept between steps (solver multipliers, ...)."""


# ====================================================================== the controller
class MPC:
    r"""A receding-horizon robust tracking controller.

    Parameters
    ----------
    prob : RobustTracking
    formulation : str
        ``"reach"`` (the paper's Problem 3), ``"reach-linear"``, ``"naive"``, ``"tube"``
        (Problem 2), or ``"exact"``; see :func:`available_formulations` for the pairs.
    solver : str
        ``"ipopt"`` or ``"highs"``.
    **options
        Passed to the implementation; unknown options are errors. IPOPT formulations:
        see :class:`IpoptStep`.

    Notes
    -----
    The controller keeps the previous nominal controls (the warm start and the fallback)
    and the previous applied control (the tube linearization point); :meth:`reset`
    forgets them. ``solve`` never raises for an infeasible step: it returns a
    :class:`StepResult` with status ``INFEASIBLE`` or ``FALLBACK`` and the fallback
    (:func:`fallback_controls`) applied.
    """

    def __init__(self, prob: RobustTracking, formulation: str = "reach", solver: str = "ipopt", **options: Any) -> None:
        if not isinstance(prob, RobustTracking):
            raise TypeError(f"`prob` must be a RobustTracking; got {type(prob).__name__}.")
        key = (formulation, solver)
        if key not in FORMULATIONS:
            _load_plugins()
        if key not in FORMULATIONS:
            pairs = ", ".join(f"({f!r}, {s!r})" for f, s in sorted(FORMULATIONS))
            raise ValidationError(
                f"no implementation of formulation={formulation!r} with solver={solver!r}; "
                f"the allowed (formulation, solver) pairs are: {pairs}."
            )
        self._prob = prob
        self._impl = FORMULATIONS[key](prob, **options)
        self.reset()

    @property
    def prob(self) -> RobustTracking:
        """The problem being controlled."""
        return self._prob

    @property
    def formulation(self) -> str:
        """The formulation name."""
        return self._impl.formulation

    @property
    def solver(self) -> str:
        """The solver name."""
        return self._impl.solver

    @property
    def implementation(self) -> StepSolver:
        """The registered step solver doing the work."""
        return self._impl

    def __repr__(self) -> str:
        return f"MPC(formulation={self.formulation!r}, solver={self.solver!r}, prob={self._prob!r})"

    def reset(self) -> None:
        """Forget the warm start, the previous nominal controls and the previous applied control."""
        self._k = 0
        self._previous: FloatArray | None = None
        self._u_prev = np.zeros(self._prob.control_dim)
        self._impl.reset()

    def solve(self, x: ArrayLike, refs: ArrayLike) -> StepResult:
        """Solve one step and remember its solution for the next.

        Parameters
        ----------
        x : array_like, shape ``(n_x,)``
            The current state ``x_k``.
        refs : array_like, shape ``(N + 1, n_x)``
            The references ``r_k..r_{k+N}``.

        Returns
        -------
        StepResult
        """
        xv = self._prob.check_state(x)
        rv = self._prob.check_refs(refs)
        guess = None if self._previous is None else shift_controls(self._previous)
        ctx = StepContext(self._k, self._previous, guess, self._u_prev.copy())
        result = self._impl.solve(xv, rv, ctx)
        self._k += 1
        self._previous = np.array(result.u_nominal)
        self._u_prev = np.array(result.u)
        return result


# ====================================================================== IPOPT
# IPOPT return statuses (CasADi's ``stats()["return_status"]``) that mean "converged".
_IPOPT_CONVERGED = frozenset({"Solve_Succeeded", "Solved_To_Acceptable_Level"})
_IPOPT_INFEASIBLE = frozenset({"Infeasible_Problem_Detected"})

_IPOPT_DEFAULTS: dict[str, Any] = {
    "print_level": 0,
    "sb": "yes",
    # IPOPT's gradient-based scaling evaluates the Jacobian once more per solve only to
    # find that no gradient exceeds 100 on the shipped models (then it scales by 1):
    # measured 7-8% of a reach step
    "nlp_scaling_method": "none",
    # the re-check is at 1e-7; leave IPOPT's own feasibility far below it
    "constr_viol_tol": 1e-9,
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


@dataclass
class PreparedStep:
    """The numbers one IPOPT step needs beyond ``x`` and ``refs`` (built by a formulation).

    Attributes
    ----------
    controls : Box or None
        Bounds on every nominal control ``û_i``; None when the set is empty.
    ubg : ndarray, shape ``(m,)``
        Upper bounds of the constraint expressions (lower bounds are ``-inf``).
    q : ndarray
        Values of the formulation's extra parameters (empty for most).
    set_time : float
        Seconds spent computing sets for this step.
    infeasible : str or None
        Why the step is infeasible before solving (status INFEASIBLE, fallback applied).
    failed : str or None
        Why the step problem could not be formed (status FALLBACK, fallback applied),
        e.g. no stabilizing tube gain.
    data : dict
        Formulation-specific values (the tube's K and Z_k, ...).
    """

    controls: Box | None
    ubg: FloatArray
    q: FloatArray
    set_time: float = 0.0
    infeasible: str | None = None
    failed: str | None = None
    data: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class Check:
    """A numpy re-check of a candidate ``û``: worst violation (``<= tol`` passes), sets, details."""

    violation: float
    sets: tuple[Any, ...]
    info: dict[str, Any]
    set_time: float = 0.0


# CasADi's symbolic expressions are not thread-safe (reference counts of shared SX nodes),
# nor is IPOPT's MUMPS: controllers built and freed in two threads of one process crashed
# the interpreter (a Dask worker with two threads, in ``mtimes`` and in ``Function``).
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


def _rollout(dyn: Any, x: FloatArray, u: FloatArray) -> FloatArray:
    """``dyn.rollout(x, u)`` for trusted ``x`` ``(n_x,)`` and ``u`` ``(N, n_u)``, shape ``(N + 1, n_x)``.

    :meth:`NNDM._rollout`: the same arithmetic without the input validation, which cost
    0.08 ms of a 2 ms step; the controllers call it on numbers they validated or made.
    """
    return np.asarray(dyn._rollout(x[None], u[None])[0])


class _BufferedFunction:
    """A CasADi ``Function`` evaluated through its ``FunctionBuffer`` on preallocated arrays.

    Every input and the named outputs live in float64 arrays the buffer points at, so a
    call converts nothing: a keyword call of the reach NLP spent 0.1-0.15 ms a step turning
    numpy arrays into ``DM`` and back (measured, shipped pendulum, N = 1). Write the inputs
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


class IpoptStep(StepSolver):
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
        IPOPT iteration limit (default 50). Converging steps take 1-15 iterations; one
        stalled at a ReLU kink runs into the limit (reach, N = 1: 0.5 ms an iteration on a
        random 3-state model with three hidden layers of 24) and is finished by the polish.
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
        check_tol: float = 1e-7,
        polish: bool = True,
        ipopt: dict[str, Any] | None = None,
        **unknown: Any,
    ) -> None:
        import casadi as ca

        if unknown:
            raise TypeError(
                f"the ({self.formulation!r}, {self.solver!r}) formulation got unexpected option(s) "
                f"{', '.join(sorted(unknown))}; its options are {', '.join(self.options)}."
            )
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
        N, nx, nu = prob.horizon, prob.state_dim, prob.control_dim
        Sym = getattr(ca, self.symbolic)
        u = Sym.sym("u", N * nu)
        x = Sym.sym("x", nx)
        r = Sym.sym("r", (N + 1) * nx)
        q = Sym.sym("q", self._n_extra())
        us = [u[i * nu : (i + 1) * nu] for i in range(N)]
        refs = [r[i * nx : (i + 1) * nx] for i in range(N + 1)]
        from milpreach.control.ipopt.casadi_crown import nominal_rollout_sx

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
        # one more reverse sweep of the whole graph (measured 0.35 ms on a 30k-node graph;
        # the pendulum's reach NLP has 30k).
        opts: dict[str, Any] = {"print_time": False, "calc_lam_p": False}
        ipopt_opts = {**_IPOPT_DEFAULTS, "max_iter": self.max_iter}
        if warm_start:
            # Restart from the previous primal-dual point, close to the bounds it ended at,
            # with the barrier at its final value (measured, shipped models, N = 1: mean
            # 1.1 iterations per step on the pendulum, 1.3 on the car, against 2.2 and 3.1
            # with L-BFGS and mu_init = 1e-3; cold first steps 1-7 iterations).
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
        self._call: _BufferedFunction | None = None  # made on first solve (and after unpickling)
        self._lam_x: FloatArray | None = None
        self._lam_g: FloatArray | None = None
        self._qp: Any = None  # the polish's HiGHS instance, made on first use

    # ------------------------------------------------------------------ formulation hooks
    def _n_extra(self) -> int:
        """Number of extra parameters ``q`` (per-step numbers in the constraints)."""
        return 0

    @abstractmethod
    def _constraints(self, x: Any, us: list[Any], xs: list[Any], q: Any) -> Any:
        """The constraint expressions ``g`` (a column of the class's ``symbolic`` kind), imposed as ``g <= ubg``."""

    @abstractmethod
    def _prepare(self, x: FloatArray, refs: FloatArray, context: StepContext) -> PreparedStep:
        """Per-step numbers: control bounds, ``ubg``, ``q`` and any sets."""

    @abstractmethod
    def _check(self, x: FloatArray, u: FloatArray, prep: PreparedStep) -> Check:
        """Re-check candidate controls ``u`` ``(N, n_u)`` in numpy against the formulation."""

    def _polish_rows(self, piece: AffinePiece, prep: PreparedStep) -> tuple[FloatArray, FloatArray] | None:
        """The formulation's constraints as ``A û <= b`` on an activation region (None: box only).

        Used by the polish (:func:`polish_piecewise`); constraints left out are enforced by
        the re-check, which rejects a polished point that breaks them.
        """
        return None

    def _applied(self, x: FloatArray, u: FloatArray, xs: FloatArray, prep: PreparedStep) -> FloatArray:
        """The control applied at ``x`` given the nominal solution (default: ``û_0``)."""
        return np.array(u[0])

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
        prob = self.prob
        N, nu = prob.horizon, prob.control_dim
        prep = self._prepare(x, refs, context)
        if prep.failed is not None:
            return self._fallback(x, refs, context, prep, StepStatus.FALLBACK, {"reason": prep.failed}, 0.0)
        if prep.controls is None or prep.infeasible is not None:
            reason = prep.infeasible or "the control constraint set is empty"
            return self._fallback(x, refs, context, prep, StepStatus.INFEASIBLE, {"reason": reason}, 0.0)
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
            solve_time = time.perf_counter() - t0
            failure = {"reason": f"CasADi/IPOPT raised: {exc}", "return_status": "exception"}
            return self._fallback(x, refs, context, prep, StepStatus.FALLBACK, failure, solve_time)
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
        info.update(check.info)
        info["violation"] = check.violation
        info["verified"] = bool(check.violation <= self.check_tol)
        if not info["verified"]:
            status = StepStatus.INFEASIBLE if ret in _IPOPT_INFEASIBLE else StepStatus.FALLBACK
            info["reason"] = (
                f"IPOPT returned {ret} with constraint violation {check.violation:.3g} "
                f"(re-check tolerance {self.check_tol:g})"
            )
            info["rejected_u_nominal"] = u
            return self._fallback(x, refs, context, prep, status, info, solve_time)
        self._lam_x, self._lam_g = sol["lam_x"], sol["lam_g"]
        status = StepStatus.LOCAL if stationary else StepStatus.FEASIBLE
        xs = _rollout(prob.dyn, x, u)
        return StepResult(
            u=self._applied(x, u, xs, prep),
            u_nominal=u,
            x_nominal=xs,
            cost=prob.objective(xs, u, refs),
            status=status,
            sets=check.sets,
            set_time=prep.set_time + check.set_time,
            solve_time=solve_time,
            formulation=self.formulation,
            solver=self.solver,
            info=info,
        )

    def _polished(
        self,
        x: FloatArray,
        refs: FloatArray,
        u: FloatArray,
        start: FloatArray,
        check: Check,
        box: Box,
        prep: PreparedStep,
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

        before = self.prob.objective(_rollout(self.prob.dyn, x, u), u, refs)
        if self._qp is None:
            self._qp = _qp_highs()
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
            obj = self.prob.objective(_rollout(self.prob.dyn, x, cand), cand, refs)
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

    def _fallback(
        self,
        x: FloatArray,
        refs: FloatArray,
        context: StepContext,
        prep: PreparedStep,
        status: StepStatus,
        info: dict[str, Any],
        solve_time: float,
    ) -> StepResult:
        """Apply :func:`fallback_controls` and report it, re-checked like any solution.

        The sequence is clipped to the formulation's control set when it is not empty
        (``U ⊖ W`` for reach, ``U`` for naive, ``U ⊖ K Z ⊖ W`` for tube), else to ``U ⊖ W``
        or ``U``. ``info["fallback_violation"]`` says how far it is from feasible.
        """
        prob = self.prob
        name, u = fallback_controls(prob, context.previous, prep.controls)
        check = self._check(x, u, prep)
        info = {**info, "fallback_violation": check.violation, **{f"fallback_{k}": v for k, v in check.info.items()}}
        xs = _rollout(prob.dyn, x, u)
        return StepResult(
            u=self._applied(x, u, xs, prep),
            u_nominal=u,
            x_nominal=xs,
            cost=prob.objective(xs, u, refs),
            status=status,
            sets=check.sets,
            set_time=prep.set_time + check.set_time,
            solve_time=solve_time,
            formulation=self.formulation,
            solver=self.solver,
            fallback=name,
            info=info,
        )


# ====================================================================== polish at a kink
@dataclass(frozen=True, eq=False)
class AffinePiece:
    r"""The nominal rollout on one activation region: affine in the stacked controls ``û``.

    On the region ``{û : A û <= b}`` (every hidden neuron of every step keeps its sign),
    :math:`\hat x_i = F_i \hat u + f_i` exactly.

    Attributes
    ----------
    F : ndarray, shape ``(N + 1, n_x, N n_u)``
    f : ndarray, shape ``(N + 1, n_x)``
    A : ndarray, shape ``(m, N n_u)``
    b : ndarray, shape ``(m,)``
        One row per hidden neuron and step: ``z <= 0`` for an inactive neuron, ``-z <= 0``
        for an active one (``z`` its pre-activation, affine in ``û``).
    active : ndarray of bool, shape ``(m,)``
        The pattern the piece was built for.
    """

    F: FloatArray
    f: FloatArray
    A: FloatArray
    b: FloatArray
    active: FloatArray


def affine_piece(prob: RobustTracking, x: FloatArray, u: FloatArray, active: FloatArray | None = None) -> AffinePiece:
    """The :class:`AffinePiece` of the rollout from ``x`` ``(n_x,)`` at controls ``u`` ``(N, n_u)``.

    ``active`` (bool, one entry per hidden neuron and step, step-major) forces a pattern;
    by default it is the pattern at ``u`` (a neuron at exactly 0 counts as inactive, as in
    :meth:`ReLUNetwork.jacobian`).
    """
    dyn = prob.dyn
    net, dt = dyn.net, dyn.dt
    N, nu = u.shape
    nx, n = prob.state_dim, u.size
    F = np.zeros((N + 1, nx, n))
    f = np.zeros((N + 1, nx))
    f[0] = x
    rows_A: list[FloatArray] = []
    rows_b: list[FloatArray] = []
    pattern: list[FloatArray] = []
    start = 0
    value = np.asarray(x, dtype=np.float64)
    for i in range(N):
        Az = np.zeros((nx + nu, n))
        Az[:nx] = F[i]
        Az[nx:, i * nu : (i + 1) * nu] = np.eye(nu)
        az = np.concatenate([f[i], np.zeros(nu)])
        z = np.concatenate([value, u[i]])
        for j, (W, bias) in enumerate(zip(net.weights, net.biases, strict=True)):
            Az, az, z = W @ Az, W @ az + bias, W @ z + bias
            if j == net.n_layers - 1:
                break
            width = W.shape[0]
            on = (z > 0) if active is None else np.asarray(active[start : start + width], dtype=bool)
            start += width
            sign = np.where(on, -1.0, 1.0)
            rows_A.append(sign[:, None] * Az)
            rows_b.append(-sign * az)
            pattern.append(on)
            Az, az, z = Az * on[:, None], az * on, z * on
        F[i + 1] = F[i] + dt * Az
        f[i + 1] = f[i] + dt * az
        value = f[i + 1] + F[i + 1] @ u.reshape(-1)
    if not rows_A:  # an affine network: one region, no faces
        return AffinePiece(F, f, np.zeros((0, n)), np.zeros(0), np.zeros(0, dtype=bool))
    return AffinePiece(F, f, np.concatenate(rows_A), np.concatenate(rows_b), np.concatenate(pattern))


def _piece_cost(prob: RobustTracking, piece: AffinePiece, refs: FloatArray) -> tuple[FloatArray, FloatArray, float]:
    """``(H, g, c)`` with the step objective ``û' H û + g' û + c`` on ``piece`` (H symmetric PSD)."""
    N, nu = prob.horizon, prob.control_dim
    n = N * nu
    H = np.kron(np.eye(N), prob.R)
    g = np.zeros(n)
    c = 0.0
    for i in range(N + 1):
        M = prob.Qf if i == N else prob.Q
        F, e = piece.F[i], piece.f[i] - refs[i]
        H += F.T @ M @ F
        g += 2.0 * F.T @ M @ e
        c += float(e @ M @ e)
    return (H + H.T) / 2.0, g, c


#: Iteration limit of HiGHS's QP solver in the polish. HiGHS 1.16 can cycle on tiny,
#: strictly convex QPs (``tests/data/highs_qp_cycles.npz``: 2 variables, 52 rows, no end
#: in 20 minutes, at every tolerance); converging polish QPs take a few dozen iterations.
QP_ITERATION_LIMIT = 1000


def _qp_highs() -> Any:
    """A silent HiGHS instance for the polish QPs."""
    from milpreach.solvers.highs import new_highs

    h = new_highs()
    h.setOptionValue("primal_feasibility_tolerance", 1e-10)
    h.setOptionValue("dual_feasibility_tolerance", 1e-10)
    return h


def _solve_qp_clarabel(
    H: FloatArray, g: FloatArray, lo: FloatArray, hi: FloatArray, A: FloatArray, b: FloatArray
) -> tuple[FloatArray, FloatArray] | None:
    """The polish QP by Clarabel: ``(u, row multipliers >= 0)`` or None."""
    from milpreach.core.errors import MissingDependencyError
    from milpreach.solvers.qp import clarabel_dense_qp

    try:
        _, x, lam = clarabel_dense_qp(H, g, lo, hi, A, b)
    except MissingDependencyError:
        return None
    if x is None or lam is None:
        return None
    lam = np.maximum(lam, 0.0)
    # an interior-point method leaves ~1e-8 on inactive rows; the polish reads a multiplier
    # as a pressed region face, so only rows that hold (to 1e-7) keep theirs
    lam[A @ x < b - 1e-7 * (1.0 + np.abs(b))] = 0.0
    return x, lam


def _solve_qp(
    h: Any, H: FloatArray, g: FloatArray, lo: FloatArray, hi: FloatArray, A: FloatArray, b: FloatArray
) -> tuple[FloatArray, FloatArray] | None:
    """``min u'Hu + g'u`` s.t. ``lo <= u <= hi``, ``A u <= b`` on HiGHS ``h``: ``(u, row multipliers >= 0)`` or None."""
    from milpreach.solvers.highs import solve_dense_qp

    _, u, lam = solve_dense_qp(h, H, g, lo, hi, A, b, iteration_limit=QP_ITERATION_LIMIT)
    if u is None or lam is None:
        # HiGHS's QP solver cycled (QP_ITERATION_LIMIT) or failed: an interior-point solver
        # answers the same convex QP
        return _solve_qp_clarabel(H, g, lo, hi, A, b)
    return u, lam


def polish_piecewise(
    prob: RobustTracking,
    x: FloatArray,
    refs: FloatArray,
    u: FloatArray,
    box: Box,
    rows: Callable[[AffinePiece], tuple[FloatArray, FloatArray]] | None = None,
    max_pieces: int = 12,
    highs: Any = None,
) -> tuple[FloatArray, float, int, bool]:
    r"""Descend the step objective over activation regions, from ``u`` ``(N, n_u)``.

    On one activation region the rollout is affine and the objective a convex quadratic
    (:func:`affine_piece`), so its minimum over ``box`` ∩ region ∩ ``rows`` is a QP
    (HiGHS). When that minimum presses on a region face (a neuron at its kink), the
    neuron with the largest multiplier is flipped and the neighbouring region solved,
    while the objective decreases. IPOPT stalls at such kinks (the gradient jumps there:
    100 iterations at a dual infeasibility of 1e-3); this finishes the job.

    Parameters
    ----------
    rows : callable, optional
        ``rows(piece) -> (A, b)``: the formulation's constraints, affine in ``û`` on the
        piece (e.g. ``H x̂_i <= h``). None: the box only.
    max_pieces : int
        At most this many QPs.
    highs : highspy.Highs, optional
        The instance to solve the QPs on (reused across calls by the controllers).

    Returns
    -------
    u : ndarray, shape ``(N, n_u)``
        The best controls found (``u`` itself when nothing improved).
    objective : float
    pieces : int
        QPs solved.
    stationary : bool
        True when the last QP's region faces held no multiplier: the point is a local
        minimum of the objective over the constraints (not only of one piece).
    """
    N, nu = u.shape
    lo, hi = np.tile(box.lower, N), np.tile(box.upper, N)
    best = np.array(u, dtype=np.float64)
    best_obj = prob.objective(prob.dyn.rollout(x, best), best, refs)
    active = affine_piece(prob, x, best).active
    h = _qp_highs() if highs is None else highs
    for count in range(1, max_pieces + 1):
        piece = affine_piece(prob, x, best, active)
        H, g, _ = _piece_cost(prob, piece, refs)
        A, b = piece.A, piece.b
        if rows is not None:
            A_f, b_f = rows(piece)
            A, b = np.concatenate([A, A_f]), np.concatenate([b, b_f])
        out = _solve_qp(h, H, g, lo, hi, A, b)
        if out is None:
            return best, best_obj, count, False
        cand, lam = out
        cand = cand.reshape(N, nu)
        obj = prob.objective(prob.dyn.rollout(x, cand), cand, refs)
        improved = obj < best_obj - 1e-13 * (1.0 + abs(best_obj))
        if improved:
            best, best_obj = cand, obj
        faces = lam[: piece.A.shape[0]]
        j = int(np.argmax(faces)) if faces.size else -1
        scale = 1e-9 * (1.0 + float(np.abs(g).max()))
        if j < 0 or faces[j] <= scale:
            return best, best_obj, count, True
        if not improved and count > 1:
            # the neighbour gives nothing either: the point on the face is a kink minimum
            return best, best_obj, count, True
        active = active.copy()
        active[j] = not active[j]
    return best, best_obj, max_pieces, False


def kink_probe(
    prob: RobustTracking,
    x: FloatArray,
    refs: FloatArray,
    u: FloatArray,
    box: Box,
    objective: float | None = None,
    reach: float = 5e-3,
    nearest: int = 2,
) -> FloatArray | None:
    r"""A point just across a nearby ReLU kink where the step objective is lower than at ``u``, or None.

    IPOPT can converge to the minimum of one activation region lying a hair from a kink
    (measured on the car at eps = 0.001: 6 of 400 steps, 1e-6 to 1e-4 above the optimum,
    the nearest kink 0.001-0.033 away in a control range of 10): stationary there, yet the
    neighbouring region goes lower. For the ``nearest`` region faces within ``reach`` times the widest control range
    of ``u`` (:func:`affine_piece`), the objective is evaluated 2 and 10 times the face's
    distance across it; the best probe below the objective at ``u`` is returned, for
    :func:`polish_piecewise` to descend from.

    Parameters
    ----------
    u : ndarray, shape ``(N, n_u)``
    box : Box
        Bounds of every control (the probes are clipped to it).
    objective : float, optional
        The step objective at ``u``, when known (computed otherwise).
    reach, nearest : float, int
        Which faces are probed.
    """
    N, nu = u.shape
    flat = u.reshape(-1)
    piece = affine_piece(prob, x, u)
    norms = np.sqrt(np.einsum("ij,ij->i", piece.A, piece.A))
    slack = piece.b - piece.A @ flat
    # faces within reach: slack <= limit * norm (a neuron constant in û has no face)
    limit = reach * float(np.max(box.upper - box.lower))
    near = np.flatnonzero((slack <= limit * norms) & (norms > 0) & (slack >= 0))
    if near.size == 0:
        return None
    lo, hi = np.tile(box.lower, N), np.tile(box.upper, N)
    dist = slack[near] / norms[near]
    faces = near[np.argsort(dist)[:nearest]]
    dist = slack[faces] / norms[faces]
    steps = np.array([2.0, 10.0])
    probes = np.concatenate(
        [flat + (steps[:, None] * d + 1e-9) * (piece.A[j] / norms[j]) for j, d in zip(faces, dist, strict=True)]
    )
    probes = np.clip(probes, lo, hi).reshape(-1, N, nu)
    # the nominal rollout of every probe at once (NNDM.rollout's own loop, unvalidated)
    dyn = prob.dyn
    xs = np.empty((probes.shape[0], N + 1, x.shape[0]))
    xs[:, 0] = x
    for i in range(N):
        xs[:, i + 1] = xs[:, i] + dyn.dt * dyn.net.forward(np.concatenate([xs[:, i], probes[:, i]], axis=1))
    e = xs - refs
    cost = (
        np.einsum("kij,jl,kil->k", e[:, :N], prob.Q, e[:, :N])
        + np.einsum("kij,jl,kil->k", probes, prob.R, probes)
        + np.einsum("kj,jl,kl->k", e[:, N], prob.Qf, e[:, N])
    )
    here = prob.objective(prob.dyn.rollout(x, u), u, refs) if objective is None else objective
    best = int(np.argmin(cost))
    if not cost[best] < here - 1e-13 * (1.0 + abs(here)):
        return None
    return np.asarray(probes[best], dtype=np.float64)


def state_rows_on_piece(
    blocks: list[tuple[Any, int]], piece: AffinePiece, ubg: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """The rows ``H x̂_i <= ubg`` of every block as ``A û <= b`` on ``piece`` (naive and tube)."""
    A = np.concatenate([P.H @ piece.F[i] for P, i in blocks])
    offset = np.concatenate([P.H @ piece.f[i] for P, i in blocks])
    return A, ubg - offset


def _n_state_rows(prob: RobustTracking) -> int:
    return sum(P.n_constraints for P, _ in state_constraint_blocks(prob))


def state_violation(prob: RobustTracking, xs: FloatArray, shrink: list[FloatArray] | None = None) -> float:
    """Worst ``H x̂_i - (h - shrink)`` over :func:`state_constraint_blocks` (``<= 0`` inside)."""
    worst = -np.inf
    for b, (P, i) in enumerate(state_constraint_blocks(prob)):
        h = P.h if shrink is None else P.h - shrink[b]
        worst = max(worst, float(np.max(P.H @ xs[i] - h)))
    return worst


def bounds_violation(u: FloatArray, box: Box | None) -> float:
    """Worst excursion of the rows of ``u`` ``(N, n_u)`` outside ``box`` (``<= 0`` inside; inf for no box)."""
    if box is None:
        return np.inf
    return float(max(np.max(box.lower - u), np.max(u - box.upper)))


@register("reach", "ipopt")
class ReachIpopt(IpoptStep):
    r"""The paper's Problem 3 by IPOPT: :math:`R_i(x_k, \hat u) \subseteq X`, :math:`\hat u_i \in U \ominus W`.

    .. math::
        \min_{\hat u}\ \text{(Problem 3 cost on } \hat x = \text{NNDM rollout)}
        \quad\text{s.t.}\quad H_+ \overline R_i + H_- \underline R_i \le h\ (i = 1..N),
        \quad \hat u_i \in U \ominus W

    with ``R_i`` the recursion boxes (Theorem 1 + Corollary 1) over ``[û ± eps]`` built as
    CasADi expressions (:mod:`milpreach.control.ipopt.casadi_crown`); ``X_f`` adds its rows at
    ``i = N``. After each solve the boxes are recomputed with numpy ``reach`` at the
    solution: ``info["casadi_numpy_gap"]`` (expected <= 1e-9) and ``info["violation"]``
    (the worst ``H_+ \overline R + H_- \underline R - h``) are recorded, and a solution
    whose violation exceeds ``check_tol`` is not applied.

    The NLP is a CasADi ``MX`` graph (matrix operations): against the scalar ``SX`` graph
    in the same closed loops (shipped models, same answers to 1e-13), a step takes 0.7-0.8x
    the time at N = 1 and 0.4-0.5x at N = 3, and the controller builds 3-20x faster.
    """

    symbolic = "MX"

    def _constraints(self, x: Any, us: list[Any], xs: list[Any], q: Any) -> Any:
        import casadi as ca

        from milpreach.control.ipopt.casadi_crown import reach_function

        prob = self.prob
        self._reach_fn = reach_function(prob.dyn, prob.horizon, prob.eps, symbolic="MX")
        self._reach_call: _BufferedFunction | None = None  # the re-check's, made on first use
        # Inlined (always_inline): the Jacobian of a call node re-evaluates the boxes inside
        # its derivative function; inlined, one graph computes them once for g and its
        # Jacobian (measured: nlp_jac_g 0.5x on the pendulum, 0.6-0.7x on the car)
        lower, upper = self._reach_fn.call([x, ca.vertcat(*us)], True, False)
        rows = []
        for P, i in self.blocks:
            Hp, Hn = ca.DM(np.maximum(P.H, 0.0)), ca.DM(np.minimum(P.H, 0.0))
            rows.append(ca.mtimes(Hp, upper[:, i - 1]) + ca.mtimes(Hn, lower[:, i - 1]))
        return ca.vertcat(*rows)

    def _prepare(self, x: FloatArray, refs: FloatArray, context: StepContext) -> PreparedStep:
        return PreparedStep(self.tight_controls, self.h, np.zeros(0))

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

    def _check(self, x: FloatArray, u: FloatArray, prep: PreparedStep) -> Check:
        prob = self.prob
        t0 = time.perf_counter()
        # reach(..., method="recursion") without re-validating numbers already checked
        eps = prob.eps
        controls = [Box._trusted(row - eps, row + eps) for row in u]
        boxes = reach_boxes(prob.dyn, Box._trusted(x, x), controls, method="recursion").boxes
        set_time = time.perf_counter() - t0
        lo = np.stack([b.lower for b in boxes])
        hi = np.stack([b.upper for b in boxes])
        c_lo, c_hi = self._casadi_boxes(x, u)
        gap = float(max(np.abs(c_lo - lo).max(), np.abs(c_hi - hi).max()))
        scale = 1.0 + float(max(np.abs(lo).max(), np.abs(hi).max()))
        worst = bounds_violation(u, prep.controls)
        for P, i in self.blocks:
            worst = max(worst, float(box_in_polytope_violation(P, lo[i - 1], hi[i - 1]).max()))
        # The violation is measured on the numpy boxes; the gap says whether IPOPT saw them.
        info = {"casadi_numpy_gap": gap, "casadi_matches_numpy": gap <= 1e-9 * scale}
        return Check(worst, tuple(boxes), info, set_time)


@register("reach-linear", "ipopt")
class ReachLinearIpopt(IpoptStep):
    r"""``reach-linear`` by IPOPT: the affine constraints ``G û <= g`` of :func:`reach_linear_constraints`.

    The recursion's relaxations are fixed over the whole control range ``U`` at ``x_k``, so
    ``R_i`` is affine in ``û`` (:func:`milpreach.control.problem.reach_linear_bounds`);
    ``G`` enters the NLP as a parameter, so one ``nlpsol`` serves every step. The cost
    is Problem 3's on the NNDM rollout; ``û_i ∈ U ⊖ W``.
    """

    def _n_extra(self) -> int:
        return _n_state_rows(self.prob) * self.prob.horizon * self.prob.control_dim

    def _constraints(self, x: Any, us: list[Any], xs: list[Any], q: Any) -> Any:
        import casadi as ca

        m, n = _n_state_rows(self.prob), self.prob.horizon * self.prob.control_dim
        # q holds G row-major; CasADi reshapes column-major, hence the transpose
        G = ca.reshape(q, n, m).T
        return ca.mtimes(G, ca.vertcat(*us))

    def _prepare(self, x: FloatArray, refs: FloatArray, context: StepContext) -> PreparedStep:
        t0 = time.perf_counter()
        G, g = reach_linear_constraints(self.prob, x)
        lin = reach_linear_bounds(self.prob, x)
        set_time = time.perf_counter() - t0
        data = {"G": G, "g": g, "lin": lin}
        return PreparedStep(self.tight_controls, g, G.reshape(-1), set_time, data=data)

    def _polish_rows(self, piece: AffinePiece, prep: PreparedStep) -> tuple[FloatArray, FloatArray] | None:
        return prep.data["G"], prep.data["g"]

    def _check(self, x: FloatArray, u: FloatArray, prep: PreparedStep) -> Check:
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

    def _prepare(self, x: FloatArray, refs: FloatArray, context: StepContext) -> PreparedStep:
        return PreparedStep(self.prob.U, self.h, np.zeros(0))

    def _polish_rows(self, piece: AffinePiece, prep: PreparedStep) -> tuple[FloatArray, FloatArray] | None:
        return state_rows_on_piece(self.blocks, piece, prep.ubg)

    def _check(self, x: FloatArray, u: FloatArray, prep: PreparedStep) -> Check:
        xs = _rollout(self.prob.dyn, x, u)
        worst = max(state_violation(self.prob, xs), bounds_violation(u, prep.controls))
        return Check(worst, (), {})
