r"""A backend-neutral mixed-integer model: what every encoder emits and every solver takes.

:class:`MILPModel` is the problem

.. math::
    \min_x\; c^\top x + x^\top P x + \text{offset} \quad \text{s.t.} \quad
    r_{lo} \le A x \le r_{hi},\; l \le x \le u,\; x_j \in \mathbb{Z}\ (j \in \mathcal I)

with ``A`` a ``scipy.sparse`` CSR array and ``P`` an optional symmetric PSD matrix.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.sparse as sp
from numpy.typing import ArrayLike, NDArray

from milpreach.core.errors import ShapeError, ValidationError
from milpreach.core.validation import FloatArray, as_float_array, readonly

__all__ = ["MILPModel"]


def _bound_vector(name: str, value: ArrayLike, size: int) -> FloatArray:
    """A float64 vector of length ``size``; ``±inf`` allowed, NaN refused."""
    arr = as_float_array(name, value)
    if arr.ndim == 0:
        arr = np.full(size, float(arr))
    if arr.shape != (size,):
        raise ShapeError(f"`{name}` has shape {arr.shape}; expected ({size},).")
    if np.isnan(arr).any():
        i = int(np.flatnonzero(np.isnan(arr))[0])
        raise ValidationError(f"`{name}` must not hold NaN; `{name}[{i}]` is nan.")
    return readonly(np.ascontiguousarray(arr))


def _check_order(lo_name: str, lo: FloatArray, hi_name: str, hi: FloatArray) -> None:
    bad = lo > hi
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        a, b = float(lo[i]), float(hi[i])
        raise ValidationError(
            f"`{lo_name}` must be <= `{hi_name}`; at index {i} {lo_name} = {a!r} > {hi_name} = {b!r}."
        )
    if np.isposinf(lo).any() or np.isneginf(hi).any():
        i = int(np.flatnonzero(np.isposinf(lo) | np.isneginf(hi))[0])
        raise ValidationError(
            f"`{lo_name}`/`{hi_name}` at index {i} is [{lo[i]}, {hi[i]}]; expected lower < +inf and upper > -inf."
        )


def _as_csr(name: str, value: Any, shape: tuple[int | None, int]) -> sp.csr_array:
    """A canonical CSR array (float64 data, int32 sorted indices, no explicit zeros)."""
    if sp.issparse(value):
        M = sp.csr_array(value, dtype=np.float64)
    else:
        dense = as_float_array(name, value)
        if dense.ndim == 1 and dense.size == 0:
            dense = dense.reshape(0, shape[1])
        if dense.ndim != 2:
            raise ShapeError(f"`{name}` must be 2-D; got shape {dense.shape}.")
        M = sp.csr_array(dense)
    rows, cols = shape
    if M.shape[1] != cols or (rows is not None and M.shape[0] != rows):
        want = ("*" if rows is None else rows, cols)
        raise ShapeError(f"`{name}` has shape {M.shape}; expected {want}.")
    if not np.all(np.isfinite(M.data)):
        raise ValidationError(f"`{name}` must have finite entries; found {M.data[~np.isfinite(M.data)][0]}.")
    M.eliminate_zeros()
    M.sum_duplicates()
    M.sort_indices()
    M.indices = M.indices.astype(np.int32, copy=False)
    M.indptr = M.indptr.astype(np.int32, copy=False)
    return M


@dataclass(frozen=True, eq=False)
class MILPModel:
    r"""A mixed-integer linear (or convex quadratic) minimization problem.

    .. math::
        \min_x\; c^\top x + x^\top P x + \text{offset} \quad \text{s.t.} \quad
        r_{lo} \le A x \le r_{hi},\quad l \le x \le u,\quad
        x_j \in \mathbb{Z}\ \text{where integrality}_j = 1

    Parameters
    ----------
    c : array_like, shape ``(n,)``
        Linear objective.
    A : scipy.sparse matrix or array_like, shape ``(m, n)``
        Constraint rows (stored as a CSR array).
    row_lower, row_upper : array_like, shape ``(m,)``
        Row bounds; ``-inf`` / ``+inf`` for one-sided rows, equal for equalities.
    col_lower, col_upper : array_like, shape ``(n,)``
        Column bounds (``±inf`` allowed).
    integrality : array_like of {0, 1}, shape ``(n,)``, optional
        1 for an integer column (a binary is an integer column with bounds [0, 1]).
    P : scipy.sparse matrix or array_like, shape ``(n, n)``, optional
        Quadratic objective ``x' P x`` (no factor 1/2). Stored symmetrized,
        :math:`(P + P^\top)/2`; must be positive semidefinite to be solved (checked by
        the solvers).
    offset : float
        Constant added to the objective.

    Notes
    -----
    Values are immutable: ``relax``, ``with_objective``, ``with_col_bounds`` and
    ``with_rows`` return new models sharing the unchanged arrays.
    """

    c: FloatArray
    A: sp.csr_array
    row_lower: FloatArray
    row_upper: FloatArray
    col_lower: FloatArray
    col_upper: FloatArray
    integrality: NDArray[np.int8]
    P: sp.csr_array | None = None
    offset: float = 0.0

    def __init__(
        self,
        c: ArrayLike,
        A: Any,
        row_lower: ArrayLike,
        row_upper: ArrayLike,
        col_lower: ArrayLike,
        col_upper: ArrayLike,
        integrality: ArrayLike | None = None,
        P: Any = None,
        offset: float = 0.0,
    ) -> None:
        cost = as_float_array("c", c)
        if cost.ndim != 1:
            raise ShapeError(f"`c` must be 1-D; got shape {cost.shape}.")
        n = cost.shape[0]
        if not np.all(np.isfinite(cost)):
            raise ValidationError(f"`c` must be finite; `c[{int(np.flatnonzero(~np.isfinite(cost))[0])}]` is not.")
        Am = _as_csr("A", A, (None, n))
        m = Am.shape[0]
        rl, ru = _bound_vector("row_lower", row_lower, m), _bound_vector("row_upper", row_upper, m)
        cl, cu = _bound_vector("col_lower", col_lower, n), _bound_vector("col_upper", col_upper, n)
        _check_order("row_lower", rl, "row_upper", ru)
        _check_order("col_lower", cl, "col_upper", cu)
        if integrality is None:
            integ = np.zeros(n, dtype=np.int8)
        else:
            raw = np.asarray(integrality)
            if raw.shape != (n,):
                raise ShapeError(f"`integrality` has shape {raw.shape}; expected ({n},).")
            if not np.isin(raw, (0, 1)).all():
                raise ValidationError(f"`integrality` entries must be 0 or 1; got {sorted(set(raw.tolist()))}.")
            integ = raw.astype(np.int8)
        Pm = None
        if P is not None:
            Pm = _as_csr("P", P, (n, n))
            Pm = _as_csr("P", (Pm + Pm.T) / 2.0, (n, n))
            if Pm.nnz == 0:
                Pm = None
        off = float(offset)
        if not np.isfinite(off):
            raise ValidationError(f"`offset` must be a finite number; got {offset!r}.")
        for name, value in (
            ("c", readonly(np.ascontiguousarray(cost))),
            ("A", Am),
            ("row_lower", rl),
            ("row_upper", ru),
            ("col_lower", cl),
            ("col_upper", cu),
            ("integrality", readonly(integ)),  # type: ignore[arg-type]
            ("P", Pm),
            ("offset", off),
        ):
            object.__setattr__(self, name, value)

    @classmethod
    def _trusted(cls, **fields: Any) -> MILPModel:
        """Build from canonical arrays without validation (inner code)."""
        obj = object.__new__(cls)
        for name in ("c", "A", "row_lower", "row_upper", "col_lower", "col_upper", "integrality", "P", "offset"):
            value = fields[name]
            if isinstance(value, np.ndarray):
                value = readonly(value)
            object.__setattr__(obj, name, value)
        return obj

    def _replace(self, **changes: Any) -> MILPModel:
        fields = {
            name: getattr(self, name)
            for name in ("c", "A", "row_lower", "row_upper", "col_lower", "col_upper", "integrality", "P", "offset")
        }
        fields.update(changes)
        return MILPModel._trusted(**fields)

    # ------------------------------------------------------------------ facts
    @property
    def n_cols(self) -> int:
        """Number of columns (variables)."""
        return int(self.c.shape[0])

    @property
    def n_rows(self) -> int:
        """Number of constraint rows."""
        return int(self.A.shape[0])

    @property
    def integer_columns(self) -> NDArray[np.intp]:
        """Indices of the integer columns."""
        return np.flatnonzero(self.integrality)

    @property
    def n_integer(self) -> int:
        """Number of integer columns."""
        return int(np.count_nonzero(self.integrality))

    @property
    def is_mip(self) -> bool:
        """True when some column is integer."""
        return self.n_integer > 0

    @property
    def is_quadratic(self) -> bool:
        """True when the objective has a quadratic part."""
        return self.P is not None

    def __repr__(self) -> str:
        kind = ("MIQP" if self.is_mip else "QP") if self.is_quadratic else ("MILP" if self.is_mip else "LP")
        return f"MILPModel({kind}, cols={self.n_cols}, rows={self.n_rows}, integer={self.n_integer}, nnz={self.A.nnz})"

    # ------------------------------------------------------------------ evaluation
    def objective_value(self, x: ArrayLike) -> float:
        """``c' x + x' P x + offset`` at ``x`` of shape ``(n,)``."""
        v = np.asarray(x, dtype=np.float64)
        val = float(self.c @ v) + self.offset
        if self.P is not None:
            val += float(v @ (self.P @ v))
        return val

    def violation(self, x: ArrayLike) -> dict[str, float]:
        """Largest violation of the rows, the column bounds and integrality at ``x``.

        Returns
        -------
        dict with keys ``"rows"``, ``"bounds"``, ``"integrality"`` (each >= 0).
        """
        v = np.asarray(x, dtype=np.float64)
        if v.shape != (self.n_cols,):
            raise ShapeError(f"`x` has shape {v.shape}; expected ({self.n_cols},).")
        Ax = self.A @ v
        rows = np.maximum(self.row_lower - Ax, Ax - self.row_upper)
        cols = np.maximum(self.col_lower - v, v - self.col_upper)
        ints = np.abs(v - np.round(v))[self.integrality.astype(bool)]
        return {
            "rows": float(max(rows.max(initial=0.0), 0.0)),
            "bounds": float(max(cols.max(initial=0.0), 0.0)),
            "integrality": float(ints.max(initial=0.0)),
        }

    def is_feasible(self, x: ArrayLike, tol: float = 1e-6) -> bool:
        """True when every violation at ``x`` is at most ``tol``."""
        return max(self.violation(x).values()) <= tol

    # ------------------------------------------------------------------ new models
    def relax(self) -> MILPModel:
        """The continuous relaxation: every integer column made continuous (bounds kept).

        For a big-M ReLU encoding this is the LP (triangle) relaxation.
        """
        return self._replace(integrality=np.zeros(self.n_cols, dtype=np.int8))

    def with_objective(self, c: ArrayLike, P: Any = None, offset: float = 0.0) -> MILPModel:
        """The same feasible set with the objective ``c' x + x' P x + offset``."""
        return MILPModel(
            c, self.A, self.row_lower, self.row_upper, self.col_lower, self.col_upper, self.integrality, P, offset
        )

    def with_col_bounds(self, col_lower: ArrayLike | None = None, col_upper: ArrayLike | None = None) -> MILPModel:
        """The same model with new column bounds (either side may be kept with None)."""
        lo = self.col_lower if col_lower is None else _bound_vector("col_lower", col_lower, self.n_cols)
        hi = self.col_upper if col_upper is None else _bound_vector("col_upper", col_upper, self.n_cols)
        _check_order("col_lower", lo, "col_upper", hi)
        return self._replace(col_lower=lo, col_upper=hi)

    def with_rows(self, A: Any, row_lower: ArrayLike, row_upper: ArrayLike) -> MILPModel:
        """The model with the rows ``row_lower <= A x <= row_upper`` appended."""
        extra = _as_csr("A", A, (None, self.n_cols))
        k = extra.shape[0]
        rl, ru = _bound_vector("row_lower", row_lower, k), _bound_vector("row_upper", row_upper, k)
        _check_order("row_lower", rl, "row_upper", ru)
        stacked = _as_csr("A", sp.vstack([self.A, extra], format="csr"), (None, self.n_cols))
        return self._replace(
            A=stacked,
            row_lower=np.concatenate([self.row_lower, rl]),
            row_upper=np.concatenate([self.row_upper, ru]),
        )

    # ------------------------------------------------------------------ emitters
    def to_scipy(self) -> dict[str, Any]:
        """Keyword arguments for ``scipy.optimize.milp`` (linear objectives only)."""
        from milpreach.milp.emit import scipy_milp_arguments

        return scipy_milp_arguments(self)

    def to_cvxpy(self) -> tuple[Any, list[Any]]:
        """``(x, constraints)``: a cvxpy variable of all columns and the model's constraints.

        The objective is not included: add your own, e.g. ``cp.Minimize(model.c @ x)``.
        """
        from milpreach.milp.emit import cvxpy_constraints

        return cvxpy_constraints(self)
