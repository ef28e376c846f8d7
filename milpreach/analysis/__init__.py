"""Analysis built on the encoders and solvers: exact reachability, soundness reports, VNN-LIB properties.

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
from milpreach.analysis.vnnlib import PropertyResult, VnnlibProperty, parse_vnnlib, verify_property

__all__ = [
    "InvariantCheck",
    "PropertyResult",
    "SoundnessReport",
    "VnnlibProperty",
    "check_condensed_solution",
    "check_exact_hull",
    "check_miqp",
    "check_solution",
    "check_soundness",
    "parse_vnnlib",
    "reach_exact",
    "recheck_solution",
    "verify_property",
]
