"""milpreach: exact and relaxed analysis and robust control of neural network dynamic models.

Relaxed bounds (IBP, CROWN, the recursion of Cheng, Hu and Liu, unrolled CROWN), exact
big-M MILP/MIQP encodings solved with HiGHS, and robust tracking MPC built on both.
"""

from milpreach import errors
from milpreach.bounds import LinearBounds, crown, ibp
from milpreach.bounds.reach import ReachResult, reach
from milpreach.network import ReLUNetwork
from milpreach.nndm import NNDM
from milpreach.sets import Box

__version__ = "0.1.0"

__all__ = [
    "NNDM",
    "Box",
    "LinearBounds",
    "ReLUNetwork",
    "ReachResult",
    "__version__",
    "crown",
    "errors",
    "ibp",
    "reach",
]
