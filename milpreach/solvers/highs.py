r"""HiGHS: MILP, LP and convex QP solves of a :class:`~milpreach.milp.model.MILPModel`.

A :class:`HighsSolver` builds the HiGHS model once and re-solves it with new objectives
and column bounds; MIQP by outer approximation on it is :mod:`milpreach.solvers.quadratic`.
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
    "new_highs",
    "solve_dense_qp",
    "solve_milp",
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
                "quadratic objective); use milpreach.solvers.quadratic.solve_miqp_oa."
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
