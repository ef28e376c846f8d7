"""The README's Python examples run as printed (a new user copies them first)."""

from __future__ import annotations

import re
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"


def test_readme_python_blocks_run(capsys):
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)
    assert blocks, "the README has no Python example"
    for code in blocks:
        exec(compile(code, str(README), "exec"), {"__name__": "__readme__"})
    out = capsys.readouterr().out
    areas = dict(re.findall(r"(\S+): area of R_5 = ([0-9.e+-]+)", out))
    assert set(areas) == {"per-step", "recursion", "unrolled", "exact"}
    assert float(areas["exact"]) <= float(areas["unrolled"]) <= float(areas["recursion"]) <= float(areas["per-step"])
    # the MPC example: exact certified optimal, no dearer than the relaxation, cross-validated
    exact = re.search(r"exact: cost ([0-9.]+) \(optimal, certified >= ([0-9.]+)\)", out)
    relaxed = re.search(r"reach: cost ([0-9.]+) \((local|optimal|feasible)\)", out)
    assert exact and relaxed, out
    assert float(exact.group(2)) <= float(exact.group(1)) <= float(relaxed.group(1))
    assert "CrossValidation(ok=True" in out
