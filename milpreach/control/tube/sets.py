"""Tube MPC, the paper's baseline (Problem 2): the tube sets at each step and the IPOPT formulation.

:func:`tube_sets_at` linearizes the NNDM, computes the LQR gain and the outer mRPI set
``Z_k`` and tightens the constraints; any solver's tube formulation can use it.
"""

from __future__ import annotations

import threading
import time
import weakref
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from milpreach.control.problem import RobustTracking, state_constraint_blocks
from milpreach.control.tube.mrpi import _check_symmetric, _dlqr_checked, _mrpi_checked
from milpreach.core.blas import blas_single_threaded
from milpreach.core.errors import ShapeError, SolverError, ValidationError
from milpreach.core.sets import Box, HPolytope, Zonotope, shrunk_box
from milpreach.core.validation import (
    FloatArray,
    as_matrix,
    as_vector,
    check_positive_float,
    check_positive_int,
    readonly,
)

__all__ = ["TubeSets", "linearize", "tube_sets_at", "tube_sets_from_linearization"]


def linearize(prob: RobustTracking, x: ArrayLike, u: ArrayLike) -> tuple[FloatArray, FloatArray]:
    r"""The linearization of the paper's tube MPC at ``(x, u)``.

    :math:`A = I + dt\, \partial f/\partial x` and :math:`B = dt\, \partial f/\partial u`.

    Uses :meth:`ReLUNetwork.jacobian` (a ReLU at its kink counts as inactive).

    Returns
    -------
    A : ndarray, shape ``(n_x, n_x)``
    B : ndarray, shape ``(n_x, n_u)``
    """
    nx = prob.state_dim
    xv = as_vector("x", x, nx)
    uv = as_vector("u", u, prob.control_dim)
    J = prob.dyn.net.jacobian(np.concatenate([xv, uv]))
    dt = prob.dyn.dt
    return readonly(np.eye(nx) + dt * J[:, :nx]), readonly(dt * J[:, nx:])


def _tightened_empty(P: HPolytope, shrink: FloatArray) -> bool:
    """Whether ``{x : H x <= h - shrink}`` (``P ⊖ Z``) is empty.

    A witness first: when the origin satisfies every row (the usual case, ``X`` holds the
    origin and ``Z`` is small) the set is not empty, without the feasibility LP that
    ``pontryagin_difference`` solves.
    """
    if np.all(shrink <= P.h):
        return False
    return HPolytope._trusted(P.H, P.h - shrink).is_empty()


@dataclass(frozen=True, eq=False)
class TubeSets:
    r"""The tube of one step: gain, invariant set and tightened constraints.

    Attributes
    ----------
    A, B : ndarray, shapes ``(n_x, n_x)``, ``(n_x, n_u)``
        The linearization (:func:`linearize`).
    K : ndarray, shape ``(n_u, n_x)``
        LQR gain with ``u = û + K (x - x̂)`` (``A + B K`` Schur stable).
    Z : Zonotope
        Outer approximation of the minimal RPI set of ``e+ = (A + B K) e + B w``, ``w ∈ W``.
    state_shrink : tuple of ndarray
        Per block of :func:`~milpreach.control.problem.state_constraint_blocks`, the
        support :math:`h_Z(H_j)` of every row: ``x̂_i ∈ X ⊖ Z`` is ``H x̂_i <= h - shrink``.
    controls : Box or None
        ``U ⊖ K Z ⊖ W``; None when it is empty.
    state_empty : bool
        True when some ``X ⊖ Z`` (or ``X_f ⊖ Z``) is empty.
    set_time : float
        Seconds for the linearization, the gain, ``Z`` and the tightened constraints.
    info : dict
        ``mrpi_terms`` (``s``), ``mrpi_alpha``, ``spectral_radius`` of ``A + B K``.
    """

    A: FloatArray
    B: FloatArray
    K: FloatArray
    Z: Zonotope
    state_shrink: tuple[FloatArray, ...]
    controls: Box | None
    state_empty: bool
    set_time: float
    info: dict[str, Any]


#: Linearizations whose sets :func:`tube_sets_at` keeps per problem (the TubeIpopt default).
SET_CACHE_SIZE = 64


@dataclass(eq=False)
class _ProblemData:
    """What the tube sets of one problem share across steps: computed once, then only read.

    ``w_upper``, ``w_lower`` are the supports :math:`h_W(e_i)`, :math:`h_W(-e_i)` of the
    disturbance box as :func:`~milpreach.core.sets.pontryagin_difference` computes them
    (``W.center + W.radius`` and ``-W.center + W.radius``). ``sets`` maps a
    linearization (the bytes of ``A``, ``B`` and the mRPI options) to its
    :class:`TubeSets`, or to the type and message of the error it raised.
    """

    W: Zonotope
    blocks: list[tuple[HPolytope, int]]
    lqr_error: str | None
    w_upper: FloatArray
    w_lower: FloatArray
    sets: OrderedDict[tuple[bytes, float, bool, int], TubeSets | tuple[type[Exception], str]] = field(
        default_factory=OrderedDict
    )
    lock: threading.Lock = field(default_factory=threading.Lock)


# RobustTracking is frozen and hashed by identity: the data lives as long as its problem
_PROBLEMS: weakref.WeakKeyDictionary[RobustTracking, _ProblemData] = weakref.WeakKeyDictionary()
_PROBLEMS_LOCK = threading.Lock()


def _problem_data(prob: RobustTracking) -> _ProblemData:
    with _PROBLEMS_LOCK:
        data = _PROBLEMS.get(prob)
        if data is None:
            try:  # dlqr's checks of Q and R (R > 0 for LQR; a problem allows R >= 0), once
                _check_symmetric("Q", prob.Q, definite=False)
                _check_symmetric("R", prob.R, definite=True)
                lqr_error = None
            except ValidationError as exc:
                lqr_error = str(exc)
            W = prob.W
            data = _ProblemData(
                Zonotope.from_box(W),
                state_constraint_blocks(prob),
                lqr_error,
                readonly(W.center + W.radius),
                readonly(-W.center + W.radius),
            )
            _PROBLEMS[prob] = data
        return data


def _controls(U: Box, up: FloatArray, down: FloatArray, data: _ProblemData) -> Box | None:
    """``U ⊖ S ⊖ W`` from the supports of ``S`` (``up``: :math:`h_S(e_i)`, ``down``: :math:`h_S(-e_i)`).

    Two :func:`~milpreach.core.sets.shrunk_box` in a row; when no bound crosses in either (the usual case) the
    same numbers are formed once, without the intermediate box.
    """
    hi = U.upper - up
    lo = U.lower + down
    hi_w = hi - data.w_upper
    lo_w = lo + data.w_lower
    if np.isfinite(hi_w).all() and np.isfinite(lo_w).all() and (lo <= hi).all() and (lo_w <= hi_w).all():
        return Box._trusted(lo_w, hi_w)
    U1 = shrunk_box(U.lower, U.upper, up, down)
    return None if U1 is None else shrunk_box(U1.lower, U1.upper, data.w_upper, data.w_lower)


def tube_sets_at(
    prob: RobustTracking,
    x: ArrayLike,
    u: ArrayLike,
    *,
    epsilon: float = 1e-2,
    relative: bool = True,
    max_terms: int = 5000,
    cache: bool = True,
) -> TubeSets:
    r"""Problem 2's sets at ``x_k``, linearizing at ``(x_k, u_{k-1})``.

    1. :math:`A, B` from :func:`linearize`;
    2. :math:`K` = ``dlqr(A, B, Q, R)`` (``u = K x`` convention);
    3. :math:`Z_k` = outer mRPI set of :math:`A + BK` with disturbance :math:`B W`
       (Raković et al. 2005, :func:`milpreach.control.tube.mrpi.mrpi_approximation`),
       a zonotope;
    4. :math:`X \ominus Z_k` by support functions (one :math:`h_{Z}(H_j)` per row of
       ``X``), :math:`U \ominus K Z_k \ominus W` as a box.

    Steps 2-4 are a deterministic function of ``(A, B)``, and the ReLU network's Jacobian
    is constant on each activation region, so closed-loop steps often repeat ``(A, B)``
    bytewise (35 of 41 steps of a benchmark episode on the shipped Pendulum, 28 of 41 on DubinsCar). With
    ``cache`` the sets of the last :data:`SET_CACHE_SIZE` linearizations of ``prob``
    (and their errors) are kept, for as long as ``prob`` lives, and a repeat returns the
    same numbers without the DARE and the mRPI sum.

    Parameters
    ----------
    prob : RobustTracking
    x : array_like, shape ``(n_x,)``
    u : array_like, shape ``(n_u,)``
        The linearization control (the previous applied control).
    epsilon, relative, max_terms
        Accuracy of the mRPI approximation (see ``mrpi_approximation``); by default 1%
        of the size of the set.
    cache : bool
        Reuse the sets of a linearization already seen for ``prob`` (default True);
        ``info["sets_cached"]`` says whether they were.

    Raises
    ------
    ValidationError
        When LQR finds no stabilizing gain (e.g. the model ignores ``u`` at this point,
        or ``R`` is singular).
    SolverError
        When the mRPI accuracy is not reached within ``max_terms``.
    """
    t0 = time.perf_counter()
    eps = check_positive_float("epsilon", epsilon)
    terms = check_positive_int("max_terms", max_terms)
    A, B = linearize(prob, x, u)
    data = _problem_data(prob)
    if not cache:
        return _timed(_fresh_sets(prob, data, A, B, eps, bool(relative), terms, t0), t0, cached=False)
    key = (A.tobytes() + B.tobytes(), eps, bool(relative), terms)
    with data.lock:
        found = data.sets.get(key)
        if found is not None:
            data.sets.move_to_end(key)
    if found is None:
        try:
            found = _fresh_sets(prob, data, A, B, eps, bool(relative), terms, t0)
        except (ValidationError, SolverError) as exc:
            found = (type(exc), str(exc))
            with data.lock:
                data.sets[key] = found
                while len(data.sets) > SET_CACHE_SIZE:
                    data.sets.popitem(last=False)
            raise
        with data.lock:
            data.sets[key] = found
            while len(data.sets) > SET_CACHE_SIZE:
                data.sets.popitem(last=False)
        cached = False
    elif isinstance(found, tuple):
        kind, message = found
        raise kind(message)
    else:
        cached = True
    return _timed(found, t0, cached=cached)


def _timed(tube: TubeSets, t0: float, *, cached: bool) -> TubeSets:
    """A copy of ``tube`` with the time since ``t0`` and ``info["sets_cached"]``.

    The info is a fresh dict, so the cache's entry stays as stored.
    """
    info = {**tube.info, "sets_cached": cached}
    set_time = time.perf_counter() - t0
    return TubeSets(tube.A, tube.B, tube.K, tube.Z, tube.state_shrink, tube.controls, tube.state_empty, set_time, info)


def tube_sets_from_linearization(
    prob: RobustTracking,
    A: FloatArray,
    B: FloatArray,
    *,
    epsilon: float = 1e-2,
    relative: bool = True,
    max_terms: int = 5000,
) -> TubeSets:
    r"""Steps 2-4 of :func:`tube_sets_at` for a given linearization ``A`` ``(n_x, n_x)``, ``B`` ``(n_x, n_u)``.

    A deterministic function of ``(A, B)`` and the problem: the ReLU network's Jacobian is
    constant on each activation region, so consecutive steps often have the very same
    ``(A, B)`` and :class:`TubeIpopt` reuses the sets (keyed by their exact bytes).
    ``set_time`` is the time of these steps only. Always computed afresh (the cache is
    :func:`tube_sets_at`'s). Raises as :func:`tube_sets_at`.
    """
    t0 = time.perf_counter()
    nx, nu = prob.state_dim, prob.control_dim
    A, B = readonly(as_matrix("A", A)), readonly(as_matrix("B", B))
    if A.shape != (nx, nx) or B.shape != (nx, nu):
        raise ShapeError(f"`A` and `B` have shapes {A.shape} and {B.shape}; expected ({nx}, {nx}) and ({nx}, {nu}).")
    eps = check_positive_float("epsilon", epsilon)
    terms = check_positive_int("max_terms", max_terms)
    return _fresh_sets(prob, _problem_data(prob), A, B, eps, bool(relative), terms, t0)


def _fresh_sets(
    prob: RobustTracking,
    data: _ProblemData,
    A: FloatArray,
    B: FloatArray,
    eps: float,
    relative: bool,
    terms: int,
    t0: float,
) -> TubeSets:
    """Steps 2-4 on checked inputs (``A``, ``B`` read-only, finite, of the problem's shapes).

    ``set_time`` counts from ``t0``.
    """
    if data.lqr_error is not None:
        raise ValidationError(data.lqr_error)
    with blas_single_threaded():
        K, _, rho = _dlqr_checked(A, B, prob.Q, prob.R)
        W = data.W  # B W, as W.linear_map(B) computes it, without re-validating B
        approx = _mrpi_checked(A + B @ K, rho, Zonotope._trusted(B @ W.center, B @ W.generators), eps, terms, relative)
        Z = approx.zonotope
        c, G = Z.center, Z.generators
        # A centred W gives a centred Z (the tube's): then the products with c are zeros,
        # and adding them changes no bit of the sums of absolute values below
        centred = not c.any()
        # h_Z(H_j) for every row: Zonotope.support's formula, without re-validating the rows
        shrink = tuple(
            readonly(np.abs(P.H @ G).sum(axis=1) if centred else P.H @ c + np.abs(P.H @ G).sum(axis=1))
            for P, _ in data.blocks
        )
        empty = any(_tightened_empty(P, s) for (P, _), s in zip(data.blocks, shrink, strict=True))
        # U ⊖ K Z ⊖ W: K Z's supports along ±e_i are K c ± the row sums of |K G|
        spread = np.abs(K @ G).sum(axis=1)
        if centred:
            controls = _controls(prob.U, spread, spread, data)
        else:
            Kc = K @ c
            controls = _controls(prob.U, Kc + spread, -Kc + spread, data)
    info = {"mrpi_terms": approx.s, "mrpi_alpha": approx.alpha, "spectral_radius": approx.spectral_radius}
    return TubeSets(A, B, K, Z, shrink, controls, empty, time.perf_counter() - t0, info)
