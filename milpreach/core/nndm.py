"""Neural network dynamic models: ``x+ = x + dt * f(x, u + w)`` with ``f`` a ReLU network.

The model every bound, encoding and controller in milpreach is built on.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from milpreach.core.errors import ShapeError, ValidationError
from milpreach.core.network import ReLUNetwork
from milpreach.core.validation import FloatArray, as_float_array, check_finite, check_positive_float

__all__ = ["NNDM", "AffineRegion"]


@dataclass(frozen=True, eq=False)
class AffineRegion:
    r"""A rollout on one activation region, where it is affine in the stacked controls ``û``.

    On the polyhedron ``{û : A û <= b}`` every hidden neuron of every step keeps the sign
    of the pattern ``active``, and :math:`x_i = F_i \hat u + f_i` exactly.

    Attributes
    ----------
    F : ndarray, shape ``(N + 1, n_x, N n_u)``
    f : ndarray, shape ``(N + 1, n_x)``
    A : ndarray, shape ``(m, N n_u)``
    b : ndarray, shape ``(m,)``
        One row per hidden neuron and step (step-major, then layer, then neuron): ``z <= 0``
        for an inactive neuron, ``-z <= 0`` for an active one, ``z`` its pre-activation.
    active : ndarray of bool, shape ``(m,)``
        The pattern the region was built for.
    """

    F: FloatArray
    f: FloatArray
    A: FloatArray
    b: FloatArray
    active: NDArray[np.bool_]


@dataclass(frozen=True, eq=False)
class NNDM:
    r"""Discrete-time NNDM :math:`x_{k+1} = x_k + dt\, f(x_k, u_k + w_k)` (the paper's eq. 1).

    Parameters
    ----------
    net : ReLUNetwork
        ``f``; its input is ``[x; u]`` (``state_dim + control_dim`` entries) and its
        output has ``state_dim`` entries.
    state_dim : int
        ``n_x``; ``control_dim = net.n_in - state_dim``.
    dt : float
        Sampling time (> 0), in the same time unit as ``f``'s derivative.
    """

    net: ReLUNetwork
    state_dim: int
    dt: float

    def __init__(self, net: ReLUNetwork, state_dim: int, dt: float = 0.1) -> None:
        if not isinstance(net, ReLUNetwork):
            raise TypeError(f"`net` must be a ReLUNetwork; got {type(net).__name__}.")
        if isinstance(state_dim, bool) or not isinstance(state_dim, (int, np.integer)):
            raise ValidationError(f"`state_dim` must be an integer; got {state_dim!r}.")
        if not 1 <= state_dim < net.n_in:
            raise ValidationError(
                f"`state_dim` must be between 1 and {net.n_in - 1} (the network has {net.n_in} inputs, "
                f"state then control); got {state_dim}."
            )
        if net.n_out != state_dim:
            raise ShapeError(
                f"`net` has {net.n_out} outputs; expected {state_dim} (= `state_dim`), one derivative per state."
            )
        object.__setattr__(self, "net", net)
        object.__setattr__(self, "state_dim", int(state_dim))
        object.__setattr__(self, "dt", check_positive_float("dt", dt))

    @property
    def control_dim(self) -> int:
        """``n_u = net.n_in - state_dim``."""
        return self.net.n_in - self.state_dim

    def __repr__(self) -> str:
        return f"NNDM(net={self.net!r}, state_dim={self.state_dim}, control_dim={self.control_dim}, dt={self.dt})"

    def _arr(self, name: str, value: ArrayLike, size: int) -> FloatArray:
        arr = as_float_array(name, value)
        if arr.ndim == 0 and size == 1:
            arr = arr.reshape(1)
        if arr.ndim not in (1, 2) or arr.shape[-1] != size:
            raise ShapeError(f"`{name}` has shape {arr.shape}; expected ({size},) or (batch, {size}).")
        return check_finite(name, arr)

    def step(self, x: ArrayLike, u: ArrayLike, w: ArrayLike | None = None) -> FloatArray:
        """One step ``x + dt f(x, u + w)``; batched over a leading axis of any argument.

        Parameters
        ----------
        x : array_like, shape ``(n_x,)`` or ``(batch, n_x)``
        u, w : array_like, shape ``(n_u,)`` or ``(batch, n_u)``; ``w`` defaults to 0.
        """
        X = self._arr("x", x, self.state_dim)
        U = self._arr("u", u, self.control_dim)
        if w is not None:
            U = U + self._arr("w", w, self.control_dim)
        return self._step(X, U)

    def _step(self, X: FloatArray, U: FloatArray) -> FloatArray:
        """Trusted batched step, ``U`` already perturbed."""
        single = X.ndim == 1 and U.ndim == 1
        X2, U2 = np.atleast_2d(X), np.atleast_2d(U)
        n = max(X2.shape[0], U2.shape[0])
        if X2.shape[0] not in (1, n) or U2.shape[0] not in (1, n):
            raise ShapeError(f"batch sizes of `x` ({X2.shape[0]}) and `u` ({U2.shape[0]}) do not broadcast.")
        Z = np.concatenate([np.broadcast_to(X2, (n, X2.shape[1])), np.broadcast_to(U2, (n, U2.shape[1]))], axis=1)
        out = np.broadcast_to(X2, (n, X2.shape[1])) + self.dt * self.net.forward(Z)
        return out[0] if single else out

    def rollout(self, x0: ArrayLike, us: ArrayLike, ws: ArrayLike | None = None) -> FloatArray:
        """Trajectory ``x_0..x_k`` under controls ``u_0..u_{k-1}`` and perturbations ``w``.

        Parameters
        ----------
        x0 : array_like, shape ``(n_x,)`` or ``(batch, n_x)``
        us : array_like, shape ``(k, n_u)`` (shared by the batch) or ``(batch, k, n_u)``
        ws : array_like, optional, shape ``(k, n_u)`` or ``(batch, k, n_u)``

        Returns
        -------
        ndarray, shape ``(k + 1, n_x)`` or ``(batch, k + 1, n_x)``
        """
        X0 = self._arr("x0", x0, self.state_dim)
        U = self._controls("us", us)
        if ws is not None:
            Wd = self._controls("ws", ws)
            if Wd.shape[-2] != U.shape[-2]:
                raise ShapeError(f"`ws` has {Wd.shape[-2]} steps but `us` has {U.shape[-2]}; expected the same.")
            U = U + Wd
        k = U.shape[-2]
        batched = X0.ndim == 2 or U.ndim == 3
        n = max(X0.shape[0] if X0.ndim == 2 else 1, U.shape[0] if U.ndim == 3 else 1)
        X = np.broadcast_to(np.atleast_2d(X0), (n, self.state_dim))
        traj = self._rollout(X, np.broadcast_to(U if U.ndim == 3 else U[None], (n, k, self.control_dim)))
        return traj if batched else traj[0]

    def _rollout(self, X0: FloatArray, U: FloatArray) -> FloatArray:
        """Trusted batched rollout: ``X0`` ``(n, n_x)``, ``U`` ``(n, k, n_u)`` already perturbed -> ``(n, k + 1, n_x)``.

        :meth:`rollout`'s arithmetic without its validation, for inner code on numbers it
        validated or made (the MPC steps call it several times per step).
        """
        n, k = U.shape[0], U.shape[1]
        traj = np.empty((n, k + 1, self.state_dim))
        traj[:, 0] = X = X0
        for i in range(k):
            X = self._step(X, U[:, i])
            traj[:, i + 1] = X
        return traj

    def affine_region(
        self, x0: ArrayLike, us: ArrayLike, shift: ArrayLike | None = None, active: ArrayLike | None = None
    ) -> AffineRegion:
        """The activation region of the rollout from ``x0`` under ``us + shift``, as an affine map of ``us``.

        Parameters
        ----------
        x0 : array_like, shape ``(n_x,)``
        us : array_like, shape ``(N, n_u)``
            The controls the map is affine in.
        shift : array_like, shape ``(N, n_u)``, optional
            Added to ``us`` in the network's input (a perturbation ``w``); default zero.
        active : array_like of bool, optional
            Forces a pattern (one entry per hidden neuron and step, step-major). By default
            it is the pattern at ``us``, where a pre-activation of exactly 0 counts as
            inactive, as in :meth:`ReLUNetwork.jacobian`; the tie is harmless, since such a
            point lies on the face shared by both regions.

        Returns
        -------
        AffineRegion
        """
        X0 = self._arr("x0", x0, self.state_dim)
        U = self._controls("us", us)
        if X0.ndim != 1 or U.ndim != 2:
            raise ShapeError(f"`x0` and `us` must be one state and one sequence; got shapes {X0.shape} and {U.shape}.")
        S = None if shift is None else self._controls("shift", shift)
        if S is not None and S.shape != U.shape:
            raise ShapeError(f"`shift` has shape {S.shape}; expected {U.shape}, the shape of `us`.")
        pattern = None
        if active is not None:
            pattern = np.asarray(active, dtype=bool).reshape(-1)
            m = U.shape[0] * sum(w.shape[0] for w in self.net.weights[:-1])
            if pattern.size != m:
                raise ShapeError(f"`active` has {pattern.size} entries; expected {m}, one per hidden neuron and step.")
        return self._affine_region(X0, U, S, pattern)

    def _affine_region(
        self, x: FloatArray, u: FloatArray, shift: FloatArray | None, active: NDArray[np.bool_] | None
    ) -> AffineRegion:
        """Trusted :meth:`affine_region`: ``x`` ``(n_x,)``, ``u`` and ``shift`` ``(N, n_u)``."""
        net, dt = self.net, self.dt
        N, nu = u.shape
        nx, n = self.state_dim, u.size
        F = np.zeros((N + 1, nx, n))
        f = np.zeros((N + 1, nx))
        f[0] = x
        # per hidden layer and step, the pre-activation [A | a] (z = A û + a) before the mask;
        # the faces' signs are applied once at the end
        pre: list[FloatArray] = []
        pattern: list[NDArray[np.bool_]] = []
        start = 0
        value = np.asarray(x, dtype=np.float64)
        flat = u.reshape(-1)
        eye = np.eye(nu)
        last = net.n_layers - 1
        for i in range(N):
            # [A | a] of the network input (x_i, u_i + w_i) in û
            Y = np.zeros((nx + nu, n + 1))
            Y[:nx, :n] = F[i]
            Y[:nx, n] = f[i]
            Y[nx:, i * nu : (i + 1) * nu] = eye
            if shift is not None:
                Y[nx:, n] = shift[i]
            z = np.concatenate([value, u[i] + (0.0 if shift is None else shift[i])])
            for j, (W, bias) in enumerate(zip(net.weights, net.biases, strict=True)):
                Y = W @ Y
                Y[:, n] += bias
                z = W @ z + bias
                if j == last:
                    break
                width = W.shape[0]
                on = (z > 0.0) if active is None else active[start : start + width]
                start += width
                pre.append(Y)
                pattern.append(on)
                Y, z = Y * on[:, None], z * on
            F[i + 1] = F[i] + dt * Y[:, :n]
            f[i + 1] = f[i] + dt * Y[:, n]
            value = f[i + 1] + F[i + 1] @ flat
        if not pre:  # an affine network: one region, no faces
            return AffineRegion(F, f, np.zeros((0, n)), np.zeros(0), np.zeros(0, dtype=bool))
        rows = np.concatenate(pre)
        on_all = np.concatenate(pattern)
        # inactive: z <= 0; active: -z <= 0
        rows[on_all] *= -1.0
        return AffineRegion(F, f, rows[:, :n], -rows[:, n], on_all)

    def _controls(self, name: str, value: Any) -> FloatArray:
        arr = as_float_array(name, value)
        if arr.ndim == 1 and self.control_dim == 1:
            arr = arr[:, None]
        if arr.ndim not in (2, 3) or arr.shape[-1] != self.control_dim:
            raise ShapeError(
                f"`{name}` has shape {arr.shape}; expected (k, {self.control_dim}) or (batch, k, {self.control_dim})."
            )
        if arr.shape[-2] == 0:
            raise ValidationError(f"`{name}` is empty; expected at least one step.")
        return check_finite(name, arr)
