"""The package's layers: imports between milpreach's subpackages only point down.

The graph is read from the source, so function-level imports, imports under
``TYPE_CHECKING`` and module names in strings (what ``importlib.import_module`` is given)
all count.
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

import networkx as nx
import pytest

ROOT = Path(__file__).resolve().parents[1] / "milpreach"

#: Lowest first; a subpackage may import from itself and the layers before it.
LAYERS = (
    "core",
    "bounds",
    "milp",
    "solvers",
    "encoders",
    "analysis",
    "control",
    "systems",
    "experiments",
)

_DOTTED = re.compile(r"milpreach(\.\w+)+(:\w+)?")


def _module(path: Path) -> str:
    parts = list(path.relative_to(ROOT.parent).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


MODULES = {_module(p) for p in ROOT.rglob("*.py")}


def _imports(path: Path) -> set[str]:
    """Every ``milpreach`` module ``path`` imports, anywhere in the file."""
    tree = ast.parse(path.read_text(), filename=str(path))
    here = _module(path).split(".")
    package = here if path.name == "__init__.py" else here[:-1]
    found: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = package[: len(package) - node.level + 1] if node.level else []
            name = ".".join([*base, node.module] if node.module else base)
            for alias in node.names:
                # `from milpreach import systems` imports the subpackage, not the package root
                sub = f"{name}.{alias.name}"
                found.add(sub if sub in MODULES else name)
        elif isinstance(node, ast.Constant) and isinstance(node.value, str) and _DOTTED.fullmatch(node.value):
            found.add(node.value.split(":")[0])
    return {name for name in found if name == "milpreach" or name.startswith("milpreach.")}


def _unit(module: str) -> str:
    """The subpackage a module belongs to; the package root and its modules are ``milpreach``."""
    parts = module.split(".")
    return parts[1] if len(parts) > 2 or (module in MODULES and len(parts) == 2 and parts[1] in LAYERS) else "milpreach"


def _graph() -> nx.DiGraph:
    g = nx.DiGraph()
    for path in ROOT.rglob("*.py"):
        source = _unit(_module(path))
        for name in _imports(path):
            target = _unit(name)
            if target != source:
                g.add_edge(source, target, via=f"{_module(path)} imports {name}")
    return g


def test_no_import_cycle_between_subpackages() -> None:
    g = _graph()
    cycles = list(nx.simple_cycles(g))
    detail = ["; ".join(g.edges[a, b]["via"] for a, b in zip(c, c[1:] + c[:1], strict=True)) for c in cycles]
    assert not cycles, "\n".join(detail)


@pytest.mark.parametrize("layer", LAYERS)
def test_imports_point_down(layer: str) -> None:
    """A layer imports only the layers listed before it in LAYERS, never the package root."""
    allowed = set(LAYERS[: LAYERS.index(layer)])
    g = _graph()
    wrong = [g.edges[layer, t]["via"] for t in g.successors(layer) if t not in allowed] if layer in g else []
    assert not wrong, f"`{layer}` imports upwards or sideways: {wrong}"


def test_every_subpackage_has_a_layer() -> None:
    packages = {p.parent.relative_to(ROOT).parts[0] for p in ROOT.rglob("__init__.py") if p.parent != ROOT}
    assert packages == set(LAYERS)


def test_the_reader_sees_lazy_and_string_imports(tmp_path: Path) -> None:
    """The graph counts what a plain `import` scan would miss."""
    src = ROOT / "bounds" / "_probe_for_test.py"
    try:
        src.write_text(
            "def f():\n    from milpreach.control import mpc\n\nPATH = 'milpreach.analysis.exact:reach_exact'\n"
        )
        found = _imports(src)
    finally:
        src.unlink()
    assert found == {"milpreach.control.mpc", "milpreach.analysis.exact"}
