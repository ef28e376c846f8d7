"""milpreach: exact and relaxed analysis and robust control of neural network dynamic models.

Relaxed bounds (IBP, CROWN, the recursion of Cheng, Hu and Liu, unrolled CROWN), exact
big-M MILP/MIQP encodings solved with HiGHS, and robust tracking MPC built on both.
"""

from milpreach import systems
from milpreach.analysis.verify import (
    InvariantCheck,
    SoundnessReport,
    check_exact_hull,
    check_soundness,
    recheck_solution,
)
from milpreach.analysis.vnnlib import PropertyResult, verify_property
from milpreach.bounds import LinearBounds, crown, ibp
from milpreach.bounds.reach import ReachResult, reach
from milpreach.control import (
    MPC,
    CrossValidation,
    RobustTracking,
    StepResult,
    StepStatus,
    Trajectory,
    cross_validate,
    simulate,
)
from milpreach.core import errors
from milpreach.core.graph import HorizonGraph, build_graph
from milpreach.core.network import ReLUNetwork
from milpreach.core.nndm import NNDM
from milpreach.core.sets import Box, HPolytope, Zonotope, pontryagin_difference
from milpreach.core.version import __version__
from milpreach.encoders import Encoding, EncodingMap, MILPModel, NetworkEncoding, encode, encode_network
from milpreach.solvers import MILPResult, SolveStatus

__all__ = [
    "MPC",
    "NNDM",
    "Box",
    "CrossValidation",
    "Encoding",
    "EncodingMap",
    "HPolytope",
    "HorizonGraph",
    "InvariantCheck",
    "LinearBounds",
    "MILPModel",
    "MILPResult",
    "NetworkEncoding",
    "PropertyResult",
    "ReLUNetwork",
    "ReachResult",
    "RobustTracking",
    "SolveStatus",
    "SoundnessReport",
    "StepResult",
    "StepStatus",
    "Trajectory",
    "Zonotope",
    "__version__",
    "build_graph",
    "check_exact_hull",
    "check_soundness",
    "cross_validate",
    "crown",
    "encode",
    "encode_network",
    "errors",
    "ibp",
    "pontryagin_difference",
    "reach",
    "recheck_solution",
    "simulate",
    "systems",
    "verify_property",
]
