"""Old path of :mod:`milpreach.core.graph`, kept as an alias for one release; import the new path."""

import sys

import milpreach.core.graph

sys.modules[__name__] = milpreach.core.graph
