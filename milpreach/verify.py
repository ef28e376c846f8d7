"""Old path of :mod:`milpreach.analysis.verify`, kept as an alias for one release; import the new path."""

import sys

import milpreach.analysis.verify

sys.modules[__name__] = milpreach.analysis.verify
