r"""The data of one MPC step problem for the cell search: the problem, its state rows and its cost.

:class:`CellProblem` is the step problem of :mod:`milpreach.control.highs.cells` (the
rollout of the NNDM from a point, a quadratic cost, rows on the predicted states and on
the controls). The search asks two things of the state rows (:class:`StateRows`, one block
per step) on every new cell, for every trajectory copy: is some row violated on the whole
cell (the cell is infeasible), and which rows may be violated somewhere on it (the others
are implied and drop out of the cell's QPs and pattern count); :class:`RowStack` stacks
the blocks once so that both are one product over a batch of state boxes.
:class:`StepCost` holds the cost's weights in the shapes the bounds use.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from milpreach.core import tolerances
from milpreach.core.nndm import NNDM
from milpreach.core.validation import FloatArray, readonly

__all__ = ["CellProblem", "RowStack", "StateRows", "StepCost"]


@dataclass(frozen=True, eq=False)
class StateRows:
    """The constraint ``H x_i <= h`` on the predicted state ``x_i`` (``1 <= i <= N``).

    Attributes
    ----------
    H : ndarray, shape ``(k, n_x)``
    h : ndarray, shape ``(k,)``
    step : int
    """

    H: FloatArray
    h: FloatArray
    step: int


class RowStack:
    """Blocks of :class:`StateRows` stacked into one ``(R, n_x)`` matrix, with each row's step.

    Parameters
    ----------
    rows : sequence of StateRows
    """

    def __init__(self, rows: Sequence[StateRows]) -> None:
        self.rows = tuple(rows)
        if self.rows:
            H = np.concatenate([r.H for r in self.rows])
            self.h = np.concatenate([r.h for r in self.rows])
            self.step = np.concatenate([np.full(r.h.shape[0], r.step - 1) for r in self.rows])
        else:
            H, self.h, self.step = np.zeros((0, 0)), np.zeros(0), np.zeros(0, dtype=int)
        # [H]^+ and [H]^- placed in their step's block of rows: (n_steps n_x, R), so that a
        # row's extreme over a batch of state boxes is two matrix products
        n_steps = int(self.step.max()) + 1 if self.rows else 0
        nx = H.shape[1]
        self._n_steps = n_steps
        self._Hp = np.zeros((n_steps * nx, H.shape[0]))
        self._Hn = np.zeros((n_steps * nx, H.shape[0]))
        for k, i in enumerate(self.step.tolist()):
            self._Hp[i * nx : (i + 1) * nx, k] = np.maximum(H[k], 0.0)
            self._Hn[i * nx : (i + 1) * nx, k] = np.minimum(H[k], 0.0)
        ends = np.cumsum([0, *(r.h.shape[0] for r in self.rows)]).tolist()
        self._spans = list(itertools.pairwise(ends))

    def __len__(self) -> int:
        return int(self.h.shape[0])

    def upper(self, slo: FloatArray, shi: FloatArray) -> FloatArray:
        """The largest value of every row over state boxes ``(B, N, n_x)``: ``(B, R)``."""
        return self._extreme(shi, slo)

    def lower(self, slo: FloatArray, shi: FloatArray) -> FloatArray:
        """The smallest value of every row over state boxes ``(B, N, n_x)``: ``(B, R)``."""
        return self._extreme(slo, shi)

    def _extreme(self, on_pos: FloatArray, on_neg: FloatArray) -> FloatArray:
        B, n = on_pos.shape[0], self._n_steps
        if not len(self):
            return np.zeros((B, 0))
        return on_pos[:, :n].reshape(B, -1) @ self._Hp + on_neg[:, :n].reshape(B, -1) @ self._Hn

    def select(self, keep: FloatArray) -> list[StateRows]:
        """The blocks restricted to the rows where ``keep`` ``(R,)`` is true (blocks left empty are dropped)."""
        out: list[StateRows] = []
        for r, (a, b) in zip(self.rows, self._spans, strict=True):
            k = keep[a:b]
            if k.all():
                out.append(r)
            elif k.any():
                out.append(StateRows(r.H[k], r.h[k], r.step))
        return out


@dataclass(frozen=True, eq=False)
class CellProblem:
    r"""One step problem for the cell search (the problem of :mod:`milpreach.control.highs.cells`).

    Attributes
    ----------
    dyn : NNDM
    x : ndarray, shape ``(n_x,)``
        The current state ``x_k`` (a point).
    refs : ndarray, shape ``(N + 1, n_x)``
    Q, Qf : ndarray, shape ``(n_x, n_x)``
    R : ndarray, shape ``(n_u, n_u)``
    lower, upper : ndarray, shape ``(N, n_u)``
        The control box :math:`C_0` of each step.
    nominal_rows : tuple of StateRows
        Rows on the nominal states :math:`\hat x_i`.
    scenario_rows : tuple of StateRows
        Rows on every scenario copy :math:`x(\hat u, w^s)`.
    G : ndarray, shape ``(m, N n_u)``
    g : ndarray, shape ``(m,)``
        Rows on the stacked controls.
    feas_tol : float
        A candidate is feasible when it violates no row by more than this; the QPs that
        produce candidates tighten their rows by a tenth of it.
    """

    dyn: NNDM
    x: FloatArray
    refs: FloatArray
    Q: FloatArray
    Qf: FloatArray
    R: FloatArray
    lower: FloatArray
    upper: FloatArray
    nominal_rows: tuple[StateRows, ...] = ()
    scenario_rows: tuple[StateRows, ...] = ()
    G: FloatArray | None = None
    g: FloatArray | None = None
    feas_tol: float = 1e-9

    @property
    def horizon(self) -> int:
        """``N``."""
        return int(self.refs.shape[0] - 1)

    @property
    def n_vars(self) -> int:
        """``N n_u``, the number of decision variables."""
        return int(self.lower.size)

    def stage_weights(self) -> list[FloatArray]:
        """The state weights of ``x_1..x_N``: ``Q, ..., Q, Qf``."""
        N = self.horizon
        return [self.Qf if i == N else self.Q for i in range(1, N + 1)]

    def rollout(self, u: FloatArray, shift: FloatArray | None = None) -> FloatArray:
        """States ``x_0..x_N`` under controls ``u + shift``, shape ``(N + 1, n_x)``."""
        us = u.reshape(self.lower.shape)
        return self.dyn.rollout(self.x, us if shift is None else us + shift)

    def batch_cost(self, us: FloatArray) -> tuple[FloatArray, FloatArray]:
        """The step objective of each row of ``us`` ``(B, N n_u)``, and the rollouts ``(B, N + 1, n_x)``.

        One batched rollout; the same values as :meth:`cost` row by row.
        """
        U = us.reshape(-1, *self.lower.shape)
        xs = self.dyn.rollout(self.x, U)
        e = xs - self.refs
        N = self.horizon
        Qs = [self.Q] * N + [self.Qf]
        cost = sum(np.einsum("bi,ij,bj->b", e[:, i], Qs[i], e[:, i]) for i in range(N + 1))
        return cost + np.einsum("bki,ij,bkj->b", U, self.R, U), xs

    def cost(self, u: FloatArray, xs: FloatArray | None = None) -> float:
        """The step objective at controls ``u`` (stacked ``(N n_u,)`` or ``(N, n_u)``)."""
        us = u.reshape(self.lower.shape)
        xs = self.rollout(u) if xs is None else xs
        total = 0.0
        for i in range(self.horizon):
            e = xs[i] - self.refs[i]
            total += float(e @ self.Q @ e + us[i] @ self.R @ us[i])
        e = xs[-1] - self.refs[-1]
        return total + float(e @ self.Qf @ e)

    def violation(self, u: FloatArray, scenarios: Sequence[FloatArray] = (), xs: FloatArray | None = None) -> float:
        """Worst violation of the control box, ``G u <= g`` and the rows of the nominal and scenario copies.

        ``xs`` is the nominal rollout at ``u`` when the caller has it (``(N + 1, n_x)``).
        """
        v = u.reshape(-1)
        worst = float(max(np.max(self.lower.reshape(-1) - v), np.max(v - self.upper.reshape(-1))))
        if self.G is not None and self.g is not None and self.G.shape[0]:
            worst = max(worst, float(np.max(self.G @ v - self.g)))
        xs = self.rollout(v) if xs is None else xs
        for r in self.nominal_rows:
            worst = max(worst, float(np.max(r.H @ xs[r.step] - r.h)))
        for w in scenarios:
            xw = self.rollout(v, w)
            for r in self.scenario_rows:
                worst = max(worst, float(np.max(r.H @ xw[r.step] - r.h)))
        return worst


class _Weights(NamedTuple):
    """The cost weights of a step problem in the shapes the search uses."""

    W_stack: FloatArray  # Q, ..., Q, Qf stacked, (N, n_x, n_x)
    Rb: FloatArray  # R's block diagonal, (N n_u, N n_u)
    lam_R: float  # least eigenvalue of Rb
    lam_Q: list[float]  # least eigenvalue of each stage weight
    diag_Q: list[bool]
    diag_R: bool
    q_flat: FloatArray  # the stage weights' diagonals, concatenated, (N n_x,)


# Per-controller constants, computed once instead of at every step (each CellSearch is one
# step): keyed by the weights' bytes and the horizon, and by the NNDM (weakly).
_WEIGHTS: dict[tuple[bytes, bytes, bytes, tuple[int, ...], int], _Weights] = {}
_CACHE_SIZE = 32


def _weights_of(Q: FloatArray, Qf: FloatArray, R: FloatArray, N: int, nx: int) -> _Weights:
    """The stage weights stacked ``(N, n_x, n_x)``, ``R``'s block diagonal, their least eigenvalues and diagonality."""
    key = (Q.tobytes(), Qf.tobytes(), R.tobytes(), (*Q.shape, *R.shape), N)
    if key not in _WEIGHTS:
        weights = [Qf if i == N else Q for i in range(1, N + 1)]
        Rb = np.asarray(np.kron(np.eye(N), R), dtype=np.float64)
        value = _Weights(
            W_stack=readonly(np.stack(weights)) if weights else np.zeros((0, nx, nx)),
            Rb=readonly(Rb),
            lam_R=float(np.linalg.eigvalsh(Rb).min()) if Rb.size else 0.0,
            lam_Q=[float(np.linalg.eigvalsh(W).min()) for W in weights],
            diag_Q=[bool(np.allclose(W, np.diag(np.diag(W)))) for W in weights],
            diag_R=bool(np.allclose(Rb, np.diag(np.diag(Rb)))),
            q_flat=readonly(np.concatenate([np.diag(W) for W in weights])) if weights else np.zeros(0),
        )
        if len(_WEIGHTS) >= _CACHE_SIZE:
            _WEIGHTS.clear()
        _WEIGHTS[key] = value
    return _WEIGHTS[key]


class StepCost:
    """The cost of a :class:`CellProblem` in the shapes the cell bounds use (built once per search).

    Attributes
    ----------
    weights : list of ndarray
        The state weights of ``x_1..x_N``: ``Q, ..., Q, Qf``.
    c0 : float
        The cost of ``x_0`` (a constant of the step).
    W_stack, Rb, lam_R, lam_Q, diag_Q, diag_R, q_flat
        As :class:`_Weights` (cached per controller).
    convex : bool
        Every stage weight and ``R`` positive semidefinite (to a tolerance): the
        linearized bound, a tangent below the cost, needs it.
    r_diag : ndarray, shape ``(N n_u,)``
        The linearized bound's control weights: ``R``'s diagonal, else its least eigenvalue.
    """

    def __init__(self, problem: CellProblem) -> None:
        N, nx = problem.horizon, problem.x.shape[0]
        self.weights = problem.stage_weights()
        e0 = problem.x - problem.refs[0]
        self.c0 = float(e0 @ problem.Q @ e0)
        k = _weights_of(problem.Q, problem.Qf, problem.R, N, nx)
        self.W_stack, self.Rb, self.lam_R, self.q_flat = k.W_stack, k.Rb, k.lam_R, k.q_flat
        self.lam_Q, self.diag_Q, self.diag_R = k.lam_Q, k.diag_Q, k.diag_R
        # the controllers' weights are checked PSD, a CellProblem built by hand may not be
        scale = max(1.0, float(np.abs(problem.R).max()), *(float(np.abs(W).max()) for W in self.weights))
        self.convex = min([*self.lam_Q, self.lam_R]) >= -tolerances.PSD * scale
        self.r_diag = np.diag(self.Rb) if self.diag_R else np.full(problem.n_vars, max(self.lam_R, 0.0))
