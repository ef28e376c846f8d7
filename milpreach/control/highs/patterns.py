"""Activation patterns of one trajectory copy on one control cell, as affine maps of the controls.

On a cell of the stacked controls, CROWN leaves a few neurons of each step unstable; fixing
each of them on or off (a *pattern*) makes the copy's trajectory affine in the controls on a
polyhedron (one sign row per unstable neuron). The cell search's leaves enumerate every
pattern (:func:`patterns_of`, one QP each); the MILP search solves the linear region at its
master's point (:func:`region_at`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from milpreach.control.highs.cell_bounds import CopyBounds, Net
from milpreach.core.nndm import NNDM
from milpreach.core.validation import FloatArray

__all__ = ["Patterns", "patterns_of", "region_at"]


@dataclass
class Patterns:
    """Every activation pattern of one copy on one cell, with its affine trajectory.

    ``M[p, i] u + m[p, i]`` is ``x_i`` under pattern ``p``; ``SA[p] u <= Sb[p]`` says
    that ``p`` is the pattern at ``u`` (one row per unstable neuron).
    """

    M: FloatArray  # (P, N + 1, n_x, d)
    m: FloatArray  # (P, N + 1, n_x)
    SA: FloatArray  # (P, k, d)
    Sb: FloatArray  # (P, k)


def patterns_of(net: Net, x: FloatArray, shift: FloatArray, bounds: CopyBounds) -> Patterns:
    """The affine maps of every activation pattern of the unstable neurons of ``bounds``."""
    N, nu = shift.shape
    nx, dt = net.nx, net.dt
    d = N * nu
    # the unstable neurons of each (step, layer), numbered in that order
    pre = bounds.pre  # (a view built per access)
    unstable = [[np.flatnonzero((lo < 0.0) & (hi > 0.0)) for lo, hi in pre[i]] for i in range(N)]
    k = sum(js.size for step in unstable for js in step)
    P = 1 << k
    on_all = ((np.arange(P)[:, None] >> np.arange(k)[None, :]) & 1).astype(bool)  # (P, k): pattern bits
    # the maps of x_i, one per pattern, kept as (n_x, P, d): each layer's product is then
    # one matrix product over all patterns (not P small ones)
    M = np.zeros((nx, P, d))
    m = np.broadcast_to(x, (P, nx)).copy()
    Ms, ms = [M], [m]
    SA = np.zeros((P, k, d))
    Sb = np.zeros((P, k))
    t0 = 0
    eye_u = np.eye(nu)

    def affine(W: FloatArray, b: FloatArray, A: FloatArray, a: FloatArray) -> tuple[FloatArray, FloatArray]:
        # a layer W z + b on every pattern's map (A (n, P, d), a (P, n)): one matrix product
        return (W @ A.reshape(W.shape[1], P * d)).reshape(W.shape[0], P, d), a @ W.T + b

    for i in range(N):
        A = np.concatenate([M, np.zeros((nu, P, d))], axis=0)
        A[nx:, :, i * nu : (i + 1) * nu] = eye_u[:, None, :]
        a = np.concatenate([m, np.broadcast_to(shift[i], (P, nu))], axis=1)
        cols = None  # the previous layer's neurons that are not always off (None: every input)
        for layer in range(net.hidden):
            A, a = affine(net.W[layer] if cols is None else net.W[layer][:, cols], net.b[layer], A, a)
            lo = pre[i][layer][0]
            js = unstable[i][layer]
            # the neurons always off on the cell are dropped; the unstable ones are kept
            # and zeroed where their pattern bit is off
            live = lo >= 0.0
            live[js] = True
            cols = np.flatnonzero(live)
            if js.size:
                ts = slice(t0, t0 + js.size)
                t0 += js.size
                on = on_all[:, ts]
                # on: pre >= 0, i.e. -A u <= a; off: pre <= 0, i.e. A u <= -a
                sign = np.where(on, -1.0, 1.0)
                SA[:, ts] = sign[:, :, None] * A[js].transpose(1, 0, 2)
                Sb[:, ts] = -sign * a[:, js]
                A[js] *= on.T[:, :, None]
                a[:, js] *= on
            A = A[cols]
            a = a[:, cols]
        A, a = affine(net.W[-1][:, cols], net.b[-1], A, a)
        M = M + dt * A
        m = m + dt * a
        Ms.append(M)
        ms.append(m)
    # (N + 1, n_x, P, d) -> (P, N + 1, n_x, d)
    return Patterns(np.ascontiguousarray(np.stack(Ms).transpose(2, 0, 1, 3)), np.stack(ms, axis=1), SA, Sb)


def region_at(dyn: NNDM, x: FloatArray, shift: FloatArray, u: FloatArray) -> Patterns:
    """The affine model of the linear region holding controls ``u``: one pattern, a sign row per neuron.

    :meth:`NNDM.affine_region` of the rollout under ``u + shift`` (a pre-activation of
    exactly 0 counts as inactive), in the shapes of :class:`Patterns`.
    """
    region = dyn._affine_region(x, np.asarray(u, dtype=np.float64).reshape(shift.shape), shift, None)
    return Patterns(region.F[None], region.f[None], region.A[None], region.b[None])
