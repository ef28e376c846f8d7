"""check_soundness: sampled trajectories against every reach method's boxes and bounds."""

from __future__ import annotations

import re
from dataclasses import FrozenInstanceError, replace

import numpy as np
import pytest
from conftest import random_reach_case

from milpreach.analysis.verify import SoundnessReport, check_soundness
from milpreach.bounds.linear import LinearBounds
from milpreach.bounds.reach import REACH_METHODS, ReachResult, reach_boxes
from milpreach.core.errors import ShapeError, ValidationError
from milpreach.core.sets import Box


@pytest.fixture(scope="module")
def case():
    return random_reach_case(21, nx=2, nu=1, hidden=[8, 8], horizon=4)


@pytest.fixture(scope="module")
def report(case) -> SoundnessReport:
    return check_soundness(case.dyn, case.x0, case.us, case.eps, samples=20_000, seed=3)


def test_relaxed_methods_are_sound(report, case):
    assert report.ok and report.failures() == ()
    assert report.methods == ("ibp", "per-step", "recursion", "unrolled")
    assert len(report.rows) == 4 * 4
    assert [(r.method, r.step) for r in report.rows[:5]] == [("ibp", k) for k in (1, 2, 3, 4)] + [("per-step", 1)]
    # 2 state + 4 control coordinates: all 2**6 corners are enumerated
    assert report.n_random == 20_000 and report.n_vertices == 64 and report.n_samples == 20_064
    for r in report.rows:
        assert r.box_ok and r.linear_ok and r.n_outside == 0 and r.max_violation <= r.tol
        assert r.volume_ratio >= 1.0 - 1e-9  # a sound box holds the samples' hull
        assert r.sound and r.seconds >= 0.0
    assert report.hull[0].dim == 2 and len(report.hull) == 4
    assert isinstance(report.results["unrolled"], ReachResult)


def test_volume_ratios_follow_the_inclusions(report):
    for k in range(1, 5):
        ratio = {m: report.row(m, k).volume_ratio for m in report.methods}
        assert ratio["unrolled"] <= ratio["recursion"] * (1 + 1e-9)
        assert ratio["unrolled"] <= ratio["per-step"] * (1 + 1e-9)


def test_rows_are_frozen(report):
    with pytest.raises(FrozenInstanceError):
        report.rows[0].ok = False  # type: ignore[misc]


def test_table_is_readable(report):
    text = report.table()
    lines = text.splitlines()
    assert lines[0] == "Soundness: 20000 random + 64 vertex trajectories, seed 3, horizon 4: all sound."
    assert lines[2].startswith("| method | step | ok | max violation |")
    assert len(lines) == 4 + len(report.rows)
    assert lines[4].startswith("| ibp | 1 | yes | 0.00e+00 |")
    assert str(report) == text


def test_row_lookup(report):
    assert report.row("recursion", 2).step == 2
    msg = "no row for method 'exact' at step 1; methods ['ibp', 'per-step', 'recursion', 'unrolled'], steps 1..4."
    with pytest.raises(KeyError, match=re.escape(msg)):
        report.row("exact", 1)


def test_same_seed_same_report(case):
    def run(seed):
        return check_soundness(case.dyn, case.x0, case.us, case.eps, 500, seed, ["recursion"], vertices=False)

    a, b, c = run(7), run(7), run(8)
    strip = [replace(r, seconds=0.0) for r in a.rows]
    assert strip == [replace(r, seconds=0.0) for r in b.rows]
    np.testing.assert_array_equal(a.hull[-1].lower, b.hull[-1].lower)
    assert not np.array_equal(a.hull[-1].lower, c.hull[-1].lower)


def test_many_random_nndms_are_sound():
    total = 0
    for seed in range(12):
        c = random_reach_case(300 + seed)
        options = {"unrolled": {"mode": "oneshot"}}
        rep = check_soundness(c.dyn, c.x0, c.us, c.eps, samples=8_000, seed=seed, options=options)
        assert rep.ok, rep.table()
        total += rep.n_samples * rep.horizon
    assert total >= 100_000


def test_random_corners_when_there_are_too_many(case):
    us = np.zeros((12, 1))  # 2 + 12 free coordinates: 16384 corners > 1000 samples
    rep = check_soundness(case.dyn, case.x0, us, 0.1, samples=1000, methods=("ibp",))
    assert rep.n_vertices == 1000 and rep.ok
    rep = check_soundness(case.dyn, case.x0, us, 0.1, samples=1000, methods=("ibp",), vertices=False)
    assert rep.n_vertices == 0


def test_degenerate_coordinates_do_not_duplicate_corners(case):
    # x0 a point and eps = 0 in the only control: a single corner, and a zero-volume hull
    rep = check_soundness(case.dyn, [0.1, -0.2], [[0.3]], 0.0, samples=10, methods=("recursion", "unrolled"))
    assert rep.n_vertices == 1 and rep.ok
    assert rep.rows[0].hull_volume == 0.0 and np.isnan(rep.rows[0].volume_ratio)


# ---------------------------------------------------------------------- it can fail
def _shrunk(dyn, x0, controls):
    """A deliberately unsound method: the recursion's boxes shrunk to 80% around their centers."""
    res = reach_boxes(dyn, x0, controls, method="recursion")
    boxes = tuple(Box.linf(b.center, 0.8 * b.radius) for b in res.boxes)
    return ReachResult("shrunk", boxes, res.bounds)


def _shifted_bounds(dyn, x0, controls):
    """Correct boxes but linear upper bounds moved down by 1: unsound linear bounds only."""
    res = reach_boxes(dyn, x0, controls, method="recursion")
    bad = tuple(LinearBounds(b.lower_A, b.lower_b, b.upper_A, b.upper_b - 1.0, b.domain) for b in res.bounds)
    return ReachResult("shifted", res.boxes, bad)


def test_detects_unsound_boxes(monkeypatch, case):
    monkeypatch.setitem(REACH_METHODS, "shrunk", _shrunk)
    rep = check_soundness(case.dyn, case.x0, case.us, case.eps, samples=2000, methods=("recursion", "shrunk"))
    assert not rep.ok
    bad = rep.failures()
    assert bad and {r.method for r in bad} == {"shrunk"}
    for r in bad:
        assert not r.box_ok and r.n_outside > 0 and r.max_violation > r.tol
    assert "**NO**" in rep.table() and "FAILED row(s)" in rep.table().splitlines()[0]


def test_detects_unsound_linear_bounds(monkeypatch, case):
    monkeypatch.setitem(REACH_METHODS, "shifted", _shifted_bounds)
    rep = check_soundness(case.dyn, case.x0, case.us, case.eps, samples=2000, methods=("shifted",))
    assert not rep.ok
    for r in rep.rows:
        assert r.box_ok and r.linear_ok is False and r.linear_violation > r.tol


# ---------------------------------------------------------------------- the exact method
def test_exact_is_registered_by_the_analysis_layer():
    """bounds/ never imports upwards: `exact` is registered by milpreach.analysis.exact."""
    import milpreach.analysis.exact as exact_module

    assert REACH_METHODS["exact"] is exact_module.reach_exact


def test_exact_when_available():
    pytest.importorskip("milpreach.analysis.exact")
    c = random_reach_case(22, nx=2, nu=1, hidden=[4], horizon=2)
    rep = check_soundness(c.dyn, c.x0, c.us, c.eps, samples=2000, methods=("recursion", "exact"), rtol=1e-6)
    assert rep.ok, rep.table()
    for k in (1, 2):
        exact, rec = rep.row("exact", k), rep.row("recursion", k)
        assert exact.linear_ok is None and np.isnan(exact.linear_violation)
        assert exact.volume <= rec.volume * (1 + 1e-6)


# ---------------------------------------------------------------------- bad input
def test_bad_inputs(case):
    dyn, x0, us = case.dyn, case.x0, case.us
    cases = [
        (ValidationError, dict(samples=0), "`samples` must be an integer >= 1; got 0."),
        (ValidationError, dict(seed=-1), "`seed` must be an integer >= 0; got -1."),
        (ValidationError, dict(methods=()), "`methods` must name at least one reach method of"),
        (ValidationError, dict(methods=("crown",)), "`methods` must be reach methods of"),
        (
            ValidationError,
            dict(methods=("ibp",), options={"unrolled": {}}),
            "`options` has an entry for 'unrolled', which is not in `methods` ['ibp'].",
        ),
        (TypeError, dict(options={"ibp": 3}, methods=("ibp",)), "`options['ibp']` must be a mapping of keyword"),
        (TypeError, dict(options=[1]), "`options` must map a method name to its options; got list."),
        (TypeError, dict(vertices="yes"), "`vertices` must be True or False; got 'yes'."),
        (ValidationError, dict(rtol=-1.0), "`rtol` must be a finite number >= 0; got -1.0."),
        (ValidationError, dict(eps=-0.5), "`eps` must be a finite number >= 0; got -0.5."),
        (ValidationError, dict(us=np.zeros((0, 1))), "`us` is empty; expected at least one step of controls."),
        (ShapeError, dict(x0=[0.0, 0.0, 0.0]), "`x0` has dimension 3; expected 2 (the NNDM's state_dim)."),
        (
            ShapeError,
            dict(x0=Box(np.zeros((2, 2)), np.ones((2, 2)))),
            "`x0` must be a single Box; got a batch of 2 boxes.",
        ),
        (TypeError, dict(options={"ibp": {"mode": "x"}}, methods=("ibp",)), "reach(method='ibp') takes no options"),
    ]
    for error, change, msg in cases:
        kw = dict(x0=x0, us=us, eps=0.1, samples=10) | change
        args = (kw.pop("x0"), kw.pop("us"), kw.pop("eps"))
        with pytest.raises(error, match=re.escape(msg)):
            check_soundness(dyn, *args, **kw)
    with pytest.raises(TypeError, match=re.escape("`dyn` must be an NNDM; got ReLUNetwork.")):
        check_soundness(dyn.net, x0, us, 0.1)


def test_repeated_methods_run_once(case):
    rep = check_soundness(case.dyn, case.x0, case.us, case.eps, samples=10, methods=["ibp", "ibp", "recursion"])
    assert rep.methods == ("ibp", "recursion") and len(rep.rows) == 2 * 4
    assert check_soundness(case.dyn, case.x0, case.us, case.eps, samples=10, methods="ibp").methods == ("ibp",)
