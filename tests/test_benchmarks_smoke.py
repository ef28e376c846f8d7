"""Smoke test of the benchmark runner: a tiny section runs and its results have the right shape.

Times are never asserted (benchmarks are not tests); only the structure of what is written.
"""

from __future__ import annotations

import json
import re
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

# `benchmarks/` is a top-level directory of the repository, not part of the installed
# package: put the repository root on the path so a bare `pytest` finds it too (as
# `python -m pytest` does through the working directory).
_ROOT = str(Path(__file__).resolve().parents[1])
if _ROOT not in sys.path:
    sys.path.insert(0, _ROOT)

from benchmarks import SECTIONS, main_run, run_section  # noqa: E402
from benchmarks._config import Config  # noqa: E402
from benchmarks._report import Section, Table, Target, render_markdown, write_results  # noqa: E402
from benchmarks._timing import interleaved  # noqa: E402


@pytest.fixture(scope="module")
def tiny_bounds(tmp_path_factory: pytest.TempPathFactory) -> tuple[dict, str]:
    out = tmp_path_factory.mktemp("bench")
    cfg = Config.preset("tiny", out_dir=out)
    md = main_run(cfg, only=["bounds"], progress=None)
    payload = json.loads(md.with_suffix(".json").read_text())
    return payload, md.read_text()


def test_tiny_bounds_section_writes_consistent_tables(tiny_bounds: tuple[dict, str]) -> None:
    payload, md = tiny_bounds
    assert set(payload["meta"]) >= {"machine", "versions", "mode", "finished"}
    assert payload["meta"]["machine"]["cores"] >= 1
    (section,) = payload["sections"]
    assert section["name"] == "bounds"
    assert section["status"] == "ok", section["reason"]
    assert len(section["tables"]) == 3
    for table in section["tables"]:
        assert table["rows"], table["title"]
        for row in table["rows"]:
            assert list(row) == table["columns"]
    # the batched table's baseline (the loop of single calls) has ratio 1, and every bound gap counted is tiny
    batched = section["tables"][1]
    loop = [r for r in batched["rows"] if r["implementation"].startswith("loop")]
    assert loop[0]["throughput / loop"] == pytest.approx(1.0)
    for table in section["tables"][:2]:
        for row in table["rows"]:
            if row["bound gap vs ours"] is not None:
                assert row["bound gap vs ours"] <= 1e-9
                assert row["counted"] is True
    names = {t["name"] for t in section["targets"]}
    assert any("crown single call" in n for n in names)
    for t in section["targets"]:
        assert t["met"] in (True, False)
        assert t["off_by"] > 0
    assert "## Bounds: CROWN and the recursion" in md
    assert md.count("| implementation |") == 2


def test_only_merges_into_previous_results(tmp_path) -> None:
    a = Section("a", "Section A", tables=(Table("t", ("x",), ((1,),)),))
    b = Section("b", "Section B", status="skipped", reason="needs a thing")
    meta = {
        "machine": {"cpu": "c", "cores": 1, "cores_usable": 1, "platform": "p", "python": "3"},
        "versions": {},
        "finished": "now",
        "mode": "tiny",
        "seconds": 0.0,
    }
    write_results(tmp_path, meta, [a, b], merge=False)
    a2 = replace(a, tables=(Table("t", ("x",), ((2,),)),))
    write_results(tmp_path, meta, [a2], merge=True)
    payload = json.loads((tmp_path / "results.json").read_text())
    assert [s["name"] for s in payload["sections"]] == ["a", "b"]
    assert payload["sections"][0]["tables"][0]["rows"] == [{"x": 2}]
    assert "Skipped: needs a thing" in (tmp_path / "results.md").read_text()


def test_table_rejects_a_row_of_the_wrong_length() -> None:
    msg = "table 't': row 1 has 1 cells; expected 2 (columns ('a', 'b'))."
    with pytest.raises(ValueError, match=re.escape(msg)):
        Table("t", ("a", "b"), ((1, 2), (3,)))


def test_run_section_rejects_an_unknown_name() -> None:
    msg = f"`name` must be one of {sorted(SECTIONS)}; got 'nope'."
    with pytest.raises(ValueError, match=re.escape(msg)):
        run_section("nope", Config.preset("tiny"))


def test_preset_rejects_an_unknown_mode() -> None:
    with pytest.raises(ValueError, match=re.escape("`mode` must be one of 'full', 'quick', 'tiny'; got 'fast'.")):
        Config.preset("fast")


def test_target_orientation() -> None:
    slow = Target("t", 150.0, 100.0, "µs")
    assert slow.met is False and slow.off_by == pytest.approx(1.5)
    fast = Target("r", 25_000.0, 50_000.0, "boxes/s", kind="min")
    assert fast.met is False and fast.off_by == pytest.approx(2.0)
    assert Target("n", None, 1.0, "s").met is None
    md = render_markdown(
        {
            "machine": {"cpu": "c", "cores": 1, "cores_usable": 1, "platform": "p", "python": "3"},
            "versions": {},
            "finished": "now",
            "mode": "tiny",
            "seconds": 0.0,
        },
        [Section("s", "S", targets=(slow, fast)).as_dict()],
    )
    assert "missed by 1.50×" in md and "missed by 2.00×" in md


def test_interleaved_times_every_callable_the_same_number_of_repeats() -> None:
    calls = {"a": 0, "b": 0}

    def bump(name: str) -> None:
        calls[name] += 1

    out = interleaved({"a": lambda: bump("a"), "b": lambda: bump("b")}, repeats=3, number=2)
    assert [t.repeats for t in out.values()] == [3, 3]
    assert calls == {"a": 6, "b": 6}
    assert all(np.isfinite(t.median) and t.min <= t.median <= t.max for t in out.values())


@pytest.mark.slow
def test_tiny_step_peers_section_agrees_with_the_cell_search(tmp_path: Path) -> None:
    from benchmarks.step_peers import run

    section = run(Config.preset("tiny", out_dir=tmp_path))
    (table,) = section.tables
    rows = [dict(zip(table.columns, row, strict=True)) for row in table.rows]
    assert rows[0]["solver"] == "cells" and rows[0]["status"] == "optimal"
    assert {r["solver"] for r in rows} >= {"cells", "highs-oa"}
    for r in rows[1:]:
        if r["status"] == "skipped":  # Gurobi past its licence's size
            continue
        closed = r["status"] in ("optimal", "gap_limit")
        # every closed peer agrees with the cell search and its controls re-simulate to its own states
        assert r["agree"] is closed, r
        assert not closed or r["rollout err"] <= 1e-6, r
