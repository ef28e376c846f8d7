"""Old path of :mod:`milpreach.core.errors`, kept as an alias for one release; import the new path."""

import sys

import milpreach.core.errors

sys.modules[__name__] = milpreach.core.errors
