"""Multi-step reachability of an NNDM under bounded control perturbations.

``reach(dyn, x0, us, eps, method)`` bounds ``x_1..x_k`` for ``x_0`` in a box and
``u_i + w_i`` in ``[u_i - eps, u_i + eps]``, by one of the methods in :data:`REACH_METHODS`.
The relaxed methods are registered here; ``exact`` is registered by
:mod:`milpreach.analysis.exact`, the layer that solves MILPs.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

from numpy.typing import ArrayLike

from milpreach.bounds.recursion import (
    ReachResult,
    _check_controls,
    _reach_ibp,
    _reach_per_step,
    _reach_recursion,
    _x0_box,
    control_boxes,
    recursion_bounds,
    stack_boxes,
    step_bounds,
)
from milpreach.bounds.unrolled import reach_unrolled
from milpreach.core.errors import ValidationError
from milpreach.core.nndm import NNDM
from milpreach.core.sets import Box

__all__ = [
    "REACH_METHODS",
    "ReachResult",
    "control_boxes",
    "reach",
    "reach_boxes",
    "recursion_bounds",
    "register_reach_method",
    "stack_boxes",
    "step_bounds",
]

# Layers above this one add theirs through register_reach_method.
#: name -> function(dyn, x0: Box, controls: list[Box], **options) -> ReachResult.
#: A new method is one entry here.
REACH_METHODS: dict[str, Callable[..., ReachResult]] = {
    "ibp": _reach_ibp,
    "per-step": _reach_per_step,
    "recursion": _reach_recursion,
    "unrolled": reach_unrolled,
}

_NO_OPTIONS = {"ibp", "per-step", "recursion"}


def register_reach_method(name: str, fn: Callable[..., ReachResult]) -> None:
    """Make ``fn`` available as ``reach(..., method=name)``.

    ``fn(dyn, x0: Box, controls: list[Box], **options) -> ReachResult`` receives validated
    input. Layers above ``bounds`` (the exact method of :mod:`milpreach.analysis.exact`)
    register themselves here, so that this module never imports upwards.
    """
    if not isinstance(name, str) or not name:
        raise ValidationError(f"`name` must be a non-empty string; got {name!r}.")
    if not callable(fn):
        raise TypeError(f"`fn` must be callable; got {type(fn).__name__}.")
    REACH_METHODS[name] = fn


def reach_boxes(dyn: NNDM, x0: Box, controls: Sequence[Box], method: str = "recursion", **options: Any) -> ReachResult:
    """Like :func:`reach`, with the control boxes given directly (one Box per step)."""
    if method not in REACH_METHODS:
        raise ValidationError(f"`method` must be one of {sorted(REACH_METHODS)}; got {method!r}.")
    if method in _NO_OPTIONS and options:
        raise TypeError(f"reach(method={method!r}) takes no options; got {', '.join(sorted(options))}.")
    box = _x0_box(dyn, x0)
    return REACH_METHODS[method](dyn, box, _check_controls(dyn, controls), **options)


def reach(
    dyn: NNDM, x0: Box | ArrayLike, us: ArrayLike, eps: ArrayLike, method: str = "recursion", **options: Any
) -> ReachResult:
    r"""Bound ``x_1..x_k`` of ``x_{i+1} = x_i + dt f(x_i, u_i + w_i)``, ``|w_i| <= eps``.

    Parameters
    ----------
    dyn : NNDM
    x0 : Box or array_like, shape ``(n_x,)``
        Initial state box (a point is the degenerate box).
    us : array_like, shape ``(k, n_u)``
        Nominal controls; step ``i`` takes any input in ``[u_i - eps, u_i + eps]``.
    eps : float or array_like, shape ``(n_u,)`` or ``(k, n_u)``
        Perturbation radius (>= 0).
    method : {"ibp", "per-step", "recursion", "unrolled", "exact"}
        ``ibp``: interval arithmetic, wrapped every step. ``per-step``: one-step CROWN,
        concretized every step. ``recursion``: the paper's Theorem 1 + Corollary 1 (bounds
        linear in ``(x_0, u_0..u_{k-1})``, no intermediate wrapping). ``unrolled``:
        one-shot CROWN over the horizon graph. ``exact``: min/max of every coordinate by
        MILP (HiGHS).
    **options
        Passed to the method (``exact`` and ``unrolled`` only); unknown options are errors.

    Returns
    -------
    ReachResult

    References
    ----------
    Cheng, Hu, Liu, "Robust Tracking Control with Neural Network Dynamic Models under
    Input Perturbations", Theorem 1 and Corollary 1.
    """
    box = _x0_box(dyn, x0)
    return reach_boxes(dyn, box, control_boxes(dyn, us, eps), method, **options)
