"""Old path of :mod:`milpreach.core.sets`, kept as an alias for one release; import the new path."""

import sys

import milpreach.core.sets

sys.modules[__name__] = milpreach.core.sets
