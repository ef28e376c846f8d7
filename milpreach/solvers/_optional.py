"""Optional solver dependencies, imported lazily in one place with an error naming the extra."""

from __future__ import annotations

from typing import Any

from milpreach.core.errors import MissingDependencyError

__all__ = ["has_pyscipopt", "require_pyscipopt"]


def require_pyscipopt() -> Any:
    """Import and return ``pyscipopt``, or raise :class:`MissingDependencyError` naming the extra."""
    try:
        import pyscipopt
    except ImportError:
        raise MissingDependencyError(
            "the SCIP backend needs pyscipopt, which is not installed; install the extra: "
            "pip install 'milpreach[scip]'."
        ) from None
    return pyscipopt


def has_pyscipopt() -> bool:
    """True when pyscipopt can be imported."""
    try:
        require_pyscipopt()
    except MissingDependencyError:
        return False
    return True
