"""Set computations of tube MPC: the LQR gain and the outer approximation of the mRPI set.

The tube baseline (the paper's Problem 2) needs a stabilising gain ``K`` and a disturbance
invariant set ``Z`` of the error dynamics ``e+ = (A + B K) e + w``; both are built here.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from milpreach.core import tolerances as tol
from milpreach.core.blas import blas_single_threaded
from milpreach.core.errors import ShapeError, SolverError, ValidationError
from milpreach.core.sets import Box, Zonotope
from milpreach.core.validation import FloatArray, as_matrix, check_positive_float, check_positive_int, readonly

__all__ = [
    "MRPIApproximation",
    "blas_single_threaded",
    "disturbance_sum",
    "dlqr",
    "mrpi_alpha",
    "mrpi_approximation",
    "mrpi_outer",
    "spectral_radius",
]


# ====================================================================== LQR
def _check_symmetric(name: str, M: FloatArray, *, definite: bool) -> None:
    scale = max(1.0, float(np.abs(M).max()))
    asym = float(np.abs(M - M.T).max())
    if asym > tol.SYMMETRY * scale:
        raise ValidationError(f"`{name}` must be symmetric; max |{name} - {name}^T| is {asym:.3g}.")
    low = float(np.linalg.eigvalsh((M + M.T) / 2.0).min())
    if definite and low <= 0:
        raise ValidationError(f"`{name}` must be positive definite; its smallest eigenvalue is {low:.3g}.")
    if not definite and low < -tol.SYMMETRY * scale:
        raise ValidationError(f"`{name}` must be positive semidefinite; its smallest eigenvalue is {low:.3g}.")


def _square(name: str, value: ArrayLike) -> FloatArray:
    M = as_matrix(name, value)
    if M.shape[0] != M.shape[1] or M.shape[0] == 0:
        raise ShapeError(f"`{name}` must be a non-empty square matrix; got shape {M.shape}.")
    return M


# ====================================================================== small LAPACK calls
# numpy.linalg's routines on 2x2 to 5x5 matrices spend most of their time in Python: the
# same LAPACK routines are called here through SciPy's wrappers, on the finite inputs of
# this module. NumPy's and SciPy's OpenBLAS agree on these calls to rounding.
@functools.cache
def _lapack() -> Any:
    from scipy.linalg import lapack

    return lapack


def spectral_radius(A: FloatArray) -> float:
    """``max |eig(A)|`` of a square float64 matrix (trusted), as ``np.abs(np.linalg.eigvals(A)).max()``.

    LAPACK's ``dgeev`` called directly, then the complex modulus: the same numbers without
    numpy's per-call checks, for the tiny matrices of the tube.
    """
    wr, wi, _, _, info = _lapack().dgeev(A, compute_vl=0, compute_vr=0)
    if info > 0:
        raise np.linalg.LinAlgError("Eigenvalues did not converge")
    return float(np.abs(wr + 1j * wi).max())


def _solve(a: FloatArray, b: FloatArray) -> FloatArray:
    """``np.linalg.solve(a, b)`` for a 2-D ``b``: ``dgesv``."""
    _, _, x, info = _lapack().dgesv(a, b)
    if info > 0:
        raise np.linalg.LinAlgError("Singular matrix")
    return np.asarray(x, dtype=np.float64)


def dlqr(A: ArrayLike, B: ArrayLike, Q: ArrayLike, R: ArrayLike) -> tuple[FloatArray, FloatArray]:
    r"""Infinite-horizon discrete-time LQR gain, with the sign convention ``u = K x``.

    Minimises :math:`\sum_k x_k^\top Q x_k + u_k^\top R u_k` subject to
    :math:`x_{k+1} = A x_k + B u_k`. With ``P`` the stabilising solution of the discrete
    algebraic Riccati equation
    :math:`P = Q + A^\top P A - A^\top P B (R + B^\top P B)^{-1} B^\top P A`,

    .. math:: K = -(R + B^\top P B)^{-1} B^\top P A,

    so that ``A + B K`` is Schur stable. (MATLAB's ``dlqr`` returns ``-K`` for ``u = -K x``.)

    Parameters
    ----------
    A : array_like, shape ``(n, n)``
    B : array_like, shape ``(n, m)``
    Q : array_like, shape ``(n, n)``
        Symmetric positive semidefinite.
    R : array_like, shape ``(m, m)``
        Symmetric positive definite.

    Returns
    -------
    K : ndarray, shape ``(m, n)``
    P : ndarray, shape ``(n, n)``

    Raises
    ------
    ValidationError
        When no stabilising solution exists (``(A, B)`` not stabilisable, or ``(Q, A)``
        with an unobservable mode on the unit circle).
    """
    Am = _square("A", A)
    n = Am.shape[0]
    Bm = as_matrix("B", B)
    if Bm.shape[0] != n or Bm.shape[1] == 0:
        raise ShapeError(f"`B` has shape {Bm.shape}; expected ({n}, m) with m >= 1 to match `A` of shape {Am.shape}.")
    m = Bm.shape[1]
    Qm = as_matrix("Q", Q)
    if Qm.shape != (n, n):
        raise ShapeError(f"`Q` has shape {Qm.shape}; expected ({n}, {n}) to match `A`.")
    Rm = as_matrix("R", R)
    if Rm.shape != (m, m):
        raise ShapeError(f"`R` has shape {Rm.shape}; expected ({m}, {m}) to match the {m} columns of `B`.")
    _check_symmetric("Q", Qm, definite=False)
    _check_symmetric("R", Rm, definite=True)
    K, P, _ = _dlqr_checked(Am, Bm, Qm, Rm)
    return K, P


def _dlqr_checked(
    Am: FloatArray, Bm: FloatArray, Qm: FloatArray, Rm: FloatArray
) -> tuple[FloatArray, FloatArray, float]:
    """:func:`dlqr` on checked inputs (shapes, symmetry, ``R > 0``); also the spectral radius of ``A + B K``.

    The tube checks ``Q`` and ``R`` once per problem, not once per step.
    ``P`` is SciPy's ``solve_discrete_are`` (already symmetric: it returns ``(x + x^T) / 2``).
    """
    from scipy.linalg import solve_discrete_are

    try:
        P = np.asarray(solve_discrete_are(Am, Bm, Qm, Rm), dtype=np.float64)
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise ValidationError(
            f"dlqr: the Riccati equation has no stabilising solution ({exc}); check that (A, B) is "
            "stabilisable and that no mode of A on the unit circle is unobservable through Q."
        ) from None
    BtP = Bm.T @ P  # (the left-to-right products of B^T P B and B^T P A share it)
    K = -_solve(Rm + BtP @ Bm, BtP @ Am)
    rho = spectral_radius(Am + Bm @ K)
    if not rho < 1.0:
        raise ValidationError(
            f"dlqr: the computed gain does not stabilise (A, B): spectral radius of A + B K is {rho:.6g}; "
            "check that (A, B) is stabilisable."
        )
    return readonly(K), readonly(P), rho


# ====================================================================== mRPI
@dataclass(frozen=True, eq=False)
class MRPIApproximation:
    r"""An invariant outer :math:`\varepsilon`-approximation of the minimal RPI set.

    Attributes
    ----------
    zonotope : Zonotope
        :math:`Z = c_\infty \oplus (1 - \alpha)^{-1} F_s`, robust positively invariant for
        ``x+ = Acl x + w``, ``w in W``, with :math:`F_\infty \subseteq Z \subseteq F_\infty
        \oplus B_\infty(\varepsilon)`.
    s : int
        Number of terms of :math:`F_s = \bigoplus_{i<s} A_{cl}^i W_0`.
    alpha : float
        The :math:`\alpha` of :math:`A_{cl}^s W_0 \subseteq \alpha W_0`.
    epsilon : float
        The absolute accuracy guaranteed, in the infinity norm (for ``relative=True``, the
        requested relative accuracy times the scale of ``W``'s minimal RPI set).
    inflation : float
        0 when ``W`` is full-dimensional. Otherwise ``W`` was widened by this much in the
        directions it does not span (see :func:`mrpi_approximation`).
    spectral_radius : float
        Spectral radius of ``Acl``.
    """

    zonotope: Zonotope
    s: int
    alpha: float
    epsilon: float
    inflation: float
    spectral_radius: float


def _closed_loop(Acl: ArrayLike) -> tuple[FloatArray, float]:
    A = _square("Acl", Acl)
    rho = spectral_radius(A)
    if not rho < 1.0:
        raise ValidationError(
            f"`Acl` must be Schur stable (spectral radius < 1); got spectral radius {rho:.6g}. "
            "A minimal robust positively invariant set exists only for a stable closed loop; "
            "use a stabilising gain, e.g. K from dlqr, and pass A + B K."
        )
    return A, rho


def _disturbance(W: Zonotope | Box, n: int) -> Zonotope:
    if isinstance(W, Box):
        if W.is_batch:
            raise ShapeError(f"`W` must be a single Box; got a batch of {W.batch_size} boxes.")
        W = Zonotope.from_box(W)
    if not isinstance(W, Zonotope):
        raise TypeError(f"`W` must be a Zonotope or a Box; got {type(W).__name__}.")
    if W.dim != n:
        raise ShapeError(f"`W` has dimension {W.dim}; expected {n} to match `Acl` of shape ({n}, {n}).")
    return W


@functools.lru_cache(maxsize=16)
def _identity(n: int) -> FloatArray:
    """The read-only ``n x n`` identity, one object per ``n`` (the unit box's generators and facets)."""
    return readonly(np.eye(n))


def _is_identity(G: FloatArray) -> bool:
    """Whether ``G`` is the identity matrix (by identity of the object first: the widening's unit box)."""
    n = G.shape[0]
    eye = _identity(n)
    return G is eye or (G.shape == (n, n) and bool(np.equal(G, eye).all()))


def _facets(G: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Facet normals ``f_i`` and offsets ``g_i > 0`` of the full-dimensional zonotope ``G [-1, 1]^m``.

    For a unit box or a parallelotope (``G`` square) only one facet of each opposite pair
    is returned: the zonotope is centred, so ``-f_i`` has the same offset and
    :math:`h_{W_0}(-(A^s)^\top f_i) = h_{W_0}((A^s)^\top f_i)` exactly, and eq. (11)'s
    maximum over the facets is the same with half the products.
    """
    n = G.shape[0]
    if _is_identity(G):  # the unit box: its facets are known
        return _identity(n), np.ones(n)
    if G.shape == (n, n):
        # n generators spanning R^n (the tube's B W widened by the missing directions):
        # G [-1, 1]^n = {x : |G^-1 x| <= 1}, without the facet enumeration of
        # to_hpolytope; eq. (11) divides each normal by its offset, so the
        # scaling of the normals does not change alpha
        return _solve(G, _identity(n)), np.ones(n)  # np.linalg.inv(G): dgesv with the identity
    P = Zonotope._trusted(np.zeros(G.shape[0]), G).to_hpolytope()
    return P.H, P.h


#: Largest number of terms of Algorithm 1 tested in one batch.
_MAX_CHUNK = 4096
#: The first batch of terms reaches ``rho^s <= exp(-_FIRST_DECAY)`` (``s (1 - rho) >= 14``).
#: Both tests of Algorithm 1 compare ``alpha(s) ~ rho^s`` with a small threshold; the
#: tube's relative 1% accuracy stops at ``s (1 - rho)`` about 11.5 on both shipped systems
#: (alpha about 1e-5), so one batch usually holds the answer of both runs.
_FIRST_DECAY = 14.0


def _alpha(power: FloatArray, G: FloatArray, normals: FloatArray, offsets: FloatArray) -> float:
    r"""Smallest :math:`\alpha` with :math:`A^s W_0 \subseteq \alpha W_0` (eq. (11) of Raković et al.).

    For the centred zonotope :math:`W_0 = G [-1,1]^m`, :math:`h_{W_0}((A^s)^\top f_i) =
    \lVert f_i^\top A^s G \rVert_1`; comparing with the facet offsets is exact.
    """
    return float((np.abs(normals @ power @ G).sum(axis=1) / offsets).max())


def _first_chunk(rho: float, n: int, max_terms: int) -> int:
    """Terms in the first batch of :class:`_PowerChunks`: ``_FIRST_DECAY / (1 - rho)``, at least 16 and ``n``."""
    guess = _MAX_CHUNK if rho >= 1.0 - _FIRST_DECAY / _MAX_CHUNK else math.ceil(_FIRST_DECAY / (1.0 - rho))
    return max(1, min(max_terms, max(16, n, guess)))


class _PowerChunks:
    r"""The powers of ``A`` in the chunks that :func:`_algorithm1` tests, computed once per ``A``.

    Chunk ``j`` holds :math:`A^{d_j + i}`, ``i = 0..k_j``, with ``d_j`` the terms of the
    earlier chunks, as an array of shape ``(n, k_j + 1, n)``: ``[r, i, c]`` is entry
    ``(r, c)`` of :math:`A^{d_j + i}`. That is the matrix
    :math:`[A^{d_j}, A^{d_j + 1}, \dots]` of shape ``(n, (k_j + 1) n)``, so products with
    every power on either side are single matrix products: ``chunk.reshape(-1, n) @ G``
    on the right, ``A^d @ table`` (the next chunk) on the left. The first chunk has ``first`` terms, the next ones
    double up to :data:`_MAX_CHUNK`; they stop at ``max_terms``. The widened tube runs
    the algorithm twice on the same ``A`` (the unit box for the widening, then ``W_0``);
    both read the same arrays.
    """

    def __init__(self, A: FloatArray, max_terms: int, first: int = 16) -> None:
        self.A = A
        self.max_terms = max_terms
        self.chunks: list[FloatArray] = []
        self._done = 0
        self._size = max(1, min(first, max_terms))
        # [A^0, A^1, ..., A^w] side by side, grown by doubling; the chunks are A^d times it
        self._table = np.eye(A.shape[0])
        self._power: FloatArray | None = None  # A^done; None for the identity

    def _grow(self, k: int) -> None:
        r"""Widen the table to :math:`[A^0, \dots, A^k]`: each round multiplies the blocks so far by the last power."""
        n = self.A.shape[0]
        top = self._table.shape[1] // n - 1  # the table holds A^0 .. A^top
        if top >= k:
            return
        table = np.empty((n, (k + 1) * n))
        table[:, : (top + 1) * n] = self._table
        if top == 0:
            table[:, n : 2 * n] = self.A
            top = 1
        while top < k:  # A^(top+i) = A^top A^i for i = 1 .. count: one product per round
            count = min(top, k - top)
            step = table[:, top * n : (top + 1) * n]
            np.matmul(step, table[:, n : (count + 1) * n], out=table[:, (top + 1) * n : (top + count + 1) * n])
            top += count
        self._table = table

    def table(self, k: int) -> FloatArray:
        r""":math:`A^0, \dots, A^k`, shape ``(n, k + 1, n)`` as the chunks (any ``k``, whatever ``max_terms``)."""
        n = self.A.shape[0]
        self._grow(k)
        return np.ascontiguousarray(self._table[:, : (k + 1) * n]).reshape(n, k + 1, n)

    def chunk(self, j: int) -> FloatArray | None:
        """Chunk ``j``, shape ``(n, k_j + 1, n)``; None past ``max_terms``."""
        n = self.A.shape[0]
        while len(self.chunks) <= j:
            if self._done >= self.max_terms:
                return None
            k = min(self._size, self.max_terms - self._done)
            self._grow(k)
            table = self._table[:, : (k + 1) * n]
            flat = np.ascontiguousarray(table) if self._power is None else self._power @ table
            powers = flat.reshape(n, k + 1, n)
            self.chunks.append(powers)
            self._power = powers[:, -1, :]
            self._done += k
            self._size = min(2 * self._size, _MAX_CHUNK)
        return self.chunks[j]


def _algorithm1(
    A: FloatArray, G: FloatArray, epsilon: float, max_terms: int, powers_of: _PowerChunks | None = None
) -> tuple[int, float, FloatArray, float]:
    """Algorithm 1 of Raković et al. (2005) for the centred, full-dimensional ``W_0 = G [-1, 1]^m``.

    Returns ``s``, ``alpha``, the generators ``[G, A G, ..., A^(s-1) G]`` of ``F_s``
    (shape ``(n, s m)``) and ``M(s)``. ``powers_of``: the powers of ``A`` of an earlier
    run with the same ``A`` and ``max_terms`` (default: chunks from 16 terms).
    """
    n, m = G.shape
    # G = I (the unit box, whose facets are the rows of I): the products with I below
    # are skipped, the same numbers (x * 1 + y * 0 is x exactly)
    unit = _is_identity(G)
    normals, offsets = _facets(G)
    square = G.shape == (n, n)  # then the offsets are ones (G^-1's rows): x / 1 is x
    # The tests of eqs. (11) and (14) run on chunks of consecutive s at once: a few
    # matrix products per chunk instead of a few per term (the car near rest needs over
    # 1000 terms). Row sums are products with a vector of ones.
    if powers_of is None:
        powers_of = _PowerChunks(A, max_terms)
    ones = np.ones(m)
    support_e = np.zeros(n)  # h_{F_s}(e_j) = h_{F_s}(-e_j): W_0 is symmetric
    chunks: list[FloatArray] = []
    alpha = np.inf
    done, j = 0, 0
    while (powers := powers_of.chunk(j)) is not None:
        k = powers.shape[1] - 1
        # images[:, i] = A^(done+i) G, shape (n, k + 1, m); rows: their row sums of |.|
        images = powers if unit else (powers.reshape(-1, n) @ G).reshape(n, k + 1, m)
        rows = (np.abs(images).reshape(-1, m) @ ones).reshape(n, k + 1)
        # eq. (13) for s = done+1 .. done+k: h_{F_s}(e_j) = sum over t < s of the row sums
        support = np.add.accumulate(rows[:, :k], axis=1)  # np.cumsum, without its wrapper
        if done:  # (0 + x is x: the first chunk needs no offset)
            support += support_e[:, None]
        M = support.max(axis=0)
        # eq. (11) for the same s: alpha(s) = max_i ||f_i^T A^s G||_1 / g_i
        if unit:
            alphas = rows[:, 1:].max(axis=0)
        else:
            faces = (normals @ images.reshape(n, -1)).reshape(-1, m)  # f_i^T (A^(done+i) G), one product
            sums = (np.abs(faces) @ ones).reshape(-1, k + 1)[:, 1:]
            alphas = (sums if square else sums / offsets[:, None]).max(axis=0)
        # eq. (14): alpha / (1 - alpha) * M(s) <= epsilon, written without the division
        hit = np.flatnonzero(alphas <= epsilon / (epsilon + M))
        if hit.size:
            i = int(hit[0])
            chunks.append(images[:, : i + 1])
            gens = np.concatenate(chunks, axis=1).reshape(n, (done + i + 1) * m)
            return done + i + 1, float(alphas[i]), gens, float(M[i])
        chunks.append(images[:, :k])
        support_e, alpha = support[:, -1], float(alphas[-1])
        done += k
        j += 1
    raise SolverError(
        f"mRPI approximation: the accuracy `epsilon` = {epsilon:g} was not reached within "
        f"`max_terms` = {max_terms} terms (alpha = {alpha:.3g} at s = {max_terms}); "
        "raise `max_terms` or `epsilon`."
    )


def _complement(G: FloatArray) -> FloatArray:
    """An orthonormal basis of the orthogonal complement of the column space of ``G``, shape ``(n, n - r)``."""
    n = G.shape[0]
    if G.shape[1] == 0:
        return np.eye(n)
    U, sv, _, info = _lapack().dgesdd(G, compute_uv=1, full_matrices=1)  # np.linalg.svd(G)
    if info > 0:
        raise np.linalg.LinAlgError("SVD did not converge")
    rank = int((sv > 1e-10 * sv.max()).sum())
    return U[:, rank:]


def mrpi_approximation(
    Acl: ArrayLike, W: Zonotope | Box, epsilon: float = 1e-3, max_terms: int = 1000, *, relative: bool = False
) -> MRPIApproximation:
    r"""Invariant outer :math:`\varepsilon`-approximation of the minimal RPI set of ``x+ = Acl x + w``.

    Algorithm 1 of Raković, Kerrigan, Kouramas and Mayne, "Invariant approximations of the
    minimal robust positively invariant set", IEEE TAC 50(3), 2005. The minimal RPI set
    is :math:`F_\infty = \bigoplus_{i \ge 0} A_{cl}^i W`. Writing ``W = c + W_0`` with
    ``W_0`` centred (so :math:`F_\infty = (I - A_{cl})^{-1} c \oplus F_\infty(W_0)`):

    1. for ``s = 1, 2, ...``: :math:`\alpha(s) = \max_i h_{W_0}((A_{cl}^s)^\top f_i) / g_i`
       over the facets :math:`f_i^\top w \le g_i` of ``W_0`` (eq. (11); exact for a
       zonotope) and :math:`M(s) = \max_j h_{F_s}(\pm e_j)` (eq. (13));
    2. stop at the first ``s`` with :math:`\alpha \le \varepsilon / (\varepsilon + M(s))`,
       i.e. :math:`\alpha (1 - \alpha)^{-1} M(s) \le \varepsilon` (eq. (14));
    3. return :math:`Z = (I - A_{cl})^{-1} c \oplus (1 - \alpha)^{-1} F_s`.

    Then ``Z`` is robust positively invariant (Theorem 2) and
    :math:`F_\infty \subseteq Z \subseteq F_\infty \oplus B_\infty(\varepsilon)` (Theorem 3).

    The paper needs ``0`` in the interior of ``W_0``. A disturbance entering through an
    input matrix (the tube's ``B W_u`` with fewer inputs than states) spans a subspace
    only. Then ``W_0`` is widened by ``δ`` times an orthonormal basis ``N`` of the
    missing directions, with :math:`\delta = \varepsilon / (2 \nu \bar M)`, where
    ``ν`` bounds ``N [-1, 1]`` in the infinity norm and :math:`\bar M` bounds
    :math:`h_{F_\infty(B_\infty)}(\pm e_j)` (the algorithm run on the unit box); the
    algorithm runs on the widened set with :math:`\varepsilon / 2`. The widened set
    contains ``W``, so ``Z`` is still invariant for ``W``, and the two halves keep
    :math:`Z \subseteq F_\infty \oplus B_\infty(\varepsilon)`.

    Parameters
    ----------
    Acl : array_like, shape ``(n, n)``
        Schur-stable closed-loop matrix, e.g. ``A + B K``.
    W : Zonotope or Box
        The disturbance set, dimension ``n``.
    epsilon : float
        Accuracy :math:`\varepsilon > 0` in the infinity norm: absolute, as in the paper,
        unless ``relative``.
    max_terms : int
        Upper limit on ``s``.
    relative : bool
        Read ``epsilon`` relative to the size of the set: the absolute accuracy becomes
        ``epsilon * r_n``, with ``r_n`` the infinity-norm radius of
        :math:`F_n = \bigoplus_{i<n} A_{cl}^i W_0`, a lower bound on that of
        :math:`F_\infty(W_0)`. Use it for small disturbance sets (the tube's ``dt B W``),
        where an absolute ``1e-3`` can exceed the set itself.

    Returns
    -------
    MRPIApproximation
        The zonotope (``s`` times as many generators as the disturbance set) with
        ``s``, ``alpha`` and the widening used.

    Raises
    ------
    ValidationError
        When ``Acl`` is not Schur stable.
    SolverError
        When the accuracy is not reached within ``max_terms`` terms.
    """
    A, rho = _closed_loop(Acl)
    Wz = _disturbance(W, A.shape[0])
    eps = check_positive_float("epsilon", epsilon)
    terms = check_positive_int("max_terms", max_terms)
    return _mrpi_checked(A, rho, Wz, eps, terms, relative)


def _mrpi_checked(A: FloatArray, rho: float, Wz: Zonotope, eps: float, terms: int, relative: bool) -> MRPIApproximation:
    """:func:`mrpi_approximation` on checked inputs: ``A`` Schur stable, of spectral radius ``rho``.

    ``Wz`` has the dimension of ``A``, ``eps > 0``, ``terms >= 1``.

    The tube knows ``rho`` from :func:`dlqr`'s own check and skips a second eigenvalue
    computation and the validation of its own arrays.
    """
    n = A.shape[0]
    if Wz.center.any():
        center = np.asarray(np.linalg.solve(np.eye(n) - A, Wz.center), dtype=np.float64)
    else:  # a centred W (the tube's): (I - A)^-1 0 is 0, without the solve
        center = np.zeros(n)
    G = Wz.generators[:, np.abs(Wz.generators).sum(axis=0) > 0]
    if G.shape[1] == 0:  # W is a point: so is every F_s, exactly
        return MRPIApproximation(Zonotope._trusted(center, np.zeros((n, 0))), 0, 0.0, eps, 0.0, rho)
    # one set of powers for the radius, the widening and the main run; the first chunk
    # sized from rho (see _FIRST_DECAY)
    powers_of = _PowerChunks(A, terms, _first_chunk(rho, n, terms))
    powers_of.chunk(0)  # both runs start with it; it also holds A^0 .. A^(n-1) (n <= its size)
    if relative:
        # r_n = max_j h_{F_n}(e_j), summed over A^0 G .. A^(n-1) G
        first = powers_of.table(n - 1).reshape(-1, n) @ G
        eps *= float((np.abs(first) @ np.ones(G.shape[1])).reshape(n, n).sum(axis=1).max())
    N = _complement(G)
    inflation = 0.0
    target = eps
    if N.shape[1]:
        # F_inf(unit box) bounded by the algorithm itself: h_{F_inf} <= M(s) / (1 - alpha)
        _, a_box, _, m_box = _algorithm1(A, _identity(n), 1.0, terms, powers_of)
        m_bar = m_box / (1.0 - a_box)
        nu = float(np.abs(N).sum(axis=1).max())
        inflation = eps / (2.0 * nu * m_bar)
        G = np.concatenate([G, inflation * N], axis=1)
        target = eps / 2.0
    s, alpha, gens, _ = _algorithm1(A, G, target, terms, powers_of)
    gens = gens / (1.0 - alpha)
    return MRPIApproximation(Zonotope._trusted(center, gens), s, alpha, eps, inflation, rho)


def mrpi_outer(
    Acl: ArrayLike, W: Zonotope | Box, epsilon: float = 1e-3, max_terms: int = 1000, *, relative: bool = False
) -> Zonotope:
    r"""The zonotope of :func:`mrpi_approximation`: RPI, within :math:`\varepsilon` of the minimal RPI set.

    See :func:`mrpi_approximation` for the algorithm, the parameters and the errors.
    """
    return mrpi_approximation(Acl, W, epsilon=epsilon, max_terms=max_terms, relative=relative).zonotope


def mrpi_alpha(Acl: ArrayLike, W: Zonotope | Box, s: int) -> float:
    r"""The smallest :math:`\alpha` with :math:`A_{cl}^s W_0 \subseteq \alpha W_0` (eq. (11) of Raković et al.).

    ``W_0`` is ``W`` moved to the origin; it must be full-dimensional.

    Raises
    ------
    ValidationError
        When ``W`` does not span ``R^n`` (no such finite ``alpha`` exists in general).
    """
    A = _square("Acl", Acl)
    Wz = _disturbance(W, A.shape[0])
    k = check_positive_int("s", s)
    G = Wz.generators
    if G.shape[1] < A.shape[0] or np.linalg.matrix_rank(G) < A.shape[0]:
        raise ValidationError("mrpi_alpha needs a full-dimensional `W`; its generators do not span R^n.")
    normals, offsets = _facets(G)
    return _alpha(np.linalg.matrix_power(A, k), G, normals, offsets)


def disturbance_sum(Acl: ArrayLike, W: Zonotope | Box, s: int) -> Zonotope:
    r"""The ``s``-step reachable set from 0, :math:`F_s = \bigoplus_{i=0}^{s-1} A_{cl}^i W`.

    An inner approximation of the minimal RPI set (:math:`F_s \subseteq F_\infty` when
    ``0`` is in ``W``), and exactly the set of states ``x_s`` reachable from ``x_0 = 0``.

    Parameters
    ----------
    Acl : array_like, shape ``(n, n)``
    W : Zonotope or Box
    s : int
        Number of terms, >= 1.
    """
    A = _square("Acl", Acl)
    Wz = _disturbance(W, A.shape[0])
    k = check_positive_int("s", s)
    centers, blocks = [], []
    power = np.eye(A.shape[0])
    for _ in range(k):
        centers.append(power @ Wz.center)
        blocks.append(power @ Wz.generators)
        power = A @ power
    return Zonotope._trusted(np.asarray(np.sum(centers, axis=0), dtype=np.float64), np.concatenate(blocks, axis=1))
