"""Reference implementations in pure torch (float64): textbook CROWN and IBP.

A baseline for the CROWN timings, written independently of ``milpreach.bounds.crown``: it
back-propagates the lower and the upper bound separately, as the CROWN paper states it,
instead of milpreach's single stacked pass. Same relaxation (upper chord, adaptive lower
slope), so the bounds must agree to rounding; the benchmark checks that before it counts a
time.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from milpreach.core.network import ReLUNetwork

__all__ = ["THREADS", "TorchCROWN"]


#: torch intra-op threads of the baseline. On the shared 2-core benchmark machine two
#: threads made torch CROWN 14-47x slower at batches of 10-1000 boxes than one (thread
#: hand-off under load), so the baseline runs single-threaded to stay a fair one.
THREADS = 1


class TorchCROWN:
    """CROWN and IBP for one network, with its weights held as float64 torch tensors.

    Creating one sets torch's intra-op threads to :data:`THREADS` for the process.
    """

    def __init__(self, net: ReLUNetwork) -> None:
        import torch

        torch.set_num_threads(THREADS)
        self.torch = torch
        self.W = [torch.from_numpy(np.array(w)) for w in net.weights]
        self.b = [torch.from_numpy(np.array(b)) for b in net.biases]

    def _relax(self, lo: Any, hi: Any) -> tuple[Any, Any, Any]:
        torch = self.torch
        unstable = (lo < 0) & (hi > 0)
        active = (lo >= 0).to(lo.dtype)
        denom = torch.where(unstable, hi - lo, torch.ones_like(lo))
        su = torch.where(unstable, hi / denom, active)
        tu = torch.where(unstable, -hi * lo / denom, torch.zeros_like(lo))
        sl = torch.where(unstable, (hi > -lo).to(lo.dtype), active)
        return su, tu, sl

    def _backward(self, j: int, relax: list[tuple[Any, Any, Any]], batch: int) -> tuple[Any, Any, Any, Any]:
        torch = self.torch
        W = self.W[j]
        up = W.expand(batch, *W.shape)
        lo = up
        b_up = self.b[j].expand(batch, -1)
        b_lo = b_up
        for i in range(j - 1, -1, -1):
            su, tu, sl = relax[i]
            # upper bound: positive coefficients on the upper line, negative on the lower
            up_pos, up_neg = up.clamp(min=0), up.clamp(max=0)
            b_up = b_up + torch.einsum("bmn,bn->bm", up_pos, tu)
            up = up_pos * su[:, None, :] + up_neg * sl[:, None, :]
            # lower bound: the other way round
            lo_pos, lo_neg = lo.clamp(min=0), lo.clamp(max=0)
            b_lo = b_lo + torch.einsum("bmn,bn->bm", lo_neg, tu)
            lo = lo_pos * sl[:, None, :] + lo_neg * su[:, None, :]
            b_up = b_up + up @ self.b[i]
            b_lo = b_lo + lo @ self.b[i]
            up = up @ self.W[i]
            lo = lo @ self.W[i]
        return lo, b_lo, up, b_up

    def crown(self, lower: np.ndarray, upper: np.ndarray) -> tuple[Any, Any, Any, Any]:
        """CROWN linear bounds ``(A_lo, b_lo, A_up, b_up)`` over boxes ``(batch, n_in)``."""
        torch = self.torch
        with torch.no_grad():
            l0, u0 = torch.from_numpy(lower), torch.from_numpy(upper)
            c, r = (l0 + u0) / 2, (u0 - l0) / 2
            relax: list[tuple[Any, Any, Any]] = []
            for j in range(len(self.W) - 1):
                if j == 0:
                    mid, rad = c @ self.W[0].T + self.b[0], r @ self.W[0].abs().T
                    lo, hi = mid - rad, mid + rad
                else:
                    A_lo, b_lo, A_up, b_up = self._backward(j, relax, c.shape[0])
                    lo = torch.einsum("bmn,bn->bm", A_lo, c) + b_lo - torch.einsum("bmn,bn->bm", A_lo.abs(), r)
                    hi = torch.einsum("bmn,bn->bm", A_up, c) + b_up + torch.einsum("bmn,bn->bm", A_up.abs(), r)
                relax.append(self._relax(lo, hi))
            return self._backward(len(self.W) - 1, relax, c.shape[0])

    def ibp(self, lower: np.ndarray, upper: np.ndarray) -> tuple[Any, Any]:
        """Interval bounds of the output over boxes ``(batch, n_in)``."""
        torch = self.torch
        with torch.no_grad():
            lo, hi = torch.from_numpy(lower), torch.from_numpy(upper)
            last = len(self.W) - 1
            for i, (W, b) in enumerate(zip(self.W, self.b, strict=True)):
                c, r = (lo + hi) / 2, (hi - lo) / 2
                mid, rad = c @ W.T + b, r @ W.abs().T
                lo, hi = mid - rad, mid + rad
                if i < last:
                    lo, hi = lo.clamp(min=0), hi.clamp(min=0)
            return lo, hi
