"""Independent reference implementations of the relaxed bounds, for the tests.

Deliberately simple: plain Python loops over layers, neurons and rows, no batching and
nothing shared with milpreach except the network's weight arrays. Written from the
definitions: IBP; CROWN (Zhang et al. 2018) with CROWN intermediate bounds, the adaptive
lower slope (1 iff u > -l), the upper line u/(u-l)(h-l), identity/zero for stable
neurons, and each neuron's side chosen by the sign of its back-propagated coefficient;
the per-step reach; the paper's Theorem 1 recursion with its block matrices and
Corollary 1; and the unrolled (one-shot) CROWN, obtained by lowering the whole horizon
into one plain ReLU network and running the same reference CROWN on it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

Vector = list[float]
Matrix = list[list[float]]


# ---------------------------------------------------------------------- small helpers
def to_lists(weights, biases) -> tuple[list[Matrix], list[Vector]]:
    """Copy the weights into nested Python lists of floats."""
    Ws = [[[float(v) for v in row] for row in W] for W in weights]
    bs = [[float(v) for v in b] for b in biases]
    return Ws, bs


def matmul(A: Matrix, B: Matrix) -> Matrix:
    """Textbook triple loop."""
    n_inner = len(B)
    n_cols = len(B[0]) if B else 0
    return [[sum(A[r][k] * B[k][c] for k in range(n_inner)) for c in range(n_cols)] for r in range(len(A))]


def matvec(A: Matrix, x: Vector) -> Vector:
    return [sum(a * v for a, v in zip(row, x)) for row in A]


def interval_affine(W: Matrix, b: Vector, lo: Vector, hi: Vector) -> tuple[Vector, Vector]:
    """Exact bounds of ``W z + b`` over the box ``[lo, hi]``, neuron by neuron."""
    out_lo, out_hi = [], []
    for j, row in enumerate(W):
        low = b[j]
        high = b[j]
        for i, w in enumerate(row):
            if w >= 0:
                low += w * lo[i]
                high += w * hi[i]
            else:
                low += w * hi[i]
                high += w * lo[i]
        out_lo.append(low)
        out_hi.append(high)
    return out_lo, out_hi


def concretize_rows(A: Matrix, b: Vector, lo: Vector, hi: Vector, upper: bool) -> Vector:
    """Corollary 1: ``(A)+ lo + (A)- hi + b`` (lower) or ``(A)+ hi + (A)- lo + b`` (upper)."""
    out = []
    for r, row in enumerate(A):
        total = b[r]
        for i, a in enumerate(row):
            if (a >= 0) == upper:
                total += a * hi[i]
            else:
                total += a * lo[i]
        out.append(total)
    return out


# ---------------------------------------------------------------------- IBP
def ref_ibp(weights, biases, lo, hi) -> tuple[Vector, Vector]:
    """Interval arithmetic layer by layer; ReLU after every layer but the last."""
    Ws, bs = to_lists(weights, biases)
    lo, hi = [float(v) for v in lo], [float(v) for v in hi]
    for layer, (W, b) in enumerate(zip(Ws, bs)):
        lo, hi = interval_affine(W, b, lo, hi)
        if layer < len(Ws) - 1:
            lo = [max(v, 0.0) for v in lo]
            hi = [max(v, 0.0) for v in hi]
    return lo, hi


# ---------------------------------------------------------------------- CROWN
def relu_lines(low: float, up: float) -> tuple[float, float, float]:
    """(upper slope, upper intercept, lower slope) of the CROWN relaxation on [low, up]."""
    if low >= 0:
        return 1.0, 0.0, 1.0
    if up <= 0:
        return 0.0, 0.0, 0.0
    slope = up / (up - low)
    return slope, -slope * low, 1.0 if up > -low else 0.0


@dataclass
class CrownResult:
    lower_A: Matrix
    lower_b: Vector
    upper_A: Matrix
    upper_b: Vector
    lower: Vector  # concretized over the input box
    upper: Vector
    pre: list[tuple[Vector, Vector]]  # pre-activation bounds of each hidden layer


def backsubstitute(Ws: list[Matrix], bs: list[Vector], j: int, lines: list[list[tuple[float, float, float]]]):
    """Linear bounds of layer ``j``'s affine output in the network input.

    ``lines[i][k]`` is the relaxation of neuron ``k`` of hidden layer ``i`` (< j).
    """
    up_A = [row[:] for row in Ws[j]]
    lo_A = [row[:] for row in Ws[j]]
    up_b = bs[j][:]
    lo_b = bs[j][:]
    for i in range(j - 1, -1, -1):
        n = len(lines[i])
        new_up = [[0.0] * n for _ in up_A]
        new_lo = [[0.0] * n for _ in lo_A]
        for r in range(len(up_A)):
            for k in range(n):
                su, tu, sl = lines[i][k]
                c = up_A[r][k]
                if c >= 0:  # the upper bound needs an upper line where the coefficient is >= 0
                    new_up[r][k] = c * su
                    up_b[r] += c * tu
                else:
                    new_up[r][k] = c * sl
                c = lo_A[r][k]
                if c >= 0:
                    new_lo[r][k] = c * sl
                else:
                    new_lo[r][k] = c * su
                    lo_b[r] += c * tu
        # through the affine layer i: coefficient @ W_i, bias += coefficient @ b_i
        for r in range(len(up_A)):
            up_b[r] += sum(new_up[r][k] * bs[i][k] for k in range(n))
            lo_b[r] += sum(new_lo[r][k] * bs[i][k] for k in range(n))
        up_A = matmul(new_up, Ws[i])
        lo_A = matmul(new_lo, Ws[i])
    return lo_A, lo_b, up_A, up_b


def ref_crown(weights, biases, lo, hi, pre_override: list[tuple[Vector, Vector]] | None = None) -> CrownResult:
    """CROWN with CROWN intermediate bounds (or the given ``pre_override`` bounds)."""
    Ws, bs = to_lists(weights, biases)
    lo, hi = [float(v) for v in lo], [float(v) for v in hi]
    lines: list[list[tuple[float, float, float]]] = []
    pre: list[tuple[Vector, Vector]] = []
    for j in range(len(Ws) - 1):
        if pre_override is not None:
            l_j, u_j = pre_override[j]
        else:
            A_l, b_l, A_u, b_u = backsubstitute(Ws, bs, j, lines)
            l_j = concretize_rows(A_l, b_l, lo, hi, upper=False)
            u_j = concretize_rows(A_u, b_u, lo, hi, upper=True)
        pre.append((l_j, u_j))
        lines.append([relu_lines(low, up) for low, up in zip(l_j, u_j)])
    A_l, b_l, A_u, b_u = backsubstitute(Ws, bs, len(Ws) - 1, lines)
    return CrownResult(
        A_l,
        b_l,
        A_u,
        b_u,
        concretize_rows(A_l, b_l, lo, hi, upper=False),
        concretize_rows(A_u, b_u, lo, hi, upper=True),
        pre,
    )


# ---------------------------------------------------------------------- NNDM reach
def ref_step(weights, biases, nx: int, dt: float, lo, hi) -> CrownResult:
    """One-step bound of ``x + dt f(x, u)`` over ``[lo, hi]`` (the paper's eq. 5)."""
    f = ref_crown(weights, biases, lo, hi)
    n = len(f.lower_A[0])

    def lift(A: Matrix) -> Matrix:
        return [[(1.0 if c == r else 0.0) + dt * A[r][c] for c in range(n)] for r in range(nx)]

    A_l, A_u = lift(f.lower_A), lift(f.upper_A)
    b_l = [dt * v for v in f.lower_b]
    b_u = [dt * v for v in f.upper_b]
    lo, hi = [float(v) for v in lo], [float(v) for v in hi]
    return CrownResult(
        A_l,
        b_l,
        A_u,
        b_u,
        concretize_rows(A_l, b_l, lo, hi, upper=False),
        concretize_rows(A_u, b_u, lo, hi, upper=True),
        f.pre,
    )


def ref_reach_ibp(weights, biases, nx, dt, x_lo, x_hi, controls):
    """R_{k+1} = R_k + dt * IBP(f over R_k x U_k) (the state and f bounded separately)."""
    boxes = []
    lo, hi = list(map(float, x_lo)), list(map(float, x_hi))
    for u_lo, u_hi in controls:
        f_lo, f_hi = ref_ibp(weights, biases, lo + list(u_lo), hi + list(u_hi))
        lo = [lo[i] + dt * f_lo[i] for i in range(nx)]
        hi = [hi[i] + dt * f_hi[i] for i in range(nx)]
        boxes.append((lo, hi))
    return boxes


def ref_reach_per_step(weights, biases, nx, dt, x_lo, x_hi, controls):
    """R_{k+1} = box of the one-step CROWN bound over R_k x U_k."""
    boxes = []
    lo, hi = list(map(float, x_lo)), list(map(float, x_hi))
    for u_lo, u_hi in controls:
        s = ref_step(weights, biases, nx, dt, lo + list(u_lo), hi + list(u_hi))
        lo, hi = s.lower, s.upper
        boxes.append((lo, hi))
    return boxes


@dataclass
class RecursionResult:
    boxes: list[tuple[Vector, Vector]]  # R_1..R_k
    W_lo: list[np.ndarray]  # Theorem 1 weights of x_k in (x_0, u_0..u_{k-1}), one per k
    b_lo: list[np.ndarray]
    W_up: list[np.ndarray]
    b_up: list[np.ndarray]
    steps: list[CrownResult]  # one-step bounds of x_{j+1} in (x_j, u_j) over R_j x U_j


def _pos(M: np.ndarray) -> np.ndarray:  # the paper's (.)_+ = ReLU(.)
    return np.where(M > 0, M, 0.0)


def _neg(M: np.ndarray) -> np.ndarray:  # the paper's (.)_- = -ReLU(-.)
    return np.where(M < 0, M, 0.0)


def theorem1(steps: list[CrownResult], nx: int, nu: int):
    """Theorem 1 for k = len(steps): bounds of x_k in (x_0, u_0, ..., u_{k-1}).

    ``steps[j]`` is the symbolic linear bound of x_{j+1} in (x_j, u_j) (eq. 5). The
    iteration i = 1..k-1 eliminates x_{k-i} with the block matrices
    [[W_{x_{k-i}}, 0], [0, I_{i m_u}]], applying (.)+ and (.)- to the full matrices.
    """
    k = len(steps)
    last = steps[k - 1]
    W_lo, b_lo = np.array(last.lower_A), np.array(last.lower_b)
    W_up, b_up = np.array(last.upper_A), np.array(last.upper_b)
    for i in range(1, k):
        S = steps[k - i - 1]  # bound of x_{k-i} in (x_{k-i-1}, u_{k-i-1})
        eye = np.eye(i * nu)
        z_right = np.zeros((nx, i * nu))
        z_left = np.zeros((i * nu, nx + nu))
        M_lo = np.block([[np.array(S.lower_A), z_right], [z_left, eye]])
        M_up = np.block([[np.array(S.upper_A), z_right], [z_left, eye]])
        c_lo = np.concatenate([np.array(S.lower_b), np.zeros(i * nu)])
        c_up = np.concatenate([np.array(S.upper_b), np.zeros(i * nu)])
        new_W_lo = _pos(W_lo) @ M_lo + _neg(W_lo) @ M_up
        new_W_up = _pos(W_up) @ M_up + _neg(W_up) @ M_lo
        b_lo = b_lo + _pos(W_lo) @ c_lo + _neg(W_lo) @ c_up
        b_up = b_up + _pos(W_up) @ c_up + _neg(W_up) @ c_lo
        W_lo, W_up = new_W_lo, new_W_up
    return W_lo, b_lo, W_up, b_up


def corollary1(W_lo, b_lo, W_up, b_up, lo: Vector, hi: Vector) -> tuple[Vector, Vector]:
    """R_k = [(W_lo)+ lo + (W_lo)- hi + b_lo, (W_up)- lo + (W_up)+ hi + b_up]."""
    lo_v, hi_v = np.array(lo), np.array(hi)
    low = _pos(W_lo) @ lo_v + _neg(W_lo) @ hi_v + b_lo
    high = _neg(W_up) @ lo_v + _pos(W_up) @ hi_v + b_up
    return [float(v) for v in low], [float(v) for v in high]


def ref_reach_recursion(weights, biases, nx, dt, x_lo, x_hi, controls) -> RecursionResult:
    """The paper's reach: one-step bounds over R_j x U_j, Theorem 1, Corollary 1."""
    nu = len(controls[0][0])
    R_lo, R_hi = list(map(float, x_lo)), list(map(float, x_hi))
    dom_lo, dom_hi = list(R_lo), list(R_hi)
    steps: list[CrownResult] = []
    out = RecursionResult([], [], [], [], [], steps)
    for u_lo, u_hi in controls:
        steps.append(ref_step(weights, biases, nx, dt, R_lo + list(u_lo), R_hi + list(u_hi)))
        dom_lo += list(map(float, u_lo))
        dom_hi += list(map(float, u_hi))
        W_lo, b_lo, W_up, b_up = theorem1(steps, nx, nu)
        R_lo, R_hi = corollary1(W_lo, b_lo, W_up, b_up, dom_lo, dom_hi)
        out.boxes.append((R_lo, R_hi))
        out.W_lo.append(W_lo)
        out.b_lo.append(b_lo)
        out.W_up.append(W_up)
        out.b_up.append(b_up)
    return out


# ---------------------------------------------------------------------- unrolled
def lift_horizon(weights, biases, nx: int, nu: int, dt: float, horizon: int, shift: float = -100.0):
    """The NNDM over ``horizon`` steps as one plain ReLU network ``[x0; u_0..u_{k-1}] -> x_k``.

    Quantities that must cross a ReLU unchanged (the state for the skip connection, the
    controls of later steps) ride on pass-through neurons ``relu(v - shift)``; with
    ``shift`` far below every value they are stably active, which CROWN treats as the
    identity, so CROWN on this network is CROWN on the unrolled graph. Consecutive affine
    maps (end of one step, start of the next) are composed. Returns
    ``(weights, biases, passthrough)``, ``passthrough[i]`` the indices of the pass-through
    neurons of hidden layer ``i`` (their pre-activation lower bounds must be > 0).
    """
    Ws = [np.array(W, dtype=float) for W in weights]
    bs = [np.array(b, dtype=float) for b in biases]
    n_hidden = len(Ws) - 1
    assert n_hidden >= 1, "lift_horizon needs at least one hidden layer"
    affines: list[tuple[np.ndarray, np.ndarray]] = []  # each followed by a ReLU, except the last
    passthrough: list[list[int]] = []
    # the current affine "carry" maps the network input to s_i = [x_i; u_i; ...; u_{k-1}]
    carry_W = np.eye(nx + horizon * nu)
    carry_b = np.zeros(nx + horizon * nu)
    for i in range(horizon):
        rest = (horizon - i - 1) * nu  # controls still to carry after this step
        for layer in range(n_hidden):
            h = Ws[layer].shape[0]
            if layer == 0:
                # rows: [W0 [x_i; u_i] + b0 ; x_i - shift ; u_{i+1..} - shift] from s_i
                width_in = nx + nu + rest
                G = np.zeros((h + nx + rest, width_in))
                g = np.zeros(h + nx + rest)
                G[:h, : nx + nu] = Ws[0]
                g[:h] = bs[0]
                G[h : h + nx, :nx] = np.eye(nx)
                G[h + nx :, nx + nu :] = np.eye(rest)
                g[h:] = -shift
                W_full, b_full = G @ carry_W, G @ carry_b + g
            else:
                prev_h = Ws[layer - 1].shape[0]
                W_full = np.zeros((h + nx + rest, prev_h + nx + rest))
                b_full = np.zeros(h + nx + rest)
                W_full[:h, :prev_h] = Ws[layer]
                b_full[:h] = bs[layer]
                W_full[h:, prev_h:] = np.eye(nx + rest)
            affines.append((W_full, b_full))
            passthrough.append(list(range(h, h + nx + rest)))
        # end of step: s_{i+1} = [x_i + dt (W_L a + b_L); u_{i+1..}] in the last hidden layer
        last_h = Ws[-2].shape[0]
        carry_W = np.zeros((nx + rest, last_h + nx + rest))
        carry_b = np.zeros(nx + rest)
        carry_W[:nx, :last_h] = dt * Ws[-1]
        carry_W[:nx, last_h : last_h + nx] = np.eye(nx)
        carry_b[:nx] = dt * bs[-1] + shift
        carry_W[nx:, last_h + nx :] = np.eye(rest)
        carry_b[nx:] = shift
    affines.append((carry_W[:nx], carry_b[:nx]))
    return [W for W, _ in affines], [b for _, b in affines], passthrough


def ref_reach_unrolled(weights, biases, nx, dt, x_lo, x_hi, controls, pre_override=None):
    """One-shot CROWN bounds of x_k in (x_0, u_0..u_{k-1}) for k = 1..len(controls).

    ``pre_override[k-1]``, when given, replaces the lifted network's pre-activation bounds
    for the horizon-k problem (a list per hidden layer of the lifted network).
    """
    nu = len(controls[0][0])
    out: list[CrownResult] = []
    lo = list(map(float, x_lo))
    hi = list(map(float, x_hi))
    for k in range(1, len(controls) + 1):
        lo = lo + list(map(float, controls[k - 1][0]))
        hi = hi + list(map(float, controls[k - 1][1]))
        LW, Lb, passthrough = lift_horizon(weights, biases, nx, nu, dt, k)
        res = ref_crown(LW, Lb, lo, hi, None if pre_override is None else pre_override[k - 1])
        for layer, idx in enumerate(passthrough):
            worst = min(res.pre[layer][0][i] for i in idx) if idx else 1.0
            assert worst > 0, f"pass-through neuron of lifted layer {layer} is not stably active ({worst})"
        out.append(res)
    return out


def lifted_preactivations_from_graph(pre_boxes: dict, n_hidden: int, nx: int, nu: int, horizon: int, shift=-100.0):
    """Lifted-network pre-activation bounds for a horizon-k problem from per-graph-node boxes.

    The z-neurons take the given boxes; the pass-through neurons get bounds that are
    certainly positive (their values are the state/control minus ``shift``), so they are
    stably active whatever the exact numbers.
    """
    out = []
    for i in range(horizon):
        rest = (horizon - i - 1) * nu
        for layer in range(n_hidden):
            box = pre_boxes["z", i, layer]
            lo = [float(v) for v in box.lower] + [1.0] * (nx + rest)
            hi = [float(v) for v in box.upper] + [2.0 * abs(shift)] * (nx + rest)
            out.append((lo, hi))
    return out


def ref_stepwise_pre(weights, biases, nx, dt, x_lo, x_hi, controls, boxes) -> dict:
    """Pre-activation bounds of step j's network over R_j x U_j, keyed ("z", j, layer).

    ``boxes`` are a step-wise method's R_1..R_k (R_0 is the x0 box); the result has
    ``.lower``/``.upper`` objects as :func:`lifted_preactivations_from_graph` expects.
    """
    states = [(list(map(float, x_lo)), list(map(float, x_hi))), *boxes[:-1]]
    out = {}
    for j, ((lo, hi), (u_lo, u_hi)) in enumerate(zip(states, controls)):
        step = ref_step(weights, biases, nx, dt, list(lo) + list(u_lo), list(hi) + list(u_hi))
        for layer, (l_j, u_j) in enumerate(step.pre):
            out["z", j, layer] = _Bounds(np.array(l_j), np.array(u_j))
    return out


@dataclass
class _Bounds:
    lower: np.ndarray
    upper: np.ndarray
