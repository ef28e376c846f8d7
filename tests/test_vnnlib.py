"""Tests of VNN-LIB parsing and verify_property: verdicts against brute force, counterexamples re-simulated."""

from __future__ import annotations

import itertools
import re
from pathlib import Path

import numpy as np
import pytest

from milpreach.analysis.vnnlib import PropertyResult, parse_vnnlib, verify_property
from milpreach.core.errors import ShapeError, UnsupportedSpecError, ValidationError
from milpreach.core.network import ReLUNetwork
from milpreach.core.sets import Box


def random_net(seed: int, widths: tuple[int, ...]) -> ReLUNetwork:
    rng = np.random.default_rng(seed)
    return ReLUNetwork(
        [rng.normal(size=(o, i)) for i, o in itertools.pairwise(widths)],
        [rng.normal(size=o) * 0.3 for o in widths[1:]],
    )


def declare(n_x: int, n_y: int) -> str:
    return "".join(f"(declare-const X_{i} Real)\n" for i in range(n_x)) + "".join(
        f"(declare-const Y_{j} Real)\n" for j in range(n_y)
    )


def box_asserts(lo: list[float], hi: list[float]) -> str:
    return "".join(f"(assert (>= X_{i} {a}))\n(assert (<= X_{i} {b}))\n" for i, (a, b) in enumerate(zip(lo, hi)))


# ====================================================================== parsing
def test_parse_boxes_disjunctions_and_linear_terms() -> None:
    text = (
        "; a comment\n"
        + declare(2, 3)
        + box_asserts([-1.0, 0.0], [1.0, 0.5])
        + "(assert (or (and (<= Y_0 Y_1) (>= (+ Y_2 (* 2 X_0)) 0.5)) (and (<= (- Y_0 Y_2) -1))))\n"
    )
    prop = parse_vnnlib(text)
    assert (prop.n_inputs, prop.n_outputs, len(prop.boxes)) == (2, 3, 2)
    np.testing.assert_array_equal(prop.boxes[0].lower, [-1.0, 0.0])
    # case 0: Y_0 - Y_1 <= 0 and -(Y_2 + 2 X_0) <= -0.5
    np.testing.assert_array_equal(prop.G[0], [[0, 0, 1, -1, 0], [-2, 0, 0, 0, -1]])
    np.testing.assert_array_equal(prop.h[0], [0.0, -0.5])
    np.testing.assert_array_equal(prop.G[1], [[0, 0, 1, 0, -1]])
    np.testing.assert_array_equal(prop.h[1], [-1.0])


def test_multiple_input_boxes_in_one_file(tmp_path: Path) -> None:
    text = declare(1, 1) + (
        "(assert (or (and (>= X_0 0) (<= X_0 1) (>= Y_0 5)) (and (>= X_0 2) (<= X_0 3) (>= Y_0 7))))\n"
    )
    path = tmp_path / "p.vnnlib"
    path.write_text(text)
    prop = parse_vnnlib(path)
    assert [(b.lower[0], b.upper[0]) for b in prop.boxes] == [(0.0, 1.0), (2.0, 3.0)]


@pytest.mark.parametrize(
    ("body", "error", "msg"),
    [
        ("(assert (<= X_0 1)", ValidationError, "VNN-LIB <text>, line 3: this '(' is never closed."),
        (
            "(assert (<= (* X_0 Y_0) 1))",
            UnsupportedSpecError,
            "VNN-LIB <text>, line 3: a product of variables is not linear.",
        ),
        (
            "(assert (<= (exp X_0) 1))",
            UnsupportedSpecError,
            "VNN-LIB <text>, line 3: the term operator 'exp' is not supported",
        ),
        (
            "(assert (not (<= X_0 1)))",
            UnsupportedSpecError,
            "VNN-LIB <text>, line 3: the operator 'not' is not supported",
        ),
        (
            "(assert (<= Z_0 1))",
            ValidationError,
            "VNN-LIB <text>, line 3: 'Z_0' is neither a declared variable nor a number.",
        ),
        ("(check-sat)", UnsupportedSpecError, "VNN-LIB <text>, line 3: 'check-sat' is not supported"),
        (
            "(assert (<= Y_0 1))",
            UnsupportedSpecError,
            "VNN-LIB <text>: X_0 has no finite lower and upper bound in case 0",
        ),
    ],
)
def test_bad_text_names_the_line(body: str, error: type, msg: str) -> None:
    with pytest.raises(error, match=re.escape(msg)):
        parse_vnnlib(declare(1, 1) + body + "\n")


def test_file_errors_name_the_file(tmp_path: Path) -> None:
    path = tmp_path / "bad.vnnlib"
    path.write_text("(declare-const X_0 Real)\n(declare-const X_2 Real)\n(declare-const Y_0 Real)\n")
    with pytest.raises(ValidationError, match=re.escape(f"VNN-LIB {str(path)!r} declares X_0..X_2 but not X_1.")):
        parse_vnnlib(path)
    with pytest.raises(FileNotFoundError, match=re.escape("does not exist.")):
        parse_vnnlib(tmp_path / "missing.vnnlib")


# ====================================================================== verdicts
def brute_force_violated(net: ReLUNetwork, prop, n: int = 40_000) -> bool:
    rng = np.random.default_rng(9)
    for k, box in enumerate(prop.boxes):
        X = box.sample(n, rng)
        if prop.violation(k, X, net.forward(X)).min() <= 0:
            return True
    return False


def check_counterexample(net: ReLUNetwork, prop, res: PropertyResult) -> None:
    assert res.counterexample is not None
    x, y = res.counterexample
    np.testing.assert_array_equal(y, net.forward(x))
    ok = [box.contains(x, tol=1e-12) and prop.violation(k, x, y)[0] <= 1e-6 for k, box in enumerate(prop.boxes)]
    assert any(ok)


def test_holds_by_crown() -> None:
    net = random_net(0, (2, 8, 2))
    text = declare(2, 2) + box_asserts([-0.01, -0.01], [0.01, 0.01])
    y = net.forward([0.0, 0.0])
    # unsafe: Y_0 >= y_0 + 1 (far away on a tiny box)
    prop_text = text + f"(assert (>= Y_0 {y[0] + 1.0}))\n"
    res = verify_property(net, prop_text)
    assert (res.verdict, res.method, res.vnncomp) == ("holds", "crown", "unsat")
    assert res.counterexample is None and res.time >= 0


def test_violated_by_sampling_is_resimulated() -> None:
    net = random_net(1, (2, 8, 2))
    median = float(np.median(net.forward(np.random.default_rng(0).uniform(-1, 1, (1000, 2)))[:, 0]))
    text = declare(2, 2) + box_asserts([-1.0, -1.0], [1.0, 1.0]) + f"(assert (<= Y_0 {median!r}))\n"
    prop = parse_vnnlib(text)
    res = verify_property(net, prop)
    assert (res.verdict, res.method, res.vnncomp) == ("violated", "sampling", "sat")
    check_counterexample(net, prop, res)


@pytest.mark.parametrize("seed", range(6))
def test_verdicts_agree_with_brute_force(seed: int) -> None:
    """Thresholds just above and below the sampled maximum: CROWN is too loose, the MILP decides."""
    net = random_net(seed, (3, 10, 8, 2))
    lo, hi = [-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]
    X = np.random.default_rng(seed).uniform(-1, 1, size=(40_000, 3))
    top = float((net.forward(X) @ [1.0, -1.0]).max())
    from milpreach.encoders import encode_network
    from milpreach.solvers.highs import solve_milp

    enc = encode_network(net, Box(lo, hi))
    exact = solve_milp(enc.model, objective=enc.output_objective([1.0, -1.0]), sense="max").objective
    for threshold, expected in ((exact + 1e-3, "holds"), (exact - 1e-3, "violated")):
        text = declare(3, 2) + box_asserts(lo, hi) + f"(assert (>= (- Y_0 Y_1) {threshold!r}))\n"
        prop = parse_vnnlib(text)
        res = verify_property(net, prop)
        assert res.verdict == expected, (threshold, top, exact, res)
        if expected == "violated":
            check_counterexample(net, prop, res)


def test_disjunction_holds_only_when_every_case_is_refuted() -> None:
    net = random_net(2, (2, 6, 2))
    y = net.forward(np.zeros(2))
    box = box_asserts([-0.01, -0.01], [0.01, 0.01])
    far = f"(and (>= Y_0 {y[0] + 1}))"
    near = f"(and (<= Y_0 {y[0] + 0.5}))"
    assert verify_property(net, declare(2, 2) + box + f"(assert (or {far} {far}))\n").verdict == "holds"
    res = verify_property(net, declare(2, 2) + box + f"(assert (or {far} {near}))\n")
    assert res.verdict == "violated"


def test_result_file_in_the_competition_convention() -> None:
    net = random_net(3, (1, 4, 1))
    res = verify_property(net, declare(1, 1) + "(assert (>= X_0 0))(assert (<= X_0 1))(assert (<= Y_0 1e9))\n")
    text = res.result_text()
    assert text.startswith("sat\n((X_0 ")
    assert "\n (Y_0 " in text and text.endswith("))\n")
    held = PropertyResult("holds", None, 0.1, "crown", 1)
    assert held.result_text() == "unsat\n"
    assert PropertyResult("unknown", None, 1.0, "timeout", 1, timed_out=True).result_text() == "timeout\n"


def test_timeout_gives_unknown(monkeypatch: pytest.MonkeyPatch) -> None:
    import milpreach.analysis.vnnlib as vnnlib

    monkeypatch.setattr(vnnlib, "_search", lambda *args: None)  # no attack: the MILP has to decide
    net = random_net(4, (5, 40, 40, 40, 2))
    X = np.random.default_rng(0).uniform(-1, 1, (50_000, 5))
    top = float((net.forward(X) @ [1.0, -1.0]).max())
    text = declare(5, 2) + box_asserts([-1.0] * 5, [1.0] * 5) + f"(assert (>= (- Y_0 Y_1) {top!r}))\n"
    res = verify_property(net, text, timeout=0.3, method="milp")
    assert (res.verdict, res.method, res.timed_out, res.vnncomp) == ("unknown", "timeout", True, "timeout")
    assert res.counterexample is None


def test_dimension_mismatch_and_bad_arguments() -> None:
    net = random_net(5, (2, 4, 1))
    text = declare(3, 1) + box_asserts([0, 0, 0], [1, 1, 1]) + "(assert (<= Y_0 0))\n"
    msg = "VNN-LIB <text> declares 3 inputs and 1 outputs; the network has 2 and 1."
    with pytest.raises(ShapeError, match=re.escape(msg)):
        verify_property(net, text)
    with pytest.raises(ValidationError, match=re.escape("`timeout` must be a number > 0 or None; got -1.")):
        verify_property(net, text, timeout=-1)
    with pytest.raises(TypeError, match=re.escape("`net` must be a ReLUNetwork; got str.")):
        verify_property("net", text)  # type: ignore[arg-type]
    with pytest.raises(ValidationError, match=re.escape("`method` must be one of bab, milp; got 'mip'.")):
        verify_property(net, text, method="mip")


# ====================================================================== the exact engines: bab and the MILP
def acas_net(seed: int, hidden: int, layers: int, scale: float = 1.0) -> ReLUNetwork:
    """5 inputs, ``layers`` hidden layers of ``hidden``, 5 outputs (ACAS Xu's shape); weights scale/sqrt(fan_in)."""
    rng = np.random.default_rng(seed)
    widths = [5, *[hidden] * layers, 5]
    return ReLUNetwork(
        [rng.normal(size=(o, i)) * scale / np.sqrt(i) for i, o in itertools.pairwise(widths)],
        [rng.normal(size=o) * 0.5 for o in widths[1:]],
    )


def residual_rows(kind: str, t: float) -> tuple[np.ndarray, np.ndarray]:
    """``G [x; y] <= h`` (5 inputs, 5 outputs) of each kind of unsafe region, shifted by ``t``."""
    G = np.zeros((4, 10))
    if kind == "bound":  # Y_0 >= t
        G = np.zeros((1, 10))
        G[0, 5] = -1.0
        return G, np.array([-t])
    if kind == "bound_x":  # Y_0 + 0.5 X_0 - 0.3 X_3 >= t: input terms mixed into the output term
        G = np.zeros((1, 10))
        G[0, [0, 3, 5]] = [-0.5, 0.3, -1.0]
        return G, np.array([-t])
    for j in range(4):
        if kind == "minimal":  # Y_0 <= Y_j + t: Y_0 is (nearly) the smallest output
            G[j, 5], G[j, 6 + j] = 1.0, -1.0
        else:  # "maximal", Y_j <= Y_0 + t
            G[j, 5], G[j, 6 + j] = -1.0, 1.0
    return G, np.full(4, t)


def vnnlib_text(cases: list[tuple[Box, np.ndarray, np.ndarray]]) -> str:
    """A .vnnlib file asserting the disjunction of ``x in box and G [x; y] <= h`` over the cases."""
    names = [f"X_{i}" for i in range(5)] + [f"Y_{j}" for j in range(5)]
    body = []
    for box, G, h in cases:
        pairs = zip(box.lower, box.upper)
        atoms = [f"(>= X_{i} {float(a)!r}) (<= X_{i} {float(b)!r})" for i, (a, b) in enumerate(pairs)]
        for row, rhs in zip(G, h):
            terms = " ".join(f"(* {float(c)!r} {names[v]})" for v, c in enumerate(row) if c != 0)
            atoms.append(f"(<= (+ {terms}) {float(rhs)!r})")
        body.append("(and " + " ".join(atoms) + ")")
    return declare(5, 5) + "(assert (or " + " ".join(body) + "))\n"


def exact_min_residual(net: ReLUNetwork, box: Box, G: np.ndarray, h: np.ndarray) -> float:
    """The exact ``min_x max_i (G [x; f(x)] - h)_i`` over the box (bab on the residual network, gap 1e-9)."""
    from milpreach.analysis.bab import minimize
    from milpreach.analysis.vnnlib import _residual_network

    low = np.full(h.shape, -1e3)  # any lower bound keeps the network exact
    aug = _residual_network(net, G[:, :5], G[:, 5:], h, box, low)
    res = minimize(aug, box, [1.0], gap_abs=1e-9, gap_rel=1e-9)
    assert res.status.value == "optimal"
    return res.value


@pytest.mark.parametrize("m", [1, 2, 3, 4, 5])
@pytest.mark.parametrize("inputs", [False, True])
@pytest.mark.parametrize("layers", [0, 1, 3])
def test_the_residual_network_is_the_largest_residual(m: int, inputs: bool, layers: int) -> None:
    from milpreach.analysis.vnnlib import VnnlibProperty, _residual_bounds, _residual_network

    rng = np.random.default_rng(10 * m + layers)
    widths = (3, *[7] * layers, 4)
    net = random_net(m + layers, widths)
    box = Box(rng.uniform(-1.0, 0.0, 3), rng.uniform(0.1, 1.0, 3))
    G = rng.normal(size=(m, 7))
    if not inputs:
        G[:, :3] = 0.0
    h = rng.normal(size=m)
    prop = VnnlibProperty(3, 4, (box,), (G,), (h,), "<test>")
    low, _ = _residual_bounds(net, prop, 0)
    aug = _residual_network(net, G[:, :3], G[:, 3:], h, box, low)
    assert aug.n_out == 1 and aug.n_layers == net.n_layers + int(np.ceil(np.log2(m)))
    X = np.vstack([box.sample(3000, rng), box.lower, box.upper])
    want = (np.hstack([X, net.forward(X)]) @ G.T - h).max(axis=1)
    np.testing.assert_allclose(aug.forward(X)[:, 0], want, rtol=0, atol=1e-10)


ACAS_BOX = Box.linf(np.zeros(5), 0.15)
#: the disjunction's second case: X_0 in [0, 0.15], the others as ACAS_BOX
SUB_BOX = Box([0.0, -0.15, -0.15, -0.15, -0.15], [0.15] * 5)
KINDS = ("bound", "bound_x", "minimal", "maximal", "or")


def kind_cases(kind: str, t: float, far: float) -> list[tuple[Box, np.ndarray, np.ndarray]]:
    """The cases of a property; ``"or"``: ``Y_0 >= far`` on the box, or ``"maximal"`` shifted by ``t`` on SUB_BOX."""
    if kind == "or":
        return [(ACAS_BOX, *residual_rows("bound", far)), (SUB_BOX, *residual_rows("maximal", t))]
    return [(ACAS_BOX, *residual_rows(kind, t))]


@pytest.fixture(scope="module")
def acas() -> tuple[ReLUNetwork, dict[str, float], float]:
    """The 5-50x6-5 network (108 unstable neurons on ACAS_BOX) and each kind's critical shift."""
    from milpreach.bounds.crown import crown_preactivations

    net = acas_net(0, 50, 6)
    pre, _, _ = crown_preactivations(net, ACAS_BOX.lower[None], ACAS_BOX.upper[None], output=False)
    assert 90 <= sum(int(((lo < 0) & (hi > 0)).sum()) for lo, hi in pre) <= 130
    critical = {}
    for kind in KINDS:
        if kind == "or":
            continue
        G, h = residual_rows(kind, 0.0)
        critical[kind] = critical_shift(net, ACAS_BOX, kind, G, h)
    G, h = residual_rows("maximal", 0.0)
    critical["or"] = critical_shift(net, SUB_BOX, "maximal", G, h)
    far = critical["bound"] + 1e-3  # Y_0 >= max Y_0 + 1e-3 on the whole box: never
    return net, critical, far


def critical_shift(net: ReLUNetwork, box: Box, kind: str, G: np.ndarray, h: np.ndarray) -> float:
    """The shift ``t`` at which the unsafe region of ``kind`` becomes empty.

    ``bound`` kinds (``-Y_0 ... <= -t``): unsafe iff ``t <= max``, so holds for ``t`` above it;
    ``minimal``/``maximal`` (``... <= t``): unsafe iff ``t >= min max``, so holds below it.
    Returned as the value ``v`` with: holds at ``v + delta`` for bounds, ``v - delta`` otherwise.
    """
    v = exact_min_residual(net, box, G, h)
    return -v if kind.startswith("bound") else v


def shift_for(kind: str, critical: float, side: str, delta: float = 1e-3) -> float:
    """A shift ``delta`` inside (``"violated"``) or outside (``"holds"``) the critical value."""
    bound_kind = kind.startswith("bound")
    up = (side == "holds") == bound_kind
    return critical + delta if up else critical - delta


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("side", ["holds", "violated"])
def test_acas_shaped_properties_are_decided_by_bab(
    acas: tuple[ReLUNetwork, dict[str, float], float], kind: str, side: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Shifts 1e-3 on either side of the exact optimum: sampling off, CROWN too loose, bab decides."""
    import milpreach.analysis.vnnlib as vnnlib

    net, critical, far = acas
    t = shift_for(kind, critical[kind], side)
    prop = parse_vnnlib(vnnlib_text(kind_cases(kind, t, far)))
    monkeypatch.setattr(vnnlib, "_search", lambda *args: None)
    res = verify_property(net, prop, timeout=60)
    assert (res.verdict, res.method) == (side, "bab"), (kind, t, critical[kind], res)
    if side == "violated":
        check_counterexample(net, prop, res)


@pytest.mark.slow
@pytest.mark.parametrize("kind", KINDS)
def test_acas_shaped_properties_with_sampling_first(
    acas: tuple[ReLUNetwork, dict[str, float], float], kind: str
) -> None:
    net, critical, far = acas
    for side in ("holds", "violated"):
        t = shift_for(kind, critical[kind], side)
        prop = parse_vnnlib(vnnlib_text(kind_cases(kind, t, far)))
        res = verify_property(net, prop, timeout=60)
        assert res.verdict == side, (kind, side, res)
        if side == "violated":
            check_counterexample(net, prop, res)


@pytest.mark.parametrize("kind", KINDS)
def test_bab_and_the_milp_agree_on_a_smaller_network(kind: str, monkeypatch: pytest.MonkeyPatch) -> None:
    import milpreach.analysis.vnnlib as vnnlib

    monkeypatch.setattr(vnnlib, "_search", lambda *args: None)  # the exact engines decide
    net = acas_net(3, 12, 3, scale=1.2)
    G, h = residual_rows("maximal" if kind == "or" else kind, 0.0)
    critical = critical_shift(net, SUB_BOX if kind == "or" else ACAS_BOX, "maximal" if kind == "or" else kind, G, h)
    far = critical_shift(net, ACAS_BOX, "bound", *residual_rows("bound", 0.0)) + 1e-3
    for side in ("holds", "violated"):
        prop = parse_vnnlib(vnnlib_text(kind_cases(kind, shift_for(kind, critical, side), far)))
        verdicts = {}
        for method in ("bab", "milp"):
            res = verify_property(net, prop, timeout=60, method=method)
            verdicts[method] = res.verdict
            assert res.method in (method, "crown")
            if res.verdict == "violated":
                check_counterexample(net, prop, res)
        assert verdicts == {"bab": side, "milp": side}, (kind, side)


def test_a_bab_timeout_is_unknown_and_honored(monkeypatch: pytest.MonkeyPatch) -> None:
    """5-100x6-5 on [-0.3, 0.3]^5 (about 500 unstable neurons): bab cannot decide in 0.3 s.

    (A fast machine decided it within 2 s; 0.3 s leaves a margin of more than 10x.)
    """
    import milpreach.analysis.vnnlib as vnnlib

    monkeypatch.setattr(vnnlib, "_search", lambda *args: None)
    net = acas_net(1, 100, 6)
    box = Box.linf(np.zeros(5), 0.3)
    text = vnnlib_text([(box, *residual_rows("bound", 0.4))])  # max Y_0 is in [0.374, 0.469]
    timeout = 0.3
    res = verify_property(net, text, timeout=timeout)
    assert (res.verdict, res.method, res.timed_out, res.vnncomp) == ("unknown", "timeout", True, "timeout")
    assert res.counterexample is None
    # how close to the deadline it stops is measured in benchmarks/vnnlib.py, not asserted here
