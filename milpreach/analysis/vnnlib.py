r"""VNN-LIB properties: parse the competition's subset and decide it for a ReLU network.

A ``.vnnlib`` file asserts the *unsafe* region: input boxes and linear output constraints.
:func:`verify_property` proves it empty (CROWN, then an exact branch and bound or MILP) or
finds an input in it.
"""

from __future__ import annotations

import re
import time
from dataclasses import dataclass
from os import PathLike
from pathlib import Path
from typing import Any

import numpy as np
import scipy.sparse as sp

from milpreach.analysis.bab import minimize
from milpreach.bounds.crown import crown
from milpreach.core.errors import ShapeError, UnsupportedSpecError, ValidationError
from milpreach.core.network import ReLUNetwork
from milpreach.core.sets import Box
from milpreach.core.validation import FloatArray, readonly
from milpreach.encoders.network import encode_network
from milpreach.milp.model import MILPModel
from milpreach.milp.status import SolveStatus
from milpreach.solvers.highs import HighsSolver

__all__ = ["PropertyResult", "VnnlibProperty", "parse_vnnlib", "verify_property"]

#: Verdicts of :class:`PropertyResult`, and the VNN-COMP result words they are written as.
VERDICTS = {"holds": "unsat", "violated": "sat", "unknown": "unknown"}

#: Exact engines of :func:`verify_property` for the cases CROWN leaves open.
METHODS = ("bab", "milp")

_VAR = re.compile(r"^([XY])_(\d+)$")
_MAX_DISJUNCTS = 10_000


# ---------------------------------------------------------------------- the parsed property
@dataclass(frozen=True, eq=False)
class VnnlibProperty:
    r"""A property in disjunctive normal form: the unsafe set is the union of its cases.

    Case ``k`` is ``{x in boxes[k] : G_k [x; f(x)] <= h_k}``.

    Attributes
    ----------
    n_inputs, n_outputs : int
        The declared ``X_i`` and ``Y_j``.
    boxes : tuple of Box
        Each case's input box, shape ``(n_inputs,)``.
    G : tuple of ndarray, shape ``(m_k, n_inputs + n_outputs)``
    h : tuple of ndarray, shape ``(m_k,)``
    source : str
        The file name, or ``"<text>"``.
    """

    n_inputs: int
    n_outputs: int
    boxes: tuple[Box, ...]
    G: tuple[FloatArray, ...]
    h: tuple[FloatArray, ...]
    source: str

    def violation(self, k: int, x: Any, y: Any) -> FloatArray:
        """``max_i (G_k [x; y] - h_k)_i`` per point: ``<= 0`` inside case ``k``. Shapes ``(batch, n)``."""
        v = np.hstack([np.atleast_2d(x), np.atleast_2d(y)])
        if self.G[k].shape[0] == 0:
            return np.zeros(v.shape[0])
        return np.max(v @ self.G[k].T - self.h[k], axis=1)


class _Lin:
    """A linear term ``coef . [X; Y] + const``."""

    __slots__ = ("coef", "const")

    def __init__(self, coef: FloatArray, const: float) -> None:
        self.coef, self.const = coef, const

    def is_const(self) -> bool:
        return not np.any(self.coef)


class _Parser:
    def __init__(self, text: str, source: str) -> None:
        self.source = source
        self.tokens: list[tuple[str, int]] = []
        for number, line in enumerate(text.splitlines(), start=1):
            line = line.split(";", 1)[0]
            for tok in re.findall(r"\(|\)|[^\s()]+", line):
                self.tokens.append((tok, number))
        self.names: dict[str, int] = {}
        self.decl_line: dict[str, int] = {}
        self.n_x = self.n_y = 0

    def where(self, line: int) -> str:
        return f"VNN-LIB {self.source}, line {line}"

    def sexprs(self) -> list[Any]:
        """Nested lists of ``(token, line)`` leaves."""
        stack: list[list[Any]] = [[]]
        opened: list[int] = []
        for tok, line in self.tokens:
            if tok == "(":
                stack.append([])
                opened.append(line)
            elif tok == ")":
                if len(stack) == 1:
                    raise ValidationError(f"{self.where(line)}: unbalanced ')'.")
                done = stack.pop()
                stack[-1].append((done, opened.pop()))
            else:
                stack[-1].append((tok, line))
        if opened:
            raise ValidationError(f"{self.where(opened[-1])}: this '(' is never closed.")
        return stack[0]

    # -------------------------------------------------------------- terms
    def term(self, node: Any) -> _Lin:
        value, line = node
        n = self.n_x + self.n_y
        if isinstance(value, str):
            if value in self.names:
                coef = np.zeros(n)
                coef[self.names[value]] = 1.0
                return _Lin(coef, 0.0)
            try:
                return _Lin(np.zeros(n), float(value))
            except ValueError:
                raise ValidationError(
                    f"{self.where(line)}: {value!r} is neither a declared variable nor a number."
                ) from None
        if not value or not isinstance(value[0][0], str):
            raise UnsupportedSpecError(f"{self.where(line)}: expected a term; got an empty or nested list.")
        op, args = value[0][0], [self.term(a) for a in value[1:]]
        if op == "+" and args:
            return _Lin(sum(a.coef for a in args), sum(a.const for a in args))
        if op == "-" and len(args) == 1:
            return _Lin(-args[0].coef, -args[0].const)
        if op == "-" and len(args) > 1:
            rest = args[1:]
            return _Lin(args[0].coef - sum(a.coef for a in rest), args[0].const - sum(a.const for a in rest))
        if op == "*" and args:
            variable = [a for a in args if not a.is_const()]
            if len(variable) > 1:
                raise UnsupportedSpecError(f"{self.where(line)}: a product of variables is not linear.")
            scale = float(np.prod([a.const for a in args if a.is_const()]))
            if not variable:
                return _Lin(np.zeros(n), scale)
            return _Lin(scale * variable[0].coef, scale * variable[0].const)
        raise UnsupportedSpecError(
            f"{self.where(line)}: the term operator {op!r} is not supported; expected +, -, * of linear terms."
        )

    # -------------------------------------------------------------- formulas, as DNF: list of cases of atoms
    def formula(self, node: Any) -> list[list[tuple[FloatArray, float]]]:
        value, line = node
        if isinstance(value, str) or not value or not isinstance(value[0][0], str):
            raise UnsupportedSpecError(f"{self.where(line)}: expected a formula (and, or, <=, >=, <, >, =).")
        op, args = value[0][0], value[1:]
        if op == "and":
            cases: list[list[tuple[FloatArray, float]]] = [[]]
            for a in args:
                sub = self.formula(a)
                cases = [c + s for c in cases for s in sub]
                if len(cases) > _MAX_DISJUNCTS:
                    raise UnsupportedSpecError(
                        f"{self.where(line)}: the property expands to more than {_MAX_DISJUNCTS} cases."
                    )
            return cases
        if op == "or":
            return [c for a in args for c in self.formula(a)]
        if op in ("<=", ">=", "<", ">", "="):
            if len(args) != 2:
                raise ValidationError(f"{self.where(line)}: {op} needs two terms; got {len(args)}.")
            lhs, rhs = self.term(args[0]), self.term(args[1])
            d = _Lin(lhs.coef - rhs.coef, lhs.const - rhs.const)  # d <= 0, d >= 0, or d == 0
            le = (d.coef, -d.const)
            ge = (-d.coef, d.const)
            if op in ("<=", "<"):
                return [[le]]
            if op in (">=", ">"):
                return [[ge]]
            return [[le, ge]]
        raise UnsupportedSpecError(
            f"{self.where(line)}: the operator {op!r} is not supported; expected and, or, <=, >=, <, >, =."
        )

    # -------------------------------------------------------------- the file
    def parse(self) -> VnnlibProperty:
        forms = self.sexprs()
        cases: list[list[tuple[FloatArray, float]]] = [[]]
        asserts = []
        for value, line in forms:
            if isinstance(value, str) or not value or not isinstance(value[0][0], str):
                raise ValidationError(f"{self.where(line)}: expected (declare-const ...) or (assert ...).")
            head = value[0][0]
            if head == "declare-const":
                self.declare(value, line)
            elif head == "assert":
                if len(value) != 2:
                    raise ValidationError(f"{self.where(line)}: assert takes one formula; got {len(value) - 1}.")
                asserts.append(value[1])
            else:
                raise UnsupportedSpecError(
                    f"{self.where(line)}: {head!r} is not supported; expected declare-const or assert."
                )
        self.order_names()
        for a in asserts:
            sub = self.formula(a)
            cases = [c + s for c in cases for s in sub]
            if len(cases) > _MAX_DISJUNCTS:
                raise UnsupportedSpecError(
                    f"{self.where(a[1])}: the property expands to more than {_MAX_DISJUNCTS} cases."
                )
        return self.build(cases)

    def declare(self, value: list[Any], line: int) -> None:
        if len(value) != 3 or not isinstance(value[1][0], str) or value[2][0] != "Real":
            raise UnsupportedSpecError(
                f"{self.where(line)}: expected (declare-const X_i Real) or (declare-const Y_j Real)."
            )
        name = value[1][0]
        m = _VAR.match(name)
        if m is None:
            raise UnsupportedSpecError(f"{self.where(line)}: the variable {name!r} is not X_i or Y_j.")
        if name in self.decl_line:
            raise ValidationError(f"{self.where(line)}: {name} is declared twice.")
        self.decl_line[name] = line

    def order_names(self) -> None:
        xs = sorted(int(_VAR.match(n).group(2)) for n in self.decl_line if n[0] == "X")  # type: ignore[union-attr]
        ys = sorted(int(_VAR.match(n).group(2)) for n in self.decl_line if n[0] == "Y")  # type: ignore[union-attr]
        for letter, idx in (("X", xs), ("Y", ys)):
            if not idx:
                raise ValidationError(f"VNN-LIB {self.source} declares no {letter}_i variables.")
            if idx != list(range(len(idx))):
                missing = min(set(range(max(idx) + 1)) - set(idx))
                raise ValidationError(
                    f"VNN-LIB {self.source} declares {letter}_0..{letter}_{max(idx)} but not {letter}_{missing}."
                )
        self.n_x, self.n_y = len(xs), len(ys)
        self.names = {f"X_{i}": i for i in xs} | {f"Y_{j}": self.n_x + j for j in ys}

    def build(self, cases: list[list[tuple[FloatArray, float]]]) -> VnnlibProperty:
        nx = self.n_x
        boxes, Gs, hs = [], [], []
        for atoms in cases:
            lo, hi = np.full(nx, -np.inf), np.full(nx, np.inf)
            rows, rhs = [], []
            for a, d in atoms:
                nz = np.flatnonzero(a)
                if nz.size == 0:
                    if d < 0:  # 0 <= d is false: an empty case
                        lo[:] = np.inf
                    continue
                if nz.size == 1 and nz[0] < nx:  # a bound on one input
                    i, s = int(nz[0]), a[nz[0]]
                    if s > 0:
                        hi[i] = min(hi[i], d / s)
                    else:
                        lo[i] = max(lo[i], d / s)
                    continue
                rows.append(a)
                rhs.append(d)
            if np.any(lo > hi):
                continue  # an empty case asserts nothing
            if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
                i = int(np.flatnonzero(~(np.isfinite(lo) & np.isfinite(hi)))[0])
                raise UnsupportedSpecError(
                    f"VNN-LIB {self.source}: X_{i} has no finite lower and upper bound in case {len(boxes)}; "
                    "verify_property needs a bounded input box."
                )
            boxes.append(Box(lo, hi))
            Gs.append(readonly(np.array(rows).reshape(len(rows), nx + self.n_y)))
            hs.append(readonly(np.array(rhs, dtype=np.float64)))
        return VnnlibProperty(nx, self.n_y, tuple(boxes), tuple(Gs), tuple(hs), self.source)


def parse_vnnlib(spec: str | PathLike[str]) -> VnnlibProperty:
    """Parse a ``.vnnlib`` file (a path) or its text (a string holding ``(``).

    Supported: ``(declare-const X_i Real)``, ``(declare-const Y_j Real)`` and
    ``(assert F)`` with ``F`` built from ``and``, ``or``, and ``<=``, ``>=``, ``<``,
    ``>``, ``=`` of linear terms (numbers, variables, ``+``, ``-``, ``*`` by constants).
    Strict inequalities are read as non-strict. The conjunction of the asserts is
    expanded into cases (disjunctive normal form); in each case the constraints on a
    single input are its box and the others its linear constraints.

    Raises
    ------
    ValidationError
        For malformed text, naming the source and line.
    UnsupportedSpecError
        For constructs outside the subset, or an input without finite bounds.
    """
    if isinstance(spec, str) and "(" in spec:
        return _Parser(spec, "<text>").parse()
    p = Path(spec)
    if not p.exists():
        raise FileNotFoundError(f"`spec` {str(p)!r} does not exist.")
    return _Parser(p.read_text(), repr(str(p))).parse()


# ---------------------------------------------------------------------- the result
@dataclass(frozen=True, eq=False)
class PropertyResult:
    """The outcome of :func:`verify_property`.

    Attributes
    ----------
    verdict : {"holds", "violated", "unknown"}
        ``"holds"``: no input of the boxes reaches the asserted (unsafe) output region
        (VNN-COMP ``unsat``); ``"violated"``: one does (``sat``); ``"unknown"``: neither
        was shown within the timeout.
    counterexample : tuple of ndarray or None
        ``(x, y)`` with ``y = net.forward(x)``, when violated.
    time : float
        Wall-clock seconds.
    method : str
        What decided it: ``"sampling"``, ``"attack"``, ``"crown"``, ``"bab"`` or
        ``"milp"`` (the exact engine), or ``"timeout"`` / ``"limit"`` for unknown.
    cases : int
        Cases (disjuncts) in the property.
    timed_out : bool
        True when the timeout ended the search.
    """

    verdict: str
    counterexample: tuple[FloatArray, FloatArray] | None
    time: float
    method: str
    cases: int
    timed_out: bool = False

    @property
    def vnncomp(self) -> str:
        """The result word of VNN-COMP: ``unsat``, ``sat``, ``unknown`` or ``timeout``."""
        return "timeout" if self.timed_out else VERDICTS[self.verdict]

    def result_text(self) -> str:
        """The VNN-COMP result file: the word, then ``((X_0 v) ... (Y_0 v) ...)`` for ``sat``."""
        lines = [self.vnncomp]
        if self.counterexample is not None:
            x, y = self.counterexample
            pairs = [f"(X_{i} {float(v)!r})" for i, v in enumerate(x)] + [
                f"(Y_{j} {float(v)!r})" for j, v in enumerate(y)
            ]
            lines.append("(" + "\n ".join(pairs) + ")")
        return "\n".join(lines) + "\n"


# ---------------------------------------------------------------------- the decision procedure
def _search(
    net: ReLUNetwork, prop: VnnlibProperty, rng: np.random.Generator, deadline: float
) -> tuple[Any, str] | None:
    """Corners, random samples, then a projected (sub)gradient descent on the violation."""
    for k, box in enumerate(prop.boxes):
        n = prop.n_inputs
        pts = [box.center[None, :], box.sample(512, rng)]
        if n <= 10:
            corners = np.array(np.meshgrid(*[[0.0, 1.0]] * n, indexing="ij")).reshape(n, -1).T
            pts.append(box.lower + corners * (box.upper - box.lower))
        X = np.concatenate(pts)
        viol = prop.violation(k, X, net.forward(X))
        if viol.min() <= 0:
            x = X[int(np.argmin(viol))]
            return (x, net.forward(x)), "sampling"
        G, h = prop.G[k], prop.h[k]
        Gx, Gy = G[:, :n], G[:, n:]
        step0 = 0.1 * (box.upper - box.lower)
        for start in X[np.argsort(viol)[:5]]:
            x = start.copy()
            for it in range(50):
                if time.perf_counter() > deadline:
                    return None
                y = net.forward(x)
                r = G @ np.concatenate([x, y]) - h
                if r.max() <= 0:
                    return (x, y), "attack"
                i = int(np.argmax(r))
                grad = Gx[i] + Gy[i] @ net.jacobian(x)
                x = np.clip(x - step0 * np.sign(grad) / (1 + it / 10), box.lower, box.upper)
    return None


def _residual_bounds(net: ReLUNetwork, prop: VnnlibProperty, k: int) -> tuple[FloatArray, FloatArray]:
    """CROWN lower and upper bounds of each residual ``G_k [x; f(x)] - h_k`` over case ``k``'s box."""
    n, G, h, box = prop.n_inputs, prop.G[k], prop.h[k], prop.boxes[k]
    if G.shape[0] == 0:
        return np.zeros(0), np.zeros(0)
    Gx, Gy = G[:, :n], G[:, n:]
    spec = ReLUNetwork([*net.weights[:-1], Gy @ net.weights[-1]], [*net.biases[:-1], Gy @ net.biases[-1]])
    lb = crown(spec, box)
    A = lb.lower_A + Gx
    low = A @ box.center - np.abs(A) @ box.radius + lb.lower_b - h
    A = lb.upper_A + Gx
    high = A @ box.center + np.abs(A) @ box.radius + lb.upper_b - h
    return low, high


def _residual_network(
    net: ReLUNetwork, Gx: FloatArray, Gy: FloatArray, h: FloatArray, box: Box, lower: FloatArray
) -> ReLUNetwork:
    r"""A ReLU network with one output, equal on ``box`` to the largest residual of ``G [x; f(x)] <= h``.

    .. math::
        r(x) = \max_i \; (G_x)_i x + (G_y)_i f(x) - h_i .

    The inputs ride through the hidden layers of ``net`` in identity channels
    :math:`\mathrm{relu}(x - x_{lo}) = x - x_{lo}` (stable on the box); the residuals are
    folded into the layer after the last hidden one; then each ReLU layer of a max-tree
    halves their number with :math:`\max(p, q) = \mathrm{relu}(p - q) + \mathrm{relu}(q - L_q) + L_q`,
    where :math:`L_q \le q` on the box (from ``lower``), so the pass-through neuron is stable.
    ``ceil(log2 m)`` ReLU layers for ``m`` residuals; one residual is a linear output.

    Parameters
    ----------
    net : ReLUNetwork
    Gx : ndarray, shape ``(m, n_in)``
    Gy : ndarray, shape ``(m, n_out)``
    h : ndarray, shape ``(m,)``
    box : Box
        The input box ``(n_in,)`` on which the equality holds.
    lower : ndarray, shape ``(m,)``
        Sound lower bounds of the residuals on ``box`` (e.g. CROWN's).
    """
    n = net.n_in
    weights = [np.asarray(w) for w in net.weights[:-1]]
    biases = [np.asarray(b) for b in net.biases[:-1]]
    WL, bL = np.asarray(net.weights[-1]), np.asarray(net.biases[-1])
    xlo = np.asarray(box.lower)
    if not weights:  # an affine network: the residuals are affine in x
        R, r = Gy @ WL + Gx, Gy @ bL - h
    elif np.any(Gx):
        for i, (w, b) in enumerate(zip(weights, biases, strict=True)):
            rows, cols = w.shape
            if i == 0:
                weights[i] = np.vstack([w, np.eye(n)])
                biases[i] = np.concatenate([b, -xlo])
            else:
                weights[i] = np.block([[w, np.zeros((rows, n))], [np.zeros((n, cols)), np.eye(n)]])
                biases[i] = np.concatenate([b, np.zeros(n)])
        R, r = np.hstack([Gy @ WL, Gx]), Gy @ bL + Gx @ xlo - h
    else:
        R, r = Gy @ WL, Gy @ bL - h
    # a margin below CROWN's bound keeps the pass-through neurons active despite rounding
    low = np.asarray(lower, dtype=np.float64) - 1e-6 * (1.0 + np.abs(lower))
    while R.shape[0] > 1:
        m = R.shape[0]
        pairs = m // 2
        # pre-activations: p - q and q - L_q of each pair, then the odd one out
        T_rows, t, S_cols, new_low = [], [], [], []
        for j in range(pairs):
            p, q = 2 * j, 2 * j + 1
            d = np.zeros(m)
            d[p], d[q] = 1.0, -1.0
            T_rows += [d, np.eye(m)[q]]
            t += [0.0, -low[q]]
            S_cols.append(low[q])
            new_low.append(max(low[p], low[q]))
        if m % 2:
            T_rows.append(np.eye(m)[m - 1])
            t.append(-low[m - 1])
            S_cols.append(low[m - 1])
            new_low.append(low[m - 1])
        T = np.array(T_rows)
        weights.append(T @ R)
        biases.append(T @ r + np.array(t))
        width = T.shape[0]
        S = np.zeros((len(S_cols), width))
        for j in range(pairs):
            S[j, 2 * j] = S[j, 2 * j + 1] = 1.0
        if m % 2:
            S[pairs, width - 1] = 1.0
        R, r, low = S, np.array(S_cols), np.array(new_low)
    return ReLUNetwork([*weights, R], [*biases, r])


def _found(net: ReLUNetwork, prop: VnnlibProperty, k: int, x: FloatArray) -> tuple[FloatArray, FloatArray] | None:
    """``(x, net.forward(x))`` when ``x`` (clipped to the box) is in case ``k`` up to ``1e-6`` relative."""
    box, h = prop.boxes[k], prop.h[k]
    x = np.clip(x, box.lower, box.upper)
    y = net.forward(x)
    if prop.violation(k, x, y)[0] <= 1e-6 * (1.0 + float(np.abs(h).max(initial=0.0))):
        return x, y
    return None


def _bab_case(
    net: ReLUNetwork, prop: VnnlibProperty, k: int, remaining: float | None, bounds: tuple[FloatArray, FloatArray]
) -> tuple[str, tuple[FloatArray, FloatArray] | None]:
    """min over the box of the largest residual by :func:`~milpreach.analysis.bab.minimize`, stopped at 0.

    ``bounds`` are the residuals' CROWN bounds (:func:`_residual_bounds`).
    """
    n, G, h, box = prop.n_inputs, prop.G[k], prop.h[k], prop.boxes[k]
    if G.shape[0] == 0:  # no constraint: the whole box is unsafe
        return "found", _found(net, prop, k, np.array(box.center))
    low, high = bounds
    # a residual below another's lower bound is never the largest; one <= 0 everywhere
    # never decides the sign of the largest (while another one is kept)
    keep = (high >= low.max()) & (high > 0)
    if not keep.any():
        keep = high == high.max()
    rows = np.flatnonzero(keep)
    aug = _residual_network(net, G[rows, :n], G[rows, n:], h[rows], box, low[rows])
    res = minimize(aug, box, [1.0], time_limit=remaining, stop_at=0.0)
    if res.lower_bound > 0:
        return "refuted", None
    cex = _found(net, prop, k, np.array(res.x))
    if cex is not None:
        return "found", cex
    return ("timeout" if res.status is SolveStatus.TIME_LIMIT else "open"), None


def _milp_case(
    net: ReLUNetwork, prop: VnnlibProperty, k: int, remaining: float | None, bounds: tuple[FloatArray, FloatArray]
) -> tuple[str, tuple[FloatArray, FloatArray] | None]:
    """min t s.t. G [x; y] - t <= h over the exact encoding: t > 0 proven refutes the case."""
    G, h = prop.G[k], prop.h[k]
    enc = encode_network(net, prop.boxes[k])
    model = enc.model
    cols = np.concatenate([enc.input_columns(), enc.output_columns()])
    m, nc = G.shape[0], model.n_cols
    dense = np.zeros((m, nc + 1))
    np.add.at(dense, (slice(None), cols), G)
    dense[:, nc] = -1.0
    rows = sp.csr_array(dense)
    A = sp.vstack([sp.hstack([model.A, sp.csr_array((model.n_rows, 1))]), rows], format="csr")
    c = np.zeros(nc + 1)
    c[nc] = 1.0
    ext = MILPModel(
        c,
        A,
        np.concatenate([model.row_lower, np.full(m, -np.inf)]),
        np.concatenate([model.row_upper, h]),
        np.append(model.col_lower, -np.inf),
        np.append(model.col_upper, np.inf),
        np.append(model.integrality, 0),
    )
    res = HighsSolver(ext).solve(time_limit=remaining)
    if res.dual_bound > 0:
        return "refuted", None
    if res.x is not None and res.objective is not None and res.objective <= 0:
        cex = _found(net, prop, k, enc.inputs(res.x[:nc]))
        if cex is not None:
            return "found", cex
    return ("timeout" if res.status is SolveStatus.TIME_LIMIT else "open"), None


def verify_property(
    net: ReLUNetwork,
    spec: str | PathLike[str] | VnnlibProperty,
    timeout: float | None = None,
    *,
    seed: int = 0,
    method: str = "bab",
) -> PropertyResult:
    r"""Decide a VNN-LIB property for ``net``: does any input of its boxes reach the unsafe outputs?

    In order: corner and random sampling and a short projected-gradient attack (a
    counterexample ends it); CROWN on every case (each of the case's constraints lower
    bounded over its box with the constraint folded into the last layer: a positive
    bound refutes the case); then, for each case CROWN left open, an exact search for the
    minimum over the box of the largest constraint residual
    :math:`r(x) = \max_i (G_x)_i x + (G_y)_i f(x) - h_i`: a certified :math:`\min r > 0`
    refutes the case, a point with :math:`r \le 0` is a counterexample.

    ``method="bab"`` (the default) runs :func:`~milpreach.analysis.bab.minimize` with
    ``stop_at=0`` on a network whose one output is :math:`r` (the residuals folded into
    the last layer, the inputs carried in identity channels, a max-tree of ReLU layers
    for several constraints; residuals CROWN shows never to be the largest, or never
    positive, are left out). ``method="milp"`` solves the big-M MILP
    (:func:`~milpreach.encoders.network.encode_network`) with HiGHS minimizing :math:`r`.

    Parameters
    ----------
    net : ReLUNetwork
    spec : str, path-like or VnnlibProperty
        A ``.vnnlib`` path, its text, or a parsed property (:func:`parse_vnnlib`).
    timeout : float, optional
        Seconds for the whole decision (the exact engine gets what is left); ``"unknown"``
        when it runs out.
    seed : int
        Seed of the sampling.
    method : {"bab", "milp"}
        The exact engine for the cases CROWN leaves open.

    Returns
    -------
    PropertyResult
        ``method`` names what decided it. A counterexample is re-simulated with
        ``net.forward`` and satisfies every asserted constraint of its case (up to ``1e-6``
        relative when found by the exact engine).

    Raises
    ------
    ShapeError
        When the property's ``X``/``Y`` counts differ from the network's inputs/outputs.
    ValidationError
        For a ``timeout`` that is not a number > 0, or an unknown ``method``.
    """
    t0 = time.perf_counter()
    if not isinstance(net, ReLUNetwork):
        raise TypeError(f"`net` must be a ReLUNetwork; got {type(net).__name__}.")
    if timeout is not None and not (isinstance(timeout, (int, float)) and timeout > 0):
        raise ValidationError(f"`timeout` must be a number > 0 or None; got {timeout!r}.")
    if method not in METHODS:
        raise ValidationError(f"`method` must be one of {', '.join(METHODS)}; got {method!r}.")
    prop = spec if isinstance(spec, VnnlibProperty) else parse_vnnlib(spec)
    if (prop.n_inputs, prop.n_outputs) != (net.n_in, net.n_out):
        raise ShapeError(
            f"VNN-LIB {prop.source} declares {prop.n_inputs} inputs and {prop.n_outputs} outputs; the network has "
            f"{net.n_in} and {net.n_out}."
        )
    deadline = np.inf if timeout is None else t0 + float(timeout)
    n_cases = len(prop.boxes)

    def done(verdict: str, how: str, cex: Any = None, timed_out: bool = False) -> PropertyResult:
        return PropertyResult(verdict, cex, time.perf_counter() - t0, how, n_cases, timed_out)

    found = _search(net, prop, np.random.default_rng(seed), deadline)
    if found is not None:
        return done("violated", found[1], found[0])
    # CROWN refutes a case when it shows one of its constraints violated on the whole box
    bounds = {k: _residual_bounds(net, prop, k) for k in range(n_cases)}
    open_cases = [k for k in range(n_cases) if not np.any(bounds[k][0] > 0)]
    if not open_cases:
        return done("holds", "crown")
    exact = _bab_case if method == "bab" else _milp_case
    unresolved = False
    for k in open_cases:
        remaining = None if timeout is None else deadline - time.perf_counter()
        if remaining is not None and remaining <= 0:
            return done("unknown", "timeout", timed_out=True)
        outcome, cex = exact(net, prop, k, remaining, bounds[k])
        if outcome == "found":
            return done("violated", method, cex)
        if outcome == "timeout":  # the engine stopped at its last step that fit: no time for the rest
            return done("unknown", "timeout", timed_out=True)
        unresolved |= outcome == "open"
    if unresolved:
        return done("unknown", "limit")
    return done("holds", method)
