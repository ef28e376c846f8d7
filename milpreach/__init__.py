"""milpreach: exact and relaxed analysis and robust control of neural network dynamic models.

Relaxed bounds (IBP, CROWN, the recursion of Cheng, Hu and Liu, unrolled CROWN), exact
big-M MILP/MIQP encodings solved with HiGHS, and robust tracking MPC built on both.
"""

from milpreach import errors, systems
from milpreach.bounds import LinearBounds, crown, ibp
from milpreach.bounds.reach import ReachResult, reach
from milpreach.graph import HorizonGraph, build_graph
from milpreach.network import ReLUNetwork
from milpreach.nndm import NNDM
from milpreach.sets import Box, HPolytope, Zonotope, pontryagin_difference
from milpreach.verify import SoundnessReport, check_soundness

__version__ = "0.1.0"

__all__ = [
    "NNDM",
    "Box",
    "HPolytope",
    "HorizonGraph",
    "LinearBounds",
    "ReLUNetwork",
    "ReachResult",
    "SoundnessReport",
    "Zonotope",
    "__version__",
    "build_graph",
    "check_soundness",
    "crown",
    "errors",
    "ibp",
    "pontryagin_difference",
    "reach",
    "systems",
]
