"""The README's Python example runs as printed (a new user copies it first)."""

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
