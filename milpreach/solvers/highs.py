r"""HiGHS: MILP and LP solves of a :class:`~milpreach.milp.model.MILPModel`, and MIQP by outer approximation.

A :class:`HighsSolver` builds the HiGHS model once and re-solves it with new objectives
and column bounds; :func:`solve_miqp_oa` adds tangent cuts to one such model until the
quadratic objective's upper and lower bounds meet.
"""

from __future__ import annotations

import math
import os
import sys
import time
from collections.abc import Mapping
from dataclasses import replace
from types import MappingProxyType
from typing import TYPE_CHECKING, Any

import highspy
import numpy as np
import scipy.sparse as sp
from numpy.typing import ArrayLike, NDArray

from milpreach.core import tolerances as tol
from milpreach.core.errors import ShapeError, SolverError, ValidationError
from milpreach.core.validation import FloatArray, check_nonneg_float, check_positive_float, check_positive_int
from milpreach.milp.model import MILPModel
from milpreach.milp.result import MILPResult, Sense, relative_gap
from milpreach.milp.status import SolveStatus, from_highs

if TYPE_CHECKING:  # pragma: no cover
    from milpreach.solvers.bnb import Branching, Heuristic

__all__ = [
    "HighsSolver",
    "QuadraticFactor",
    "factor_quadratic",
    "new_highs",
    "solve_dense_qp",
    "solve_milp",
    "solve_miqp",
    "solve_miqp_oa",
    "solve_qp",
]

_INF = highspy.kHighsInf

#: LPs that ``method="auto"`` spends in milpreach's branch and bound before handing the
#: MILP to HiGHS's MIP solver: small encodings close well within it and faster than a MIP
#: solve; larger ones are better served by HiGHS's cuts and heuristics.
AUTO_BNB_NODES = 400


_banner_done = False


def _silent_first_highs() -> highspy.Highs:
    """The first ``Highs()`` of a process prints HiGHS's banner to fd 1 before any option can
    be set; build that one with fd 1 pointed at /dev/null (later ones print nothing)."""
    global _banner_done
    sys.stdout.flush()
    saved = os.dup(1)
    try:
        with open(os.devnull, "w") as null:
            os.dup2(null.fileno(), 1)
            h = highspy.Highs()
    finally:
        os.dup2(saved, 1)
        os.close(saved)
    _banner_done = True
    return h


#: HiGHS options of every MILP whose solutions are re-simulated (exact reach, adversaries,
#: MPC masters): see :data:`milpreach.core.tolerances.MILP_FEASIBILITY`.
EXACT_MILP_OPTIONS: Mapping[str, Any] = MappingProxyType(
    {"mip_feasibility_tolerance": tol.MILP_FEASIBILITY, "primal_feasibility_tolerance": tol.MILP_FEASIBILITY}
)


def new_qp_highs() -> highspy.Highs:
    """A silent HiGHS instance for small dense QPs, at :data:`~milpreach.core.tolerances.QP_FEASIBILITY`."""
    h = new_highs()
    h.setOptionValue("primal_feasibility_tolerance", tol.QP_FEASIBILITY)
    h.setOptionValue("dual_feasibility_tolerance", tol.QP_FEASIBILITY)
    return h


def new_highs() -> highspy.Highs:
    """A ``highspy.Highs`` with its output off (and no banner)."""
    try:
        h = highspy.Highs() if _banner_done else _silent_first_highs()
    except OSError:  # no usable fd 1 (embedded interpreters): accept the banner
        h = highspy.Highs()
    h.setOptionValue("output_flag", False)
    return h


def solve_dense_qp(
    h: highspy.Highs,
    H: FloatArray,
    g: FloatArray,
    lo: FloatArray,
    hi: FloatArray,
    A: FloatArray,
    b: FloatArray,
    c: float = 0.0,
    iteration_limit: int | None = None,
) -> tuple[highspy.HighsModelStatus, FloatArray | None, FloatArray | None]:
    r"""A small dense QP on ``h`` (its model replaced): :math:`\min u^\top H u + g^\top u + c`.

    Subject to ``lo <= u <= hi`` and ``A u <= b``, ``H`` symmetric PSD ``(d, d)``, ``A``
    ``(m, d)``. For the controllers' inner QPs, which validate their own data.

    Parameters
    ----------
    iteration_limit : int, optional
        HiGHS's ``qp_iteration_limit``. HiGHS 1.16's active-set QP solver can cycle on tiny
        strictly convex QPs (``tests/data/highs_qp_cycles.npz``: 2 variables, no end in 20
        minutes); callers bound it and answer a non-optimal status some other way.

    Returns
    -------
    status : highspy.HighsModelStatus
    u : ndarray, shape ``(d,)``, or None
        The solution clipped to ``[lo, hi]`` (None unless ``status`` is optimal).
    multipliers : ndarray, shape ``(m,)``, or None
        The rows' Lagrange multipliers, ``>= 0`` on active rows.
    """
    h.clearModel()
    d, m = H.shape[0], A.shape[0]
    M = sp.csr_array(A)
    h.passModel(
        d,
        m,
        int(M.nnz),
        int(highspy.MatrixFormat.kRowwise),
        int(highspy.ObjSense.kMinimize),
        float(c),
        np.ascontiguousarray(g, dtype=np.float64),
        np.ascontiguousarray(lo, dtype=np.float64),
        np.ascontiguousarray(hi, dtype=np.float64),
        np.full(m, -_INF),
        np.ascontiguousarray(b, dtype=np.float64),
        M.indptr.astype(np.int32),
        M.indices.astype(np.int32),
        np.ascontiguousarray(M.data, dtype=np.float64),
        np.zeros(d, dtype=np.int32),
    )
    # HiGHS minimizes c'u + 1/2 u'Qu and takes the lower triangle column-wise: Q = 2H.
    Q = sp.csc_array(np.tril(2.0 * H))
    h.passHessian(
        d,
        int(Q.nnz),
        int(highspy.HessianFormat.kTriangular),
        Q.indptr.astype(np.int32),
        Q.indices.astype(np.int32),
        np.ascontiguousarray(Q.data, dtype=np.float64),
    )
    if iteration_limit is not None:
        h.setOptionValue("qp_iteration_limit", int(iteration_limit))
    h.run()
    status = h.getModelStatus()
    if status != highspy.HighsModelStatus.kOptimal:
        return status, None, None
    sol = h.getSolution()
    u = np.clip(np.array(sol.col_value, dtype=np.float64), lo, hi)
    # HiGHS's row dual of an active upper bound is <= 0 (c - A'y - z = 0): the multiplier is -y.
    lam = -np.array(sol.row_dual, dtype=np.float64) if m else np.zeros(0)
    return status, u, lam


def _apply_options(h: highspy.Highs, options: Mapping[str, Any] | None) -> None:
    """Set raw HiGHS options; an unknown name or a value of the wrong type is an error."""
    for name, value in (options or {}).items():
        status, _ = h.getOptionType(name)
        if status != highspy.HighsStatus.kOk:
            raise ValidationError(
                f"`options` holds {name!r}, which is not a HiGHS option; "
                "see https://ergo-code.github.io/HiGHS/stable/options/definitions/."
            )
        if isinstance(value, (bool, np.bool_)):
            value = bool(value)
        elif isinstance(value, (int, np.integer)):
            value = int(value)
        elif isinstance(value, (float, np.floating)):
            value = float(value)
        if h.setOptionValue(name, value) != highspy.HighsStatus.kOk:
            raise ValidationError(f"HiGHS option {name!r} does not accept the value {value!r}.")


def _check_sense(sense: Any) -> Sense:
    if sense not in ("min", "max"):
        raise ValidationError(f'`sense` must be "min" or "max"; got {sense!r}.')
    return sense  # type: ignore[no-any-return]


class HighsSolver:
    """A HiGHS instance holding one model, built once and re-solved many times.

    Parameters
    ----------
    model : MILPModel
        A MILP or LP, or a continuous QP (its ``P`` is passed to HiGHS as a Hessian).
        A model with both ``P`` and integer columns is refused: HiGHS cannot solve an
        MIQP; use :func:`solve_miqp_oa`.
    options : mapping, optional
        Raw HiGHS options (``{"threads": 1, "presolve": "off", ...}``), validated by name
        and type. ``output_flag`` is off unless set here.

    Notes
    -----
    The model is passed with a single ``passModel`` call from the CSR arrays (row-wise),
    so building costs one copy. :meth:`solve` changes the objective, column bounds and
    integrality in place and re-runs; nothing is rebuilt.

    Integrality reaches HiGHS when a MIP solve needs it: LP solves (``relax=True``, the
    branch and bound's node LPs) drop it from the HiGHS model once and leave it dropped
    until the next MIP solve, so a run of LPs does not toggle it (``changeColsIntegrality``
    costs as much as a small LP re-solve).
    """

    def __init__(self, model: MILPModel, options: Mapping[str, Any] | None = None) -> None:
        if not isinstance(model, MILPModel):
            raise TypeError(f"`model` must be a MILPModel; got {type(model).__name__}.")
        if model.is_quadratic and model.is_mip:
            raise SolverError(
                f"HiGHS cannot solve a mixed-integer QP (the model has {model.n_integer} integer columns and a "
                "quadratic objective); use milpreach.solvers.highs.solve_miqp_oa."
            )
        self._model = model
        self._h = new_highs()
        _apply_options(self._h, options)
        A = model.A
        status = self._h.passModel(
            model.n_cols,
            model.n_rows,
            int(A.nnz),
            int(highspy.MatrixFormat.kRowwise),
            int(highspy.ObjSense.kMinimize),
            float(model.offset),
            np.ascontiguousarray(model.c, dtype=np.float64),
            np.ascontiguousarray(model.col_lower, dtype=np.float64),
            np.ascontiguousarray(model.col_upper, dtype=np.float64),
            np.ascontiguousarray(model.row_lower, dtype=np.float64),
            np.ascontiguousarray(model.row_upper, dtype=np.float64),
            np.ascontiguousarray(A.indptr, dtype=np.int32),
            np.ascontiguousarray(A.indices, dtype=np.int32),
            np.ascontiguousarray(A.data, dtype=np.float64),
            np.ascontiguousarray(model.integrality, dtype=np.int32),
        )
        if status == highspy.HighsStatus.kError:
            raise SolverError(f"HiGHS refused the model ({model!r}) in passModel.")
        self._integrality = np.array(model.integrality, dtype=np.int8)
        self._integral_in_highs = True  # does the HiGHS model hold ``_integrality``, or all columns continuous?
        self._int_cols: NDArray[np.int32] | None = None  # integer columns, int32 (cached: read per solve)
        self._all_cols = np.arange(model.n_cols, dtype=np.int32)
        self._col_lower = np.array(model.col_lower)
        self._col_upper = np.array(model.col_upper)
        self._has_hessian = False
        if model.P is not None:
            self._pass_hessian(model.P)

    # ------------------------------------------------------------------ facts
    @property
    def highs(self) -> highspy.Highs:
        """The underlying ``highspy.Highs`` (for options this class does not wrap), with the
        model's current integrality."""
        self._use_integrality()
        return self._h

    @property
    def model(self) -> MILPModel:
        """The model this solver was built from (columns/rows added later are not in it)."""
        return self._model

    @property
    def n_cols(self) -> int:
        """Current number of columns (including any added with :meth:`add_cols`)."""
        return int(self._h.getNumCol())

    @property
    def n_rows(self) -> int:
        """Current number of rows (including any added with :meth:`add_rows`)."""
        return int(self._h.getNumRow())

    @property
    def col_lower(self) -> FloatArray:
        """Current column lower bounds, a copy."""
        return self._col_lower.copy()

    @property
    def col_upper(self) -> FloatArray:
        """Current column upper bounds, a copy."""
        return self._col_upper.copy()

    @property
    def is_mip(self) -> bool:
        """True when some column is currently integer."""
        return bool(self._integrality.any())

    # ------------------------------------------------------------------ changes
    def _pass_hessian(self, P: sp.csr_array) -> None:
        # HiGHS minimizes c'x + 1/2 x'Qx, so Q = 2P; it takes the lower triangle
        # column-wise, which for symmetric Q is the upper triangle row-wise.
        if self._integrality.any():
            raise SolverError("refusing to pass a Hessian to HiGHS while integer columns are present (no MIQP).")
        Q = sp.triu(2.0 * P, format="csr")
        Q.sort_indices()
        status = self._h.passHessian(
            self.n_cols,
            int(Q.nnz),
            int(highspy.HessianFormat.kTriangular),
            np.ascontiguousarray(Q.indptr, dtype=np.int32),
            np.ascontiguousarray(Q.indices, dtype=np.int32),
            np.ascontiguousarray(Q.data, dtype=np.float64),
        )
        if status == highspy.HighsStatus.kError:
            raise SolverError("HiGHS refused the Hessian (is `P` positive semidefinite?).")
        self._has_hessian = True

    def _index(self, index: ArrayLike | None, what: str) -> NDArray[np.int32]:
        idx = np.arange(self.n_cols) if index is None else np.asarray(index)
        if idx.dtype == bool:
            idx = np.flatnonzero(idx)
        idx = idx.astype(np.int32).reshape(-1)
        if idx.size and (idx.min() < 0 or idx.max() >= self.n_cols):
            raise ValidationError(f"`{what}` indices must lie in [0, {self.n_cols}); got {idx.min()}..{idx.max()}.")
        return idx

    def set_objective(self, c: ArrayLike, offset: float = 0.0, sense: Sense = "min") -> None:
        """Replace the linear objective (all current columns) and its offset."""
        cost = np.asarray(c, dtype=np.float64).reshape(-1)
        if cost.shape != (self.n_cols,):
            raise ShapeError(f"`objective` has shape {cost.shape}; expected ({self.n_cols},).")
        if not np.all(np.isfinite(cost)):
            raise ValidationError("`objective` must be finite.")
        self._h.changeColsCost(cost.size, self._all_cols, cost)
        self._h.changeObjectiveOffset(float(offset))
        s = highspy.ObjSense.kMinimize if _check_sense(sense) == "min" else highspy.ObjSense.kMaximize
        self._h.changeObjectiveSense(s)

    def set_col_bounds(self, index: ArrayLike | None, lower: ArrayLike, upper: ArrayLike) -> None:
        """Change the bounds of the columns ``index`` (all columns when None)."""
        idx = self._index(index, "index")
        lo = np.broadcast_to(np.asarray(lower, dtype=np.float64), idx.shape).copy()
        hi = np.broadcast_to(np.asarray(upper, dtype=np.float64), idx.shape).copy()
        if np.isnan(lo).any() or np.isnan(hi).any() or (lo > hi).any():
            raise ValidationError("column bounds must satisfy lower <= upper and hold no NaN.")
        self._h.changeColsBounds(idx.size, idx, lo, hi)
        self._col_lower[idx] = lo
        self._col_upper[idx] = hi

    def reset_basis(self) -> None:
        """Discard HiGHS's basis and solution: the next LP starts from the slack basis.

        For a new objective the slack basis (every column at the bound its cost prefers) is
        dual feasible, often a shorter way to the optimum than the last LP's basis.
        """
        self._h.clearSolver()

    def reset_col_bounds(self) -> None:
        """Restore the column bounds of the model this solver was built from."""
        n = self._model.n_cols
        self.set_col_bounds(np.arange(n), self._model.col_lower, self._model.col_upper)

    def set_integrality(self, index: ArrayLike | None, integer: ArrayLike) -> None:
        """Make the columns ``index`` integer (True/1) or continuous (False/0)."""
        idx = self._index(index, "index")
        flags = np.broadcast_to(np.asarray(integer).astype(np.int8), idx.shape).copy()
        if self._has_hessian and flags.any():
            raise SolverError("refusing to make columns integer: this HiGHS model has a Hessian (no MIQP).")
        self._integrality[idx] = flags
        self._int_cols = None
        if self._integral_in_highs:
            self._h.changeColsIntegrality(idx.size, idx, flags.astype(np.uint8))

    def _integer_columns(self) -> NDArray[np.int32]:
        """The integer columns (of :attr:`_integrality`), int32; do not modify."""
        if self._int_cols is None:
            self._int_cols = np.flatnonzero(self._integrality).astype(np.int32)
        return self._int_cols

    def _use_integrality(self) -> None:
        """Give the HiGHS model the integrality of :attr:`_integrality` (before a MIP solve)."""
        if not self._integral_in_highs:
            ints = self._integer_columns()
            if ints.size:
                self._h.changeColsIntegrality(ints.size, ints, np.ones(ints.size, dtype=np.uint8))
            self._integral_in_highs = True

    def _use_relaxation(self) -> None:
        """Make every column of the HiGHS model continuous (before LP solves); :attr:`_integrality` is kept."""
        if self._integral_in_highs:
            ints = self._integer_columns()
            if ints.size:
                self._h.changeColsIntegrality(ints.size, ints, np.zeros(ints.size, dtype=np.uint8))
            self._integral_in_highs = False

    def add_cols(
        self,
        lower: ArrayLike,
        upper: ArrayLike,
        cost: ArrayLike | None = None,
        integer: bool = False,
    ) -> NDArray[np.intp]:
        """Append columns (no matrix entries yet); returns their indices."""
        lo = np.atleast_1d(np.asarray(lower, dtype=np.float64))
        hi = np.broadcast_to(np.asarray(upper, dtype=np.float64), lo.shape).copy()
        k = lo.size
        if self._has_hessian:
            raise SolverError("adding columns to a HiGHS model with a Hessian is not supported.")
        start = self.n_cols
        self._h.addVars(k, lo, hi)
        idx = np.arange(start, start + k, dtype=np.int32)
        if cost is not None:
            self._h.changeColsCost(k, idx, np.broadcast_to(np.asarray(cost, dtype=np.float64), (k,)).copy())
        self._col_lower = np.concatenate([self._col_lower, lo])
        self._col_upper = np.concatenate([self._col_upper, hi])
        self._integrality = np.concatenate([self._integrality, np.zeros(k, dtype=np.int8)])
        self._all_cols = np.arange(self.n_cols, dtype=np.int32)
        self._int_cols = None
        if integer:
            self.set_integrality(idx, True)
        return idx.astype(np.intp)

    def add_rows(self, A: Any, lower: ArrayLike, upper: ArrayLike) -> None:
        """Append rows ``lower <= A x <= upper`` (``A`` has the current number of columns)."""
        M = sp.csr_array(A, dtype=np.float64)
        if M.shape[1] != self.n_cols:
            raise ShapeError(f"`A` has {M.shape[1]} columns; expected {self.n_cols}.")
        M.sort_indices()
        k = M.shape[0]
        lo = np.broadcast_to(np.asarray(lower, dtype=np.float64), (k,)).copy()
        hi = np.broadcast_to(np.asarray(upper, dtype=np.float64), (k,)).copy()
        self._h.addRows(
            k,
            lo,
            hi,
            int(M.nnz),
            np.ascontiguousarray(M.indptr[:-1], dtype=np.int32),
            np.ascontiguousarray(M.indices, dtype=np.int32),
            np.ascontiguousarray(M.data, dtype=np.float64),
        )

    # ------------------------------------------------------------------ solve
    def solve(
        self,
        objective: ArrayLike | None = None,
        *,
        sense: Sense = "min",
        offset: float | None = None,
        time_limit: float | None = None,
        mip_rel_gap: float | None = None,
        mip_abs_gap: float | None = None,
        node_limit: int | None = None,
        warm_start: ArrayLike | None = None,
        relax: bool = False,
        method: str = "auto",
        heuristic: Heuristic | None = None,
        branching: Branching | None = None,
    ) -> MILPResult:
        """Solve the current model.

        Parameters
        ----------
        objective : array_like, shape ``(n_cols,)``, optional
            New linear objective (kept for later solves); the current one when None.
        sense : {"min", "max"}
            Applied with ``objective`` (ignored when ``objective`` is None).
        offset : float, optional
            New objective offset (kept); with ``objective`` it defaults to 0.
        time_limit : float, optional
            Seconds (> 0); no limit when None.
        mip_rel_gap, mip_abs_gap : float, optional
            HiGHS's MIP gap tolerances (>= 0); HiGHS defaults (1e-4, 1e-6) when None.
        node_limit : int, optional
            Branch-and-bound node limit (>= 1).
        warm_start : array_like, shape ``(n_cols,)``, optional
            A (preferably feasible) point HiGHS starts its MIP search from.
        relax : bool
            Solve the continuous relaxation (integrality dropped for this solve only).
        method : {"mip", "bnb", "auto"}
            ``"mip"``: HiGHS's MIP solver. ``"bnb"``: milpreach's LP-based branch and bound
            (:func:`~milpreach.solvers.bnb.branch_and_bound`) over this model's HiGHS LPs.
            ``"auto"``: branch and bound for up to :data:`AUTO_BNB_NODES` LPs, then HiGHS's
            MIP warm-started from its incumbent (small ReLU MILPs close in a few LPs, far
            below HiGHS's set-up time per MIP; large ones need HiGHS's cuts).
        heuristic, branching : callable, optional
            A primal heuristic and a branching score for the branch and bound (see
            :func:`~milpreach.solvers.bnb.branch_and_bound`); unused by ``"mip"``.

        Returns
        -------
        MILPResult
            ``basis="incumbent"`` when OPTIMAL, else ``"dual_bound"``.
        """
        if method not in ("mip", "bnb", "auto"):
            raise ValidationError(f"`method` must be 'mip', 'bnb' or 'auto'; got {method!r}.")
        if method != "mip" and self.is_mip and not relax:
            return self._solve_bnb(
                objective,
                sense,
                offset,
                time_limit,
                mip_rel_gap,
                mip_abs_gap,
                node_limit,
                warm_start,
                method,
                heuristic,
                branching,
            )
        h = self._h
        if objective is not None:
            self.set_objective(objective, 0.0 if offset is None else offset, sense)
        elif offset is not None:
            h.changeObjectiveOffset(float(offset))
        tl = _INF if time_limit is None else check_positive_float("time_limit", time_limit)
        h.setOptionValue("time_limit", float(tl))
        h.setOptionValue("mip_rel_gap", 1e-4 if mip_rel_gap is None else check_nonneg_float("mip_rel_gap", mip_rel_gap))
        h.setOptionValue("mip_abs_gap", 1e-6 if mip_abs_gap is None else check_nonneg_float("mip_abs_gap", mip_abs_gap))
        nl = 2**31 - 1 if node_limit is None else check_positive_int("node_limit", node_limit)
        h.setOptionValue("mip_max_nodes", int(nl))
        if relax:
            self._use_relaxation()
        else:
            self._use_integrality()
        if warm_start is not None:
            ws = np.asarray(warm_start, dtype=np.float64).reshape(-1)
            if ws.shape != (self.n_cols,):
                raise ShapeError(f"`warm_start` has shape {ws.shape}; expected ({self.n_cols},).")
            h.setSolution(self.n_cols, np.arange(self.n_cols, dtype=np.int32), ws)
        t0 = time.perf_counter()
        h.run()
        elapsed = time.perf_counter() - t0
        return self._result(elapsed, node_limit is not None, mip=self.is_mip and not relax)

    def _solve_bnb(
        self,
        objective: ArrayLike | None,
        sense: Sense,
        offset: float | None,
        time_limit: float | None,
        mip_rel_gap: float | None,
        mip_abs_gap: float | None,
        node_limit: int | None,
        warm_start: ArrayLike | None,
        method: str,
        heuristic: Heuristic | None = None,
        branching: Branching | None = None,
    ) -> MILPResult:
        from milpreach.solvers.bnb import branch_and_bound

        if objective is not None:
            self.set_objective(objective, 0.0 if offset is None else offset, sense)
        elif offset is not None:
            self._h.changeObjectiveOffset(float(offset))
        if warm_start is not None and np.asarray(warm_start).reshape(-1).shape != (self.n_cols,):
            raise ShapeError(f"`warm_start` has shape {np.shape(warm_start)}; expected ({self.n_cols},).")
        # Unless asked otherwise, branch to 1e-9: LPs are cheap here, and an answer this
        # close to the optimum is what HiGHS's MIP usually returns at its looser defaults.
        rel = 1e-9 if mip_rel_gap is None else mip_rel_gap
        abs_ = 1e-9 if mip_abs_gap is None else mip_abs_gap
        budget = node_limit if method == "bnb" else min(node_limit or AUTO_BNB_NODES, AUTO_BNB_NODES)
        res = branch_and_bound(
            self,
            time_limit=time_limit,
            node_limit=budget,
            warm_start=warm_start,
            mip_rel_gap=rel,
            mip_abs_gap=abs_,
            heuristic=heuristic,
            branching=branching,
        )
        if method == "bnb" or res.status in (SolveStatus.OPTIMAL, SolveStatus.INFEASIBLE):
            return res
        if res.status is SolveStatus.TIME_LIMIT or (node_limit is not None and node_limit <= AUTO_BNB_NODES):
            return res  # the caller's own limit stopped it: report that, with its bound
        left = None if time_limit is None else max(time_limit - res.time, 1e-3)
        mip = self.solve(
            time_limit=left,
            node_limit=node_limit,
            warm_start=res.x if res.x is not None else warm_start,
            mip_rel_gap=mip_rel_gap,
            mip_abs_gap=mip_abs_gap,
            method="mip",
        )
        return replace(mip, time=mip.time + res.time, info={**mip.info, "bnb_nodes": res.nodes})

    def _result(self, elapsed: float, node_limit_set: bool, mip: bool) -> MILPResult:
        h = self._h
        raw = h.getModelStatus()
        status = from_highs(raw, node_limit_set=node_limit_set)
        info = h.getInfo()
        maximize = h.getObjectiveSense()[1] == highspy.ObjSense.kMaximize
        sense: Sense = "max" if maximize else "min"
        worst = -math.inf if not maximize else math.inf  # "no bound proven" in this sense
        x = None
        objective = None
        if self.n_cols == 0:
            status = SolveStatus.OPTIMAL
            x, objective = np.zeros(0), float(h.getObjectiveOffset()[1])
        elif int(info.primal_solution_status) == int(highspy.SolutionStatus.kSolutionStatusFeasible):
            x = np.array(h.getSolution().col_value, dtype=np.float64)
            objective = float(info.objective_function_value)
        if status is SolveStatus.INFEASIBLE:
            x, objective, dual = None, None, -worst
        elif status in (SolveStatus.UNBOUNDED, SolveStatus.INFEASIBLE_OR_UNBOUNDED):
            dual = worst
            x, objective = (x, None) if status is SolveStatus.UNBOUNDED else (None, None)
        elif mip and (status is SolveStatus.OPTIMAL or status.is_limit):
            dual = float(info.mip_dual_bound)
            if not math.isfinite(dual):
                dual = worst
            if status is SolveStatus.OPTIMAL and objective is not None:
                # HiGHS may report a dual bound a hair past the incumbent; clip to it.
                dual = min(dual, objective) if not maximize else max(dual, objective)
        else:
            # An LP's optimum is its own bound; after an error HiGHS's numbers prove nothing
            # (regression: a kSolveError MIP reported mip_dual_bound = 0, an unsound box).
            dual = objective if status is SolveStatus.OPTIMAL and objective is not None else worst
        if status is SolveStatus.OPTIMAL and x is None:
            status = SolveStatus.UNKNOWN  # "optimal" without a point is not an answer
        gap = relative_gap(objective, dual, sense)
        nodes = int(info.mip_node_count) if mip else 0
        nodes = max(nodes, 0)
        iters = int(info.simplex_iteration_count) if not mip else 0
        return MILPResult(
            status=status,
            x=x,
            objective=objective,
            dual_bound=dual,
            gap=gap,
            nodes=nodes,
            time=elapsed,
            basis="incumbent" if status is SolveStatus.OPTIMAL else "dual_bound",
            sense=sense,
            backend="highs",
            iterations=max(iters, 0),
            message=h.modelStatusToString(raw),
        )


# ---------------------------------------------------------------------- one-shot solves
def solve_milp(
    model: MILPModel,
    *,
    objective: ArrayLike | None = None,
    sense: Sense = "min",
    time_limit: float | None = None,
    mip_rel_gap: float | None = None,
    mip_abs_gap: float | None = None,
    node_limit: int | None = None,
    warm_start: ArrayLike | None = None,
    relax: bool = False,
    options: Mapping[str, Any] | None = None,
) -> MILPResult:
    """Solve a MILP (or LP) with HiGHS.

    Parameters
    ----------
    model : MILPModel
        Linear objective; a quadratic model is refused (see :func:`solve_miqp`).
    objective : array_like, shape ``(n_cols,)``, optional
        Replaces ``model.c`` (the offset is kept).
    sense, time_limit, mip_rel_gap, mip_abs_gap, node_limit, warm_start, relax
        As in :meth:`HighsSolver.solve`.
    options : mapping, optional
        Raw HiGHS options, validated.

    Returns
    -------
    MILPResult
    """
    if not isinstance(model, MILPModel):
        raise TypeError(f"`model` must be a MILPModel; got {type(model).__name__}.")
    if model.is_quadratic:
        raise ValidationError(
            "solve_milp takes a linear objective; this model has a quadratic part `P`. "
            "Use solve_miqp (outer approximation for integer models, HiGHS QP otherwise)."
        )
    solver = HighsSolver(model, options)
    return solver.solve(
        objective,
        sense=sense,
        offset=model.offset if objective is not None else None,
        time_limit=time_limit,
        mip_rel_gap=mip_rel_gap,
        mip_abs_gap=mip_abs_gap,
        node_limit=node_limit,
        warm_start=warm_start,
        relax=relax,
    )


def solve_qp(
    model: MILPModel,
    *,
    time_limit: float | None = None,
    options: Mapping[str, Any] | None = None,
    psd_tol: float = tol.PSD,
) -> MILPResult:
    r"""Solve a continuous convex QP :math:`\min c^\top x + x^\top P x` with HiGHS's QP solver.

    The model must have no integer columns (HiGHS would refuse an MIQP); ``P`` is checked
    to be positive semidefinite first.
    """
    if not isinstance(model, MILPModel):
        raise TypeError(f"`model` must be a MILPModel; got {type(model).__name__}.")
    if model.is_mip:
        raise ValidationError(
            f"solve_qp takes a continuous QP; this model has {model.n_integer} integer columns. Use solve_miqp_oa."
        )
    if model.P is not None:
        factor_quadratic(model.P, psd_tol)
    return HighsSolver(model, options).solve(time_limit=time_limit)


# ---------------------------------------------------------------------- MIQP: outer approximation
class QuadraticFactor:
    r"""A block-wise factorization :math:`x^\top P x = \sum_j (L_j x)^2 = \|L x\|^2`.

    ``P``'s columns are split into the connected components of its sparsity graph
    (the blocks: stages of an MPC cost, for instance); each block is factorized by its
    eigendecomposition, :math:`P_B = V \Lambda V^\top`, :math:`L_B = \Lambda^{1/2} V^\top`
    (rows with a zero eigenvalue dropped).

    Attributes
    ----------
    L : scipy.sparse.csr_array, shape ``(r, n)``
    blocks : tuple of ndarray
        Column indices of each block.
    min_eigenvalue : float
        Smallest eigenvalue over all blocks.
    """

    def __init__(self, L: sp.csr_array, blocks: tuple[NDArray[np.intp], ...], min_eigenvalue: float) -> None:
        self.L = L
        self.blocks = blocks
        self.min_eigenvalue = min_eigenvalue

    @property
    def n_rows(self) -> int:
        """Number of factor rows (one epigraph variable each)."""
        return int(self.L.shape[0])


def factor_quadratic(P: Any, psd_tol: float = tol.PSD) -> QuadraticFactor:
    """Factor a symmetric PSD ``P`` block by block; refuse one that is not PSD.

    Parameters
    ----------
    P : sparse or dense, shape ``(n, n)``, symmetric
    psd_tol : float
        Eigenvalues down to ``-psd_tol * max(1, largest |eigenvalue|)`` count as 0.

    Raises
    ------
    ValidationError
        When ``P`` has a clearly negative eigenvalue, naming it and its block.
    """
    from scipy.sparse.csgraph import connected_components

    Ps = sp.csr_array(P, dtype=np.float64)
    n = Ps.shape[0]
    pattern = (Ps != 0).astype(np.int8)
    n_comp, labels = connected_components(pattern, directed=False)
    rows: list[NDArray[np.float64]] = []
    cols: list[NDArray[np.intp]] = []
    vals: list[NDArray[np.float64]] = []
    blocks: list[NDArray[np.intp]] = []
    min_eig = math.inf
    r = 0
    for comp in range(n_comp):
        idx = np.flatnonzero(labels == comp)
        block = Ps[idx][:, idx].toarray()
        if not np.any(block):
            continue  # a column outside the quadratic
        blocks.append(idx)
        lam, V = np.linalg.eigh((block + block.T) / 2.0)
        scale = max(1.0, float(np.abs(lam).max()))
        min_eig = min(min_eig, float(lam.min()))
        if lam.min() < -psd_tol * scale:
            shown = idx[:8].tolist()
            more = ", ..." if idx.size > 8 else ""
            raise ValidationError(
                f"`P` must be positive semidefinite; its block on columns {shown}{more} has the eigenvalue "
                f"{lam.min():.6g}. The outer approximation (and HiGHS) needs a convex quadratic objective."
            )
        keep = lam > psd_tol * scale
        F = np.sqrt(lam[keep])[:, None] * V[:, keep].T  # (k, |idx|): block = F' F
        F[np.abs(F) < 1e-3 * tol.ROUNDING * scale] = 0.0
        for row in F:
            nz = np.flatnonzero(row)
            rows.append(np.full(nz.size, r, dtype=np.float64))
            cols.append(idx[nz])
            vals.append(row[nz])
            r += 1
    if r:
        L = sp.csr_array(
            (np.concatenate(vals), (np.concatenate(rows).astype(np.intp), np.concatenate(cols))), shape=(r, n)
        )
    else:
        L = sp.csr_array((0, n))
    return QuadraticFactor(L, tuple(blocks), min_eig if math.isfinite(min_eig) else 0.0)


def _tangent_rows(L: sp.csr_array, rows: NDArray[np.intp], points: FloatArray) -> tuple[sp.csr_array, FloatArray]:
    r"""Cuts :math:`t_j - 2 s_j L_j x \ge -s_j^2`: tangents of :math:`t_j \ge (L_j x)^2` at :math:`L_j x = s_j`.

    Columns are ``[x (n) | t (r)]``, epigraph ``t_j`` of factor row ``j`` at column ``n + j``.
    """
    k, r = rows.size, L.shape[0]
    left = sp.csr_array(L[rows].multiply(-2.0 * points[:, None]))
    right = sp.csr_array((np.ones(k), (np.arange(k), rows)), shape=(k, r))
    return sp.csr_array(sp.hstack([left, right], format="csr")), -(points**2)


def _row_ranges(L: sp.csr_array, lower: FloatArray, upper: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Interval range of each ``L_j x`` over the column box (``±inf`` where unbounded)."""
    pos, neg = sp.csr_array(L.maximum(0)), sp.csr_array(L.minimum(0))
    # Sparse products touch stored entries only, so no 0 * inf; inf - inf gives NaN, meaning unbounded.
    with np.errstate(invalid="ignore"):
        lo = pos @ lower + neg @ upper
        hi = pos @ upper + neg @ lower
    return lo, hi


def solve_miqp_oa(
    model: MILPModel,
    *,
    tol: float = 1e-6,
    rel_tol: float = 1e-6,
    max_iter: int = 100,
    time_limit: float | None = None,
    node_limit: int | None = None,
    psd_tol: float = tol.PSD,
    options: Mapping[str, Any] | None = None,
) -> MILPResult:
    r"""Solve a convex MIQP :math:`\min c^\top x + x^\top P x` by outer approximation on HiGHS.

    With the block-wise factorization :math:`x^\top P x = \sum_j (L_j x)^2`
    (:func:`factor_quadratic`), the master problem has one epigraph variable per factor
    row,

    .. math::
        \min_{x, t}\; c^\top x + \sum_j t_j \quad \text{s.t.}\quad
        t_j \ge 2 s L_j x - s^2 \;\; \forall s \in S_j, \quad x \in \mathcal X,

    the tangent cuts of the convex :math:`t_j \ge (L_j x)^2` at the points :math:`S_j`
    (initially the ends and middle of :math:`L_j x`'s range over the column bounds). It
    is a MILP, kept in ONE HiGHS model across iterations. Each iteration (Duran and
    Grossmann's outer approximation):

    1. solves the master MILP: solution :math:`\bar x`, dual bound :math:`D` (the cuts
       only relax the objective, so :math:`D` bounds the MIQP optimum from below);
    2. fixes the integer columns at :math:`\bar x` and solves the remaining continuous
       convex QP (HiGHS's QP solver, on a second HiGHS model with no integer columns,
       built once): its optimum :math:`\hat x` is feasible for the MIQP, so the best
       objective so far is an upper bound :math:`U`;
    3. adds the tangents at :math:`\bar x` and :math:`\hat x`;

    until :math:`U - D \le \max(\text{tol}, \text{rel\_tol}\,|U|)`. The tangents at each
    QP optimum make the master exact on that integer assignment, so no assignment is
    revisited without closing the gap: the loop ends after finitely many iterations.

    Parameters
    ----------
    model : MILPModel
        With ``P`` symmetric PSD (checked). A model without ``P`` is solved as a MILP.
    tol, rel_tol : float
        Absolute and relative tolerance on ``U - D``.
    max_iter : int
        Iteration cap; reaching it returns ``ITERATION_LIMIT`` with both bounds.
    time_limit : float, optional
        Seconds for the whole loop.
    node_limit : int, optional
        Node limit of each master MILP.
    psd_tol : float
        Tolerance of the PSD check.
    options : mapping, optional
        Raw HiGHS options (both HiGHS models).

    Returns
    -------
    MILPResult
        ``backend="highs-oa"``; ``objective`` = :math:`U` (the quadratic objective at
        ``x``), ``dual_bound`` = :math:`D`, ``iterations``; ``info`` holds the bound
        history (``"upper_bounds"``, ``"lower_bounds"``) and the number of cuts.

    Notes
    -----
    The master MILP never has a Hessian; the QP subproblem has one and no integer
    columns (HiGHS solves continuous QPs, not MIQPs).

    References
    ----------
    Duran, Grossmann, "An outer-approximation algorithm for a class of mixed-integer
    nonlinear programs", Math. Programming 36 (1986); Fletcher, Leyffer, "Solving mixed
    integer nonlinear programs by outer approximation", Math. Programming 66 (1994).
    """
    if not isinstance(model, MILPModel):
        raise TypeError(f"`model` must be a MILPModel; got {type(model).__name__}.")
    tol = check_nonneg_float("tol", tol)
    rel_tol = check_nonneg_float("rel_tol", rel_tol)
    max_iter = check_positive_int("max_iter", max_iter)
    budget = math.inf if time_limit is None else check_positive_float("time_limit", time_limit)
    if model.P is None:
        res = solve_milp(
            model, time_limit=time_limit, node_limit=node_limit, options=options, mip_rel_gap=rel_tol, mip_abs_gap=tol
        )
        return replace(res, backend="highs-oa", iterations=1)
    factor = factor_quadratic(model.P, psd_tol)
    n, L, r = model.n_cols, factor.L, factor.n_rows
    ints = model.integer_columns
    master = HighsSolver(model.with_objective(model.c, None, model.offset), options)
    assert not master._has_hessian  # the MILP never sees the quadratic
    master.add_cols(np.zeros(r), np.full(r, _INF), cost=1.0)  # t_j at column n + j
    # The QP subproblem: integers fixed by column bounds, so it has no integer columns.
    sub = HighsSolver(model.relax(), options) if ints.size else None

    def add_cuts(rows: NDArray[np.intp], points: FloatArray) -> int:
        if rows.size == 0:
            return 0
        A_cut, lo = _tangent_rows(L, rows, points)
        master.add_rows(A_cut, lo, np.full(rows.size, _INF))
        return int(rows.size)

    # Initial tangents at the ends and the middle of each L_j x's range over the column
    # bounds, so the first master is already bounded; rows with an unbounded range start
    # from tangents at +-1 and widen while the master comes back unbounded.
    y_lo, y_hi = _row_ranges(L, np.asarray(model.col_lower), np.asarray(model.col_upper))
    finite = np.flatnonzero(np.isfinite(y_lo) & np.isfinite(y_hi))
    unbounded_rows = np.setdiff1d(np.arange(r), finite)
    n_cuts = 0
    for pts in (y_lo[finite], y_hi[finite], (y_lo[finite] + y_hi[finite]) / 2.0):
        n_cuts += add_cuts(finite, pts)
    scale = 1.0
    n_cuts += add_cuts(unbounded_rows, np.full(unbounded_rows.size, scale))
    n_cuts += add_cuts(unbounded_rows, np.full(unbounded_rows.size, -scale))

    best_x: FloatArray | None = None
    upper, lower = math.inf, -math.inf
    uppers: list[float] = []
    lowers: list[float] = []
    total_nodes = 0
    t_start = time.perf_counter()
    status, message = SolveStatus.ITERATION_LIMIT, f"iteration limit ({max_iter}) reached"
    it = 0

    def remaining() -> float:
        return budget - (time.perf_counter() - t_start)

    def offer(x: FloatArray) -> None:
        nonlocal upper, best_x
        val = model.objective_value(x)
        if val < upper:
            upper, best_x = val, np.array(x)

    def cut_at(x: FloatArray, t: FloatArray | None) -> int:
        """Tangents at ``L x`` on the rows whose epigraph is short (all rows when ``t`` is None)."""
        y = L @ x
        if t is None:
            rows = np.arange(r)
        else:
            # a row short by less than tol / (2r) cannot matter: together they move U - D by tol / 2
            slack = max(tol, rel_tol * abs(upper) if math.isfinite(upper) else 0.0) / (2.0 * r)
            rows = np.flatnonzero(y**2 - t > slack)
        return add_cuts(rows, y[rows])

    while it < max_iter:
        if remaining() <= 0:
            status, message = SolveStatus.TIME_LIMIT, "time limit reached between iterations"
            break
        it += 1
        warm = None if best_x is None else np.concatenate([best_x, (L @ best_x) ** 2])
        left = remaining()
        res = master.solve(
            time_limit=None if math.isinf(left) else left,
            mip_rel_gap=rel_tol / 4.0,
            mip_abs_gap=tol / 4.0,
            node_limit=node_limit,
            warm_start=warm,
        )
        total_nodes += res.nodes
        if res.status is SolveStatus.INFEASIBLE:
            status, message = SolveStatus.INFEASIBLE, "the constraints are infeasible (the master MILP is)"
            break
        if res.status in (SolveStatus.UNBOUNDED, SolveStatus.INFEASIBLE_OR_UNBOUNDED):
            if unbounded_rows.size == 0 or scale > 1e8:
                raise SolverError(
                    "the outer approximation stays unbounded; give the columns of the quadratic finite bounds "
                    "(`col_lower`/`col_upper`) or check that the problem is bounded."
                )
            scale *= 100.0
            n_cuts += add_cuts(unbounded_rows, np.full(unbounded_rows.size, scale))
            n_cuts += add_cuts(unbounded_rows, np.full(unbounded_rows.size, -scale))
            continue
        if math.isfinite(res.dual_bound):
            lower = max(lower, res.dual_bound)
        if res.x is not None:
            xbar = res.x[:n]
            offer(xbar)
            if sub is not None:
                fixed = np.round(xbar[ints])
                sub.set_col_bounds(ints, fixed, fixed)
                left = remaining()
                qp = sub.solve(time_limit=None if math.isinf(left) or left <= 0 else left)
                if qp.x is not None and qp.status is SolveStatus.OPTIMAL:
                    offer(qp.x)
                    n_cuts += cut_at(qp.x, None)
        uppers.append(upper)
        lowers.append(lower)
        if upper - lower <= max(tol, rel_tol * abs(upper)):
            status, message = SolveStatus.OPTIMAL, "upper and lower bounds met"
            break
        if res.status is not SolveStatus.OPTIMAL or res.x is None:
            status, message = res.status, f"a master MILP stopped: {res.message}"
            break
        added = cut_at(res.x[:n], res.x[n:])
        n_cuts += added
        if added == 0 and sub is None:
            # The epigraphs are tight at the master's optimum, so what is left of U - D is the
            # master's own gap, which no cut can close.
            status, message = SolveStatus.GAP_LIMIT, "epigraphs tight at the master optimum; the MILP gap remains"
            break
    elapsed = time.perf_counter() - t_start
    objective = upper if best_x is not None else None
    if status is SolveStatus.INFEASIBLE:
        best_x, objective, lower = None, None, math.inf
    return MILPResult(
        status=status,
        x=best_x,
        objective=objective,
        dual_bound=lower,
        gap=relative_gap(objective, lower, "min"),
        nodes=total_nodes,
        time=elapsed,
        basis="incumbent" if status is SolveStatus.OPTIMAL else "dual_bound",
        sense="min",
        backend="highs-oa",
        iterations=it,
        message=message,
        info={"upper_bounds": tuple(uppers), "lower_bounds": tuple(lowers), "cuts": n_cuts, "epigraphs": r},
    )


def solve_miqp(model: MILPModel, **options: Any) -> MILPResult:
    """Solve a convex quadratic model: HiGHS QP when it has no integers, else :func:`solve_miqp_oa`.

    Keyword arguments go to the chosen function.
    """
    if not isinstance(model, MILPModel):
        raise TypeError(f"`model` must be a MILPModel; got {type(model).__name__}.")
    if not model.is_mip:
        allowed = {"time_limit", "options", "psd_tol"}
        unknown = set(options) - allowed
        if unknown:
            raise TypeError(
                f"solve_miqp() of a continuous QP got unexpected keyword argument(s): {', '.join(sorted(unknown))}."
            )
        return solve_qp(model, **options)
    return solve_miqp_oa(model, **options)
