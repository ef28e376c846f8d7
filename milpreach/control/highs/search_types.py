"""The options, robustness certificates and results that the exact step searches share.

Both searches of an MPC step on HiGHS take :class:`CellOptions` and return a
:class:`CellResult`: the cell branch and bound (:mod:`milpreach.control.highs.cells`) and
the MILP master with outer approximation (:mod:`milpreach.control.highs.milp_search`);
a formulation's certifier answers each candidate with a :class:`Certification`. Kept
apart from both so that neither search imports the other.
"""

from __future__ import annotations

import math
from concurrent.futures import Executor
from dataclasses import dataclass, field
from typing import Any

from milpreach.core.errors import ValidationError
from milpreach.core.validation import FloatArray
from milpreach.milp.status import SolveStatus

__all__ = ["CellOptions", "CellResult", "Certification"]


@dataclass(frozen=True)
class CellOptions:
    """Options of the cell search.

    Attributes
    ----------
    max_patterns : int
        A cell is solved as a leaf when its unstable neurons have at most this many
        activation patterns (over all trajectory copies together); default 16.
    gap_abs, gap_rel : float
        Stop when ``upper - lower <= max(gap_abs, gap_rel * |upper|)``.
    time_limit : float or None
        Seconds; the search then stops with the bounds it has.
    node_limit : int or None
        Cells processed.
    qp : {"highs", "clarabel"}
        Solver of the small QPs.
    min_width : float
        Cells narrower than this fraction of the root box in every coordinate are not
        split again (a leaf that cannot be closed there leaves its bound in the gap).
    batch : int
        Cells taken from the queue at a time (best first); their children are bounded in
        one batched CROWN call (default 64; up to 4x as many while more than 8x as many
        cells are queued: larger batches amortize CROWN). A round of a small frontier
        bisects its cells into about 4x this many children, so the first rounds also
        spread many cells over the box and their relaxations' minimizers give the first
        incumbents (benchmarks/README.md, "Design measurements").
    triangle_after : int or None
        No cell is bounded by the triangle relaxation QP
        (:meth:`~milpreach.control.highs.cell_qps.CellQPs.triangle_qp_lb`: every neuron
        of every live copy, about 50 cells' other work) within the
        first this many cells; None: never. Steps that close within them (nearly all)
        never pay for it.
    triangle_adaptive : bool
        True: after ``triangle_after`` cells, switch the triangle QP on only once the
        open cells stop decreasing (:meth:`~milpreach.control.highs.cells.CellSearch._watch_frontier`); False: on from
        ``triangle_after`` cells, whatever the search does (a fixed threshold). Either
        way it bounds only the cells too large for a leaf that CROWN's QP left open and,
        with the linearized bound on, where a constraint can bind (a scenario copy's
        rows, ``G`` rows, or nominal rows across coordinates; elsewhere the linearized
        bound went towards the same relaxation's minimum).
        Fixed thresholds win or lose by 2-3x on models of the same shapes; the adaptive
        rule follows the better one (benchmarks/README.md, "Design measurements").
    substitution : {"backward", "forward"}
        How Theorem 1 composes the one-step bounds into bounds of the states in the
        cell's controls (:func:`cell_bounds`): ``"backward"`` (the paper's, never looser)
        or ``"forward"`` (the earlier rule, kept for comparison). They coincide up to
        ``N = 2``.
    executor : concurrent.futures.Executor or None
        Where to bound cells in parallel: a batch of at least ``2 * 32`` new cells is cut
        into ``workers + 1`` chunks, ``workers`` of them bounded by the executor
        (:class:`~milpreach.control.highs.cells.CellPool`: each worker rebuilds the search from a pickled copy, once per
        search and scenario set) and one here, while this process waits. The search is the
        same as without it (the chunks' results are merged in order), so its cells and
        answer do not depend on the executor. A chunk whose future fails is bounded here
        instead (``info["parallel_failures"]``; ``info["parallel_batches"]`` counts the
        batches cut into chunks). A ``ProcessPoolExecutor`` of one worker
        on a 2-core machine gained 0-35 % of a step's wall time on closed loops, and its
        first step pays the workers' start; threads lose (the bounds are many small numpy
        calls, serialized by the GIL) (benchmarks/README.md, "Design measurements").
        None (default): no parallelism.
    workers : int
        Chunks handed to ``executor`` per batch (its worker count; default 1).
    linearized : int or None
        Rounds of the linearized bound
        (:func:`~milpreach.control.highs.cell_bounds.linearized_lb`: the cost's tangent at a
        trajectory, bounded by one CROWN pass through the whole horizon) on every new cell
        that is not a leaf: this many from the centre's rollout, a third as many (at least
        one) from the parent's last tangent. None: off.
    """

    max_patterns: int = 16
    gap_abs: float = 1e-8
    gap_rel: float = 1e-8
    time_limit: float | None = None
    node_limit: int | None = None
    qp: str = "highs"
    min_width: float = 1e-9
    batch: int = 64
    triangle_after: int | None = 8000
    triangle_adaptive: bool = True
    substitution: str = "backward"
    linearized: int | None = 8
    executor: Executor | None = field(default=None, compare=False)
    workers: int = 1

    def __post_init__(self) -> None:
        if self.substitution not in ("backward", "forward"):
            raise ValidationError(f"`substitution` must be 'backward' or 'forward'; got {self.substitution!r}.")
        if self.executor is not None and not isinstance(self.executor, Executor):
            raise ValidationError(
                f"`executor` must be a concurrent.futures.Executor or None; got {type(self.executor).__name__}."
            )
        if isinstance(self.workers, bool) or not isinstance(self.workers, int) or self.workers < 1:
            raise ValidationError(f"`workers` must be a positive integer; got {self.workers!r}.")


@dataclass(frozen=True)
class Certification:
    """The answer of a robustness check of a candidate.

    Attributes
    ----------
    certified : bool
        The candidate satisfies the robust constraint (within its tolerance).
    scenarios : tuple of ndarray, shape ``(N, n_u)``
        Perturbation sequences the candidate violates (to add to the search).
    info : dict
        What the check did (adversary statistics).
    """

    certified: bool
    scenarios: tuple[FloatArray, ...] = ()
    info: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True, eq=False)
class CellResult:
    """Outcome of a cell search.

    Attributes
    ----------
    status : SolveStatus
        ``OPTIMAL`` (gap closed), ``INFEASIBLE`` (every cell pruned as infeasible),
        ``TIME_LIMIT`` / ``NODE_LIMIT`` / ``ITERATION_LIMIT`` (stopped with bounds), or
        ``GAP_LIMIT`` (nothing left to split, yet some leaf could not be closed).
    u : ndarray, shape ``(N, n_u)``, or None
        The incumbent (feasible and, with a certifier, certified).
    upper : float
        Its cost (``inf`` without one).
    lower : float
        A proven lower bound of the optimum (``inf`` when infeasible).
    nodes, leaves, qps : int
        Cells processed, leaves solved, QPs solved.
    qp_failures : int
        QPs that no solver could solve (their cell's bound stays the parent's).
    scenarios : tuple of ndarray
        Every scenario in the search at the end.
    certifications : int
        Calls of the certifier.
    root_unstable : int
        Unstable neurons of the root box over all copies (the binaries a big-M MILP over
        the whole box would have).
    max_leaf_unstable : int
    state_error : float
        ``max |predicted - NNDM.rollout|`` of the incumbent's leaf affine model (0 when
        the incumbent did not come from a leaf).
    time : float
    message : str
    iterations : int
        Rounds of the scenario loop: 1 plus the number of times the certifier rejected a
        candidate with new scenarios.
    """

    status: SolveStatus
    u: FloatArray | None
    upper: float
    lower: float
    nodes: int
    leaves: int
    qps: int
    qp_failures: int
    scenarios: tuple[FloatArray, ...]
    certifications: int
    root_unstable: int
    max_leaf_unstable: int
    state_error: float
    time: float
    message: str
    iterations: int = 1
    info: dict[str, Any] = field(default_factory=dict)

    @property
    def closed(self) -> bool:
        """True when the gap was closed."""
        return self.status is SolveStatus.OPTIMAL

    @property
    def gap(self) -> float:
        """``upper - lower`` (``inf`` without an incumbent)."""
        return self.upper - self.lower if math.isfinite(self.upper) else math.inf
