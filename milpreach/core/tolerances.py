"""The numerical tolerances of milpreach, by name: what each one decides and why it has its value.

Relative tolerances multiply a scale the caller states (``tol * (1 + |value|)`` or the
scale of the data); absolute ones stand alone. Code compares against these names rather
than literals, so a tolerance is changed in one place and its reason is read here.
"""

from __future__ import annotations

# ---------------------------------------------------------------------- exactness
#: Largest allowed ``|encoded - NNDM.rollout|`` when an exact (MILP) solution is re-simulated
#: with ``net.forward``. Binaries held to :data:`MILP_FEASIBILITY` bend a ReLU by at most
#: big-M times that, so 1e-6 stays meaningful for big-M constants up to about 1e3.
RESIMULATION = 1e-6

#: HiGHS's ``mip_feasibility_tolerance`` and ``primal_feasibility_tolerance`` in the exact
#: MILPs (reach hulls, adversaries, MPC masters): 1000x tighter than HiGHS's default, so a
#: binary at 1e-9 cannot bend a ReLU enough to break the :data:`RESIMULATION` check.
MILP_FEASIBILITY = 1e-9

#: HiGHS's primal and dual feasibility tolerances in the small dense QPs (polish, cell
#: leaves): below the 1e-9 re-check of the candidates they produce.
QP_FEASIBILITY = 1e-10

#: An LP relaxation value within this of an integer counts as integral (LP branch and bound).
INTEGRALITY = 1e-9

# ---------------------------------------------------------------------- constraints
#: Relative margin (times ``1 + scale of X``) within which a state counts as inside ``X``:
#: IPOPT meets its constraints to about 1e-9 of their scale.
STATE_CONSTRAINT = 1e-9

#: Default tolerance of an IPOPT step's numpy re-check of its constraints (``check_tol``);
#: IPOPT's own constraint tolerance is held at :data:`STATE_CONSTRAINT`, far below it.
IPOPT_RECHECK = 1e-7

#: Relative difference (times ``1 + scale``) within which two implementations of the same
#: bound (CasADi's and numpy's CROWN) count as agreeing.
BACKENDS_AGREE = 1e-9

#: Relative margin (times the scale of the bounds) within which a sampled trajectory counts
#: as inside a relaxed box (the soundness checks).
SOUNDNESS = 1e-9

#: Relative asymmetry or negative eigenvalue (times the matrix's scale) accepted in a matrix
#: that must be symmetric positive (semi)definite (Q, R, Qf).
SYMMETRY = 1e-10

#: Eigenvalue (times the largest) below which a quadratic form counts as singular.
PSD = 1e-9

# ---------------------------------------------------------------------- rounding
#: Relative difference below which two computed numbers are the same number (rounding
#: noise): crossing bounds, parallel edges, row slack, equal cost.
ROUNDING = 1e-12

#: Relative decrease of an objective that counts as an improvement, not noise.
IMPROVEMENT = 1e-13

#: Relative slack within which a QP row counts as active, and a multiplier below which it
#: counts as zero at an interior-point solution (Clarabel leaves ~1e-8 on inactive rows).
ACTIVE_ROW = 1e-7

#: Relative size below which a dual multiplier of a simplex or active-set solution is zero.
MULTIPLIER = 1e-9

# ---------------------------------------------------------------------- solvers
#: Clarabel's gap and feasibility tolerances where its answer is used as given.
CLARABEL_TIGHT = 1e-10

#: Clarabel's gap and feasibility tolerances on the relaxation QPs whose lower bounds are
#: re-derived by weak duality: a looser solve cannot make such a bound unsound.
CLARABEL_CERTIFIED = 1e-7
CLARABEL_CERTIFIED_FEASIBILITY = 1e-8
