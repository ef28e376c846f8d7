"""Old path of :mod:`milpreach.core.network`, kept as an alias for one release; import the new path."""

import sys

import milpreach.core.network

sys.modules[__name__] = milpreach.core.network
