"""Input validation shared by every public entry point.

Each helper returns a canonical, C-contiguous float64 array (or a float) and raises a
typed error whose message names the argument, the expectation and the value found.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from milpreach.core.errors import ShapeError, ValidationError

FloatArray = NDArray[np.float64]

__all__ = [
    "FloatArray",
    "as_float_array",
    "as_matrix",
    "as_vector",
    "check_finite",
    "check_no_kwargs",
    "check_nonneg_float",
    "check_positive_float",
    "check_positive_int",
    "readonly",
]


def readonly(a: FloatArray) -> FloatArray:
    """Return ``a`` with its write flag cleared (a view when ``a`` is writeable)."""
    if a.flags.writeable:
        a = a.view()
        a.flags.writeable = False
    return a


def as_float_array(name: str, value: ArrayLike) -> FloatArray:
    """Convert ``value`` to a float64 array, naming ``name`` when it cannot be converted."""
    try:
        arr = np.array(value, dtype=np.float64, copy=True)
    except (TypeError, ValueError) as exc:
        raise ValidationError(
            f"`{name}` must be an array of real numbers; got {type(value).__name__}: {exc}."
        ) from None
    return arr


def check_finite(name: str, arr: FloatArray) -> FloatArray:
    """Raise when ``arr`` holds NaN or infinity, naming the first bad entry."""
    bad = ~np.isfinite(arr)
    if bad.any():
        idx = tuple(int(i) for i in np.argwhere(bad)[0])
        where = f"[{', '.join(map(str, idx))}]" if idx else ""
        raise ValidationError(f"`{name}` must be finite; `{name}{where}` is {arr[idx] if idx else arr.item()}.")
    return arr


def as_vector(name: str, value: ArrayLike, size: int | None = None, *, finite: bool = True) -> FloatArray:
    """A 1-D float64 array of length ``size`` (any length when ``size`` is None)."""
    arr = as_float_array(name, value)
    if arr.ndim == 0:
        arr = arr.reshape(1)
    if arr.ndim != 1:
        raise ShapeError(f"`{name}` must be 1-D; got shape {arr.shape}.")
    if size is not None and arr.shape[0] != size:
        raise ShapeError(f"`{name}` has length {arr.shape[0]}; expected {size}.")
    if finite:
        check_finite(name, arr)
    return np.ascontiguousarray(arr)


def as_matrix(
    name: str, value: ArrayLike, shape: tuple[int | None, int | None] | None = None, *, finite: bool = True
) -> FloatArray:
    """A 2-D float64 array; ``shape`` entries that are None are not checked."""
    arr = as_float_array(name, value)
    if arr.ndim != 2:
        raise ShapeError(f"`{name}` must be 2-D; got shape {arr.shape}.")
    if shape is not None:
        for axis, want in enumerate(shape):
            if want is not None and arr.shape[axis] != want:
                expected = tuple("*" if s is None else s for s in shape)
                raise ShapeError(f"`{name}` has shape {arr.shape}; expected {expected}.")
    if finite:
        check_finite(name, arr)
    return np.ascontiguousarray(arr)


def check_nonneg_float(name: str, value: Any) -> float:
    """A finite float >= 0."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValidationError(f"`{name}` must be a finite number >= 0; got {value!r}.") from None
    if not np.isfinite(v) or v < 0:
        raise ValidationError(f"`{name}` must be a finite number >= 0; got {value!r}.")
    return v


def check_positive_float(name: str, value: Any) -> float:
    """A finite float > 0."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValidationError(f"`{name}` must be a finite number > 0; got {value!r}.") from None
    if not np.isfinite(v) or v <= 0:
        raise ValidationError(f"`{name}` must be a finite number > 0; got {value!r}.")
    return v


def check_positive_int(name: str, value: Any) -> int:
    """An int >= 1 (bools refused)."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise ValidationError(f"`{name}` must be an integer >= 1; got {value!r}.")
    return int(value)


def check_no_kwargs(func: str, kwargs: dict[str, Any], known: Sequence[str] | None = None) -> None:
    """Unknown keyword arguments are errors, not silently ignored.

    Without ``known`` the message reads like Python's own (``f() got unexpected keyword
    argument(s): a, b.``); with it, ``func`` names an owner of options and the message
    lists the options it takes.
    """
    if kwargs:
        names = ", ".join(sorted(kwargs))
        if known is not None:
            raise TypeError(f"{func} got unexpected option(s) {names}; its options are {', '.join(known)}.")
        raise TypeError(f"{func}() got unexpected keyword argument(s): {names}.")
