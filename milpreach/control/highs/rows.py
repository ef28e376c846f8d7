r"""State rows of a step problem, and their bounds over batches of cells in one product.

A step problem constrains predicted states by rows :math:`H x_i \le h`
(:class:`StateRows`, one block per step). The cell search asks two things of them on
every new cell, for every trajectory copy: is some row violated on the whole cell (the
cell is infeasible), and which rows may be violated somewhere on it (the others are
implied and drop out of the cell's QPs and pattern count). :class:`RowStack` stacks the
blocks once so that both questions are one product over a batch of state boxes.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from milpreach.core.validation import FloatArray

__all__ = ["RowStack", "StateRows"]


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
        self.Hp, self.Hn = np.maximum(H, 0.0), np.minimum(H, 0.0)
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
        if not len(self):
            return np.zeros((on_pos.shape[0], 0))
        return np.einsum("brn,rn->br", on_pos[:, self.step], self.Hp) + np.einsum(
            "brn,rn->br", on_neg[:, self.step], self.Hn
        )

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
