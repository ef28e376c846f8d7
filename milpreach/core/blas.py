"""BLAS thread limits: the small dense products of the MPC steps run on one BLAS thread.

Matrices of a few rows are where BLAS threads only cost: woken threads keep spinning
through the Python that follows, and on a shared machine the spin can cost more than the
product. threadpoolctl sets and restores the limit of every BLAS library loaded.
"""

from __future__ import annotations

import contextlib
import sys
import threading
from collections.abc import Iterator
from typing import Any

from threadpoolctl import ThreadpoolController

__all__ = ["blas_single_threaded"]

# Packages that load their own BLAS; the libraries are listed again once one more is imported.
_BLAS_PACKAGES = ("numpy", "scipy.linalg", "casadi")
_blas_lock = threading.Lock()
_blas_controller: tuple[frozenset[str], ThreadpoolController] | None = None
_blas_depth = 0
_blas_limit: Any = None


def _controller() -> ThreadpoolController:
    """threadpoolctl's view of the BLAS libraries loaded, rebuilt when a BLAS-carrying package was imported since."""
    global _blas_controller
    import scipy.linalg  # noqa: F401 - loads SciPy's OpenBLAS, which solve_discrete_are uses

    present = frozenset(name for name in _BLAS_PACKAGES if name in sys.modules)
    if _blas_controller is None or _blas_controller[0] != present:
        _blas_controller = (present, ThreadpoolController())
    return _blas_controller[1]


@contextlib.contextmanager
def blas_single_threaded() -> Iterator[None]:
    """Run the block with every loaded BLAS limited to one thread (threadpoolctl), then restore the counts.

    The results are the same numbers: only the thread count changes. Nested and concurrent
    uses share one limit; the last one out restores the counts.
    """
    global _blas_depth, _blas_limit
    with _blas_lock:
        if _blas_depth == 0:
            _blas_limit = _controller().limit(limits=1, user_api="blas")
        _blas_depth += 1
    try:
        yield
    finally:
        with _blas_lock:
            _blas_depth -= 1
            if _blas_depth == 0:
                _blas_limit.restore_original_limits()
                _blas_limit = None
