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
    res = verify_property(net, text, timeout=0.3)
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
