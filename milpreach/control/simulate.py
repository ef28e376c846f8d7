"""Closed-loop simulation of a robust tracking controller under sampled input perturbations.

:func:`simulate` runs an :class:`~milpreach.control.mpc.MPC` on the NNDM (or any plant)
with ``w_k`` uniform on ``W`` and returns a :class:`~milpreach.control.results.Trajectory`.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from milpreach.control.mpc import MPC
from milpreach.control.problem import RobustTracking
from milpreach.control.results import StepResult, Trajectory
from milpreach.core import tolerances as tol
from milpreach.core.errors import ShapeError, ValidationError
from milpreach.core.sets import Box
from milpreach.core.validation import FloatArray, as_float_array, as_vector, check_finite, check_positive_int

__all__ = ["reference_window", "simulate", "violation_tolerance"]

Plant = Callable[[FloatArray, FloatArray], ArrayLike]
RefFunction = Callable[[int, FloatArray], ArrayLike]


def reference_window(refs: FloatArray, k: int, horizon: int) -> FloatArray:
    """Rows ``k..k+N`` of a reference array ``(T, n_x)``, the last row repeated past the end."""
    idx = np.minimum(np.arange(k, k + horizon + 1), refs.shape[0] - 1)
    return refs[idx]


def violation_tolerance(prob: RobustTracking) -> float:
    """``1e-9 × (1 + scale of X)``: a state this close to ``X`` is not counted as a violation.

    IPOPT meets constraints to about 1e-9 of their scale, so a robust step can land a
    rounding error outside a boundary it was steered onto.
    """
    X = prob.X
    bounds = np.concatenate([X.lower, X.upper]) if isinstance(X, Box) else X.h
    return tol.STATE_CONSTRAINT * (1.0 + float(np.abs(bounds).max(initial=0.0)))


def _reference_array(refs: ArrayLike, nx: int) -> FloatArray:
    arr = as_float_array("refs", refs)
    if arr.ndim == 1 and arr.shape[0] == nx:
        arr = arr[None, :]
    if arr.ndim != 2 or arr.shape[1] != nx or arr.shape[0] == 0:
        raise ShapeError(
            f"`refs` has shape {arr.shape}; expected (T, {nx}) with T >= 1 (row k is r_k), "
            f"a single ({nx},) reference, or a callable (k, x_k) -> (N + 1, {nx}) array."
        )
    return check_finite("refs", arr)


def simulate(
    ctl: MPC,
    x0: ArrayLike,
    refs: ArrayLike | RefFunction,
    steps: int = 50,
    seed: int | np.random.Generator | None = 0,
    plant: Plant | None = None,
    *,
    progress: bool = False,
) -> Trajectory:
    r"""Run ``ctl`` in closed loop for ``steps`` steps with perturbations ``w_k ~ U(W)``.

    At step ``k``: ``refs_k`` (``r_k..r_{k+N}``), ``u_k = ctl.solve(x_k, refs_k).u``, then
    ``x_{k+1} = plant(x_k, u_k + w_k)`` (default: the NNDM,
    :math:`x_k + dt\, f(x_k, u_k + w_k)`). The applied control is not clipped: ``naive``
    may push ``u_k + w_k`` out of ``U``, and the plant takes it as it is.

    Parameters
    ----------
    ctl : MPC
        The controller; it is :meth:`~milpreach.control.mpc.MPC.reset` first.
    x0 : array_like, shape ``(n_x,)``
    refs : array_like or callable
        An array ``(T, n_x)`` whose row ``k`` is ``r_k`` (rows ``k..k+N`` are used at step
        ``k``, the last row repeated past the end; a single ``(n_x,)`` row is a constant
        reference), or a callable ``(k, x_k) -> (N + 1, n_x)`` (a planner, e.g.
        ``System.planner``).
    steps : int
        Number of closed-loop steps ``T >= 1``.
    seed : int, Generator or None
        Seeds ``numpy.random.default_rng``; all ``T`` perturbations are drawn before the
        run, so two controllers given the same seed see the same ``w``.
    plant : callable, optional
        ``plant(x, u_perturbed) -> x_next`` with shapes ``(n_x,), (n_u,) -> (n_x,)``, for
        model-mismatch studies (e.g. ``System.true_step``).
    progress : bool
        Show a tqdm progress bar.

    Returns
    -------
    Trajectory
        With step ``k`` scored against ``refs_k[1]`` (the reference for ``x_{k+1}``):
        per-step cost :math:`(x_{k+1} - r_{k+1})^\top Q (x_{k+1} - r_{k+1}) + u_k^\top R u_k`,
        error :math:`\lVert x_{k+1} - r_{k+1} \rVert_2`, and a violation flag when
        ``x_{k+1} ∉ X`` (beyond :func:`violation_tolerance`).

    Raises
    ------
    ValidationError
        When the plant returns a non-finite state.
    """
    if not isinstance(ctl, MPC):
        raise TypeError(f"`ctl` must be an MPC controller; got {type(ctl).__name__}.")
    prob = ctl.prob
    nx, nu, N = prob.state_dim, prob.control_dim, prob.horizon
    x = as_vector("x0", x0, nx)
    T = check_positive_int("steps", steps)
    if plant is not None and not callable(plant):
        raise TypeError(f"`plant` must be a callable (x, u) -> x_next; got {type(plant).__name__}.")
    ref_fn: RefFunction | None = None
    ref_arr: FloatArray | None = None
    if callable(refs):
        ref_fn = refs
    else:
        ref_arr = _reference_array(refs, nx)
    rng = np.random.default_rng(seed)
    ws = rng.uniform(-prob.eps, prob.eps, size=(T, nu))

    states = np.empty((T + 1, nx))
    states[0] = x
    controls = np.empty((T, nu))
    nominal = np.empty((T, N, nu))
    references = np.empty((T, N + 1, nx))
    results: list[StepResult] = []
    ctl.reset()
    iterator: Any = range(T)
    if progress:
        from tqdm.auto import tqdm

        iterator = tqdm(iterator, desc=f"{ctl.formulation}/{ctl.solver}", leave=False)
    for k in iterator:
        if ref_fn is not None:
            r = prob.check_refs(ref_fn(k, x.copy()), name=f"refs({k}, x)")
        else:
            assert ref_arr is not None
            r = reference_window(ref_arr, k, N)
        step = ctl.solve(x, r)
        u = np.asarray(step.u, dtype=np.float64)
        if plant is None:
            x_next = prob.dyn.step(x, u, ws[k])
        else:
            x_next = as_float_array(f"plant(x_{k}, u_{k} + w_{k})", plant(x.copy(), u + ws[k]))
            if x_next.shape != (nx,):
                raise ShapeError(
                    f"`plant` returned shape {x_next.shape} at step {k}; expected ({nx},), the next state."
                )
        if not np.all(np.isfinite(x_next)):
            raise ValidationError(f"the plant returned a non-finite state at step {k}: {x_next.tolist()}.")
        states[k + 1] = x_next
        controls[k] = u
        nominal[k] = step.u_nominal
        references[k] = r
        results.append(step)
        x = x_next

    targets = references[:, 1]
    nxt = states[1:]
    stage = prob.stage_cost(nxt, controls, targets)
    errors = np.linalg.norm(nxt - targets, axis=1)
    flags = ~np.asarray(prob.X.contains(nxt, tol=violation_tolerance(prob)), dtype=bool)
    return Trajectory(
        states=states,
        controls=controls,
        nominal_controls=nominal,
        perturbations=ws,
        references=references,
        stage_costs=np.atleast_1d(stage),
        errors=errors,
        violation_flags=flags,
        steps=tuple(results),
        set_areas=np.array([s.set_area for s in results]),
        set_times=np.array([s.set_time for s in results]),
        solve_times=np.array([s.solve_time for s in results]),
    )
