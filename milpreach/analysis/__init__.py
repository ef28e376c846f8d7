"""Analysis built on the encoders and solvers: exact reachability and the soundness reports.

Importing this package registers ``reach(method="exact")`` (:mod:`milpreach.analysis.exact`).
"""

from milpreach.analysis.exact import check_condensed_solution, check_solution, reach_exact
from milpreach.analysis.verify import (
    InvariantCheck,
    SoundnessReport,
    check_exact_hull,
    check_miqp,
    check_soundness,
    recheck_solution,
)

__all__ = [
    "InvariantCheck",
    "SoundnessReport",
    "check_condensed_solution",
    "check_exact_hull",
    "check_miqp",
    "check_solution",
    "check_soundness",
    "reach_exact",
    "recheck_solution",
]
