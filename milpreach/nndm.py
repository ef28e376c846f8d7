"""Old path of :mod:`milpreach.core.nndm`, kept as an alias for one release; import the new path."""

import sys

import milpreach.core.nndm

sys.modules[__name__] = milpreach.core.nndm
