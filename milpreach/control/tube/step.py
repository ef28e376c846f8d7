"""What the tube baseline's steps share, whichever solver they use: options, sets, re-check, feedback law.

``("tube", "ipopt")`` and ``("tube", "highs")`` solve the same Problem 2; they inherit
:class:`TubeStep` beside their solver's step class.
"""

from __future__ import annotations

import time
from collections import OrderedDict
from typing import Any, ClassVar

import numpy as np

from milpreach.control.polish import bounds_violation, state_violation
from milpreach.control.problem import RobustTracking
from milpreach.control.step import Check, PreparedStep
from milpreach.control.tube.sets import TubeSets, _fresh_sets, _problem_data, linearize
from milpreach.core.errors import SolverError, ValidationError
from milpreach.core.validation import FloatArray, check_positive_float, check_positive_int

__all__ = ["TubeStep"]


class TubeStep:
    r"""Problem 2's sets at each step (cached per controller), the re-check and the feedback law.

    Attributes
    ----------
    mrpi_epsilon : float
        Accuracy of ``Z_k`` (default 1e-2).
    mrpi_relative : bool
        Read ``mrpi_epsilon`` relative to the size of the set (default True).
    mrpi_max_terms : int
        Limit on the number of Minkowski terms (default 5000; a nearly uncontrollable
        linearization, e.g. the car at rest, needs over 1000).
    set_cache : int
        How many linearizations' sets to keep (default 64; 0: none). The sets are a
        deterministic function of ``(A, B)``, which is constant on each activation region
        of the network, so a step whose ``(A, B)`` is bytewise one already seen reuses its
        sets: the same numbers, without the DARE and the mRPI sum.
        ``info["sets_cached"]`` says which steps did.

    Notes
    -----
    No stabilizing gain or no mRPI set: status FALLBACK. An empty ``X ⊖ Z_k`` or
    ``U ⊖ K Z_k ⊖ W``: status INFEASIBLE. Both apply the documented fallback.
    """

    #: The options the tube adds to its solver's.
    tube_options: ClassVar[tuple[str, ...]] = ("mrpi_epsilon", "mrpi_max_terms", "mrpi_relative", "set_cache")

    prob: RobustTracking

    def __init__(
        self,
        prob: RobustTracking,
        *,
        mrpi_epsilon: float = 1e-2,
        mrpi_relative: bool = True,
        mrpi_max_terms: int = 5000,
        set_cache: int = 64,
        **options: Any,
    ) -> None:
        # first in the MRO of a tube step: the solver's step class takes the other options
        self._init_tube(mrpi_epsilon, mrpi_relative, mrpi_max_terms, set_cache)
        super().__init__(prob, **options)  # type: ignore[call-arg]

    def _init_tube(self, mrpi_epsilon: float, mrpi_relative: bool, mrpi_max_terms: int, set_cache: int) -> None:
        self.mrpi_epsilon = check_positive_float("mrpi_epsilon", mrpi_epsilon)
        if not isinstance(mrpi_relative, bool):
            raise ValidationError(f"`mrpi_relative` must be True or False; got {mrpi_relative!r}.")
        self.mrpi_relative = mrpi_relative
        self.mrpi_max_terms = check_positive_int("mrpi_max_terms", mrpi_max_terms)
        if isinstance(set_cache, bool) or not isinstance(set_cache, int) or set_cache < 0:
            raise ValidationError(f"`set_cache` must be an integer >= 0; got {set_cache!r}.")
        self.set_cache = set_cache
        # (A, B) bytes -> TubeSets, or the message of the error they raised
        self._sets: OrderedDict[bytes, TubeSets | str] = OrderedDict()

    def _tube_sets(self, x: FloatArray, u_prev: FloatArray) -> tuple[TubeSets | str, float, bool]:
        """``(sets or the reason there are none, set_time, cached)`` at ``(x_k, u_{k-1})``."""
        t0 = time.perf_counter()
        A, B = linearize(self.prob, x, u_prev)
        key = A.tobytes() + B.tobytes()
        found = self._sets.get(key)
        cached = found is not None
        if found is None:
            try:  # linearize's A, B are checked: the fresh sets without re-validating them
                found = _fresh_sets(
                    self.prob,
                    _problem_data(self.prob),
                    A,
                    B,
                    self.mrpi_epsilon,
                    self.mrpi_relative,
                    self.mrpi_max_terms,
                    t0,
                )
            except (ValidationError, SolverError) as exc:
                found = f"tube sets: {exc}"
            if self.set_cache:
                self._sets[key] = found
                if len(self._sets) > self.set_cache:
                    self._sets.popitem(last=False)
        else:
            self._sets.move_to_end(key)
        return found, time.perf_counter() - t0, cached

    @staticmethod
    def _tube_infeasible(tube: TubeSets) -> str | None:
        if tube.state_empty:
            return "X ⊖ Z_k is empty"
        if tube.controls is None:
            return "U ⊖ K Z_k ⊖ W is empty"
        return None

    def _check(self, x: FloatArray, u: FloatArray, prep: PreparedStep) -> Check:
        tube: TubeSets | None = prep.data.get("tube")
        xs = self.prob.dyn._rollout(x[None], u[None])[0]
        if tube is None:  # no tube this step: report the nominal states against X itself
            return Check(state_violation(self.prob, xs), (), {})
        worst = max(state_violation(self.prob, xs, list(tube.state_shrink)), bounds_violation(u, prep.controls))
        info: dict[str, Any] = {"K": tube.K, **tube.info, "sets_cached": prep.data["sets_cached"]}
        return Check(worst, (tube.Z,), info)

    def _applied(self, x: FloatArray, u: FloatArray, xs: FloatArray, prep: PreparedStep) -> FloatArray:
        tube: TubeSets | None = prep.data.get("tube")
        if tube is None:
            return np.array(u[0])
        # u = û_0 + K (x_k - x̂_0); x̂_0 = x_k, written out so the feedback law is explicit
        return np.asarray(u[0] + tube.K @ (x - xs[0]), dtype=np.float64)
