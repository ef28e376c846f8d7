"""The documentation stays true to the code.

- ``mkdocs build --strict`` passes (any warning fails it), with and without the benchmark
  results file;
- every name in ``milpreach.__all__`` has an entry in the API reference;
- every ``python`` code block of the Markdown pages runs (page by page, in order, in a
  temporary directory);
- every tutorial script runs end to end and writes the figures its page shows.
"""

from __future__ import annotations

import ast
import importlib
import inspect
import os
import re
import shlex
import shutil
import subprocess
import sys
from pathlib import Path
from types import ModuleType

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
TUTORIALS = DOCS / "tutorials"


_FENCE = re.compile(r"^```python[^\n]*\n(.*?)^```", re.S | re.M)
_DIRECTIVE = re.compile(r"^:::\s+([\w.]+)", re.M)
_FIGURE = re.compile(r"!\[[^\]]*\]\(figures/([^)\s]+)\)")


def _load(path: Path, name: str) -> ModuleType:
    spec = importlib.util.spec_from_file_location(name, path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _env() -> dict[str, str]:
    env = dict(os.environ)
    # The subprocesses (builds, pages, tutorials) import the checkout under test, as this
    # process does (pytest's pythonpath), not whichever milpreach happens to be installed.
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT), env.get("PYTHONPATH", "")) if p)
    env["MPLBACKEND"] = "Agg"
    env["NO_MKDOCS_2_WARNING"] = "1"
    return env


def _mkdocs_build(config: Path, site: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "-f", str(config), "-d", str(site)],
        capture_output=True,
        text=True,
        env=_env(),
        cwd=config.parent,
        timeout=300,
    )


# ---------------------------------------------------------------------- the strict build
def test_mkdocs_build_is_strict_clean(tmp_path: Path) -> None:
    result = _mkdocs_build(ROOT / "mkdocs.yml", tmp_path / "site")
    assert result.returncode == 0, result.stderr + result.stdout
    assert (tmp_path / "site" / "index.html").is_file()


def _copy_docs(dest: Path) -> Path:
    """The docs and their config in ``dest``, without ``benchmarks/`` (the package is imported installed)."""
    shutil.copytree(DOCS, dest / "docs")
    shutil.copy(ROOT / "mkdocs.yml", dest / "mkdocs.yml")
    return dest / "mkdocs.yml"


def test_build_passes_in_the_other_benchmark_state(tmp_path: Path) -> None:
    """The strict build also passes with ``benchmarks/results.md`` missing if it exists here, and vice versa.

    The repository build above covers the state the checkout is in; this one builds a
    copy of the docs in the other state, so both stay green.
    """
    config = _copy_docs(tmp_path)
    have_results = (ROOT / "benchmarks" / "results.md").is_file()
    if not have_results:
        bench = tmp_path / "benchmarks"
        bench.mkdir()
        (bench / "results.md").write_text(
            "# Benchmark results\n\n## CROWN speed\n\n| method | boxes/s |\n| --- | --- |\n| crown | 75000 |\n\n"
            "![scaling](scaling.png)\n",
            encoding="utf-8",
        )
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig = plt.figure(figsize=(1, 1))
        fig.savefig(bench / "scaling.png")
        plt.close(fig)
    result = _mkdocs_build(config, tmp_path / "site")
    assert result.returncode == 0, result.stderr + result.stdout
    page = (tmp_path / "site" / "benchmarks" / "index.html").read_text(encoding="utf-8")
    if have_results:
        assert "python -m benchmarks" in page, "the page says how to produce the missing results"
    else:
        assert "<td>75000</td>" in page
        assert re.search(r"<h2[^>]*>CROWN speed", page), "the results' sections are the page's sections"
        assert (tmp_path / "site" / "benchmark-figures" / "scaling.png").is_file(), "the results' figures are published"
        assert "benchmark-figures/scaling.png" in page


# ---------------------------------------------------------------------- hooks
def test_benchmark_results_note_when_missing(tmp_path: Path) -> None:
    hooks = _load(DOCS / "_hooks.py", "_docs_hooks")
    assert hooks.benchmark_results(tmp_path / "nope.md") == hooks.MISSING_RESULTS


def test_benchmark_results_drops_its_title(tmp_path: Path) -> None:
    hooks = _load(DOCS / "_hooks.py", "_docs_hooks")
    path = tmp_path / "results.md"
    path.write_text("# Results\n\n## Speed\n\n```text\n# not a heading\n```\n", encoding="utf-8")
    assert hooks.benchmark_results(path) == "## Speed\n\n```text\n# not a heading\n```\n"


def test_benchmark_results_nests_further_top_level_headings(tmp_path: Path) -> None:
    hooks = _load(DOCS / "_hooks.py", "_docs_hooks")
    path = tmp_path / "results.md"
    path.write_text("# Results\n\n# Speed\n\n## CROWN\n\n```text\n# not a heading\n```\n", encoding="utf-8")
    assert hooks.benchmark_results(path) == "## Speed\n\n### CROWN\n\n```text\n# not a heading\n```\n"


def test_public_api_table_lists_every_name() -> None:
    import milpreach

    hooks = _load(DOCS / "_hooks.py", "_docs_hooks")
    table = hooks.public_api_table()
    for name in milpreach.__all__:
        assert f"| [`{name}`][" in table or f"| `{name}` |" in table, name


def test_module_constants_table() -> None:
    """Every ``#:``-documented constant of a public module, with its value and comment."""
    from milpreach.control import crossval
    from milpreach.control.highs import steps as highs_steps

    hooks = _load(DOCS / "_hooks.py", "_docs_hooks")
    table = hooks.module_constants_table()
    # Not exported: named in code, with its value; a pipe inside code becomes an entity.
    row = next(line for line in table.splitlines() if "RESIMULATION_TOL" in line)
    assert row.startswith("| `milpreach.control.crossval.RESIMULATION_TOL` |")
    assert f"`{crossval.RESIMULATION_TOL!r}`" in row
    assert "Largest allowed <code>&#124;encoded - NNDM.rollout&#124;</code>" in row
    # Exported: linked to its reference entry.
    methods = "milpreach.control.highs.steps.METHODS"
    assert f"| [`{methods}`][{methods}] | `{highs_steps.METHODS!r}` |" in table
    # A registry shows its keys, not the reprs (with addresses) of its functions.
    assert "`keys 'highs', 'scipy'" in table and " at 0x" not in table
    # Type aliases are not constants; private modules and names are left out.
    assert "bnb.Heuristic" not in table and "._" not in table


def test_table_cells_keep_pipes_out_of_the_layout() -> None:
    hooks = _load(DOCS / "_hooks.py", "_docs_hooks")
    cell = hooks._roles_to_markdown("a | b, ``|x|`` and :math:`|y|`, see :func:`~milpreach.reach`")
    assert cell == "a \\| b, <code>&#124;x&#124;</code> and $\\|y\\|$, see `reach`"


def test_rst_roles_become_markdown() -> None:
    import griffe

    ext = _load(DOCS / "_griffe_rst.py", "_docs_griffe_rst")
    pkg = griffe.load("milpreach", extensions=griffe.load_extensions(ext.RstToMarkdown))
    doc = pkg["bounds.crown.relu_relaxation"].docstring.value
    assert ":math:" not in doc and "$l < 0 < u$" in doc
    # A cross-reference to a public object becomes an autorefs link, a private one inline code.
    obj = pkg["bounds.crown.crown"]
    text = "see :class:`~milpreach.core.sets.Box`, :func:`crown` and :mod:`_x`"
    converted = ext.RstToMarkdown()._convert(pkg, obj, text)
    assert converted == "see [`Box`][milpreach.core.sets.Box], [`crown`][milpreach.bounds.crown.crown] and `_x`"
    block = ext.RstToMarkdown()._convert(pkg, obj, "Bounds:\n\n.. math::\n    a \\le b\n\nthen text.")
    assert block == "Bounds:\n\n$$\na \\le b\n$$\n\nthen text."
    param = ext.RstToMarkdown()._convert(pkg, obj, "x0 : array_like, shape ``(n_x,)``\n    The ``x0`` box.\n")
    # The markup leaves the type (shown as code), not the description.
    assert param == "x0 : array_like, shape (n_x,)\n    The ``x0`` box.\n"
    literal = ext.RstToMarkdown()._convert(pkg, obj, "For example::\n\n    x = 1\n")
    assert literal == "For example:\n\n    x = 1\n"


# ---------------------------------------------------------------------- the API reference
def _documented_paths() -> set[str]:
    paths: set[str] = set()
    for page in (DOCS / "reference").glob("*.md"):
        paths.update(_DIRECTIVE.findall(page.read_text(encoding="utf-8")))
    return paths


def _reference_text() -> str:
    return "\n".join(p.read_text(encoding="utf-8") for p in (DOCS / "reference").glob("*.md"))


def test_every_public_name_is_in_the_reference() -> None:
    """Each ``milpreach.__all__`` name has a ``::: path`` block (its own or its module's) in docs/reference."""
    import milpreach

    documented = _documented_paths()
    text = _reference_text()
    missing = []
    for name in milpreach.__all__:
        obj = getattr(milpreach, name)
        if inspect.ismodule(obj):
            ok = obj.__name__ in documented
        elif inspect.isclass(obj) or inspect.isfunction(obj):
            module = importlib.import_module(obj.__module__)
            in_module = obj.__module__ in documented and name in getattr(module, "__all__", [name])
            ok = f"{obj.__module__}.{obj.__qualname__}" in documented or in_module
        else:  # a plain value such as __version__: named in the text
            ok = name in text
        if not ok:
            missing.append(name)
    assert not missing, (
        f"milpreach.__all__ names without an API reference entry: {missing}. Add a `::: module.path` block "
        "for them to the page of their subpackage in docs/reference/."
    )


# A ``::: path`` directive with its indented options block.
_DIRECTIVE_BLOCK = re.compile(r"^:::\s+([\w.]+)[ \t]*\n((?:[ \t]+.*\n|[ \t]*\n)*)", re.M)


def _rendered_modules() -> dict[str, ModuleType]:
    """The modules whose members the reference renders (directives without ``members: false``)."""
    out = {}
    for page in (DOCS / "reference").glob("*.md"):
        for path, options in _DIRECTIVE_BLOCK.findall(page.read_text(encoding="utf-8")):
            if re.search(r"^\s+members:\s*false\b", options, re.M):
                continue
            try:
                out[path] = importlib.import_module(path)
            except ModuleNotFoundError:  # a block for one object, not a module
                continue
    return out


def _public_modules() -> list[str]:
    import pkgutil

    import milpreach

    names = [m.name for m in pkgutil.walk_packages(milpreach.__path__, "milpreach.")]
    public = [n for n in names if not any(part.startswith("_") for part in n.split("."))]
    # an old path kept as an alias of its new module is documented under the new name
    return [n for n in public if importlib.import_module(n).__name__ == n]


def test_every_public_module_is_in_the_reference() -> None:
    """Each module without a private part in its path has a ``::: module`` block."""
    documented = _documented_paths()
    missing = [name for name in _public_modules() if name not in documented]
    assert not missing, f"public modules without a `::: module` block in docs/reference/: {missing}"


def test_every_subpackage_all_name_is_rendered() -> None:
    """Each name in the ``__all__`` of a public subpackage or module is rendered by the reference.

    A name counts as rendered when a module whose members the reference renders lists
    the same object in its ``__all__`` (mkdocstrings renders ``__all__``, re-exports
    included), or when it is a module with its own block. The root package's names are
    checked by test_every_public_name_is_in_the_reference.
    """
    rendered = _rendered_modules()
    documented = _documented_paths()
    missing = []
    for name in _public_modules():
        module = importlib.import_module(name)
        for member in getattr(module, "__all__", ()):
            obj = getattr(module, member)
            if inspect.ismodule(obj):
                ok = obj.__name__ in documented
            else:
                ok = any(
                    member in getattr(m, "__all__", ()) and getattr(m, member, None) is obj for m in rendered.values()
                )
            if not ok:
                missing.append(f"{name}.{member}")
    assert not missing, f"names in a subpackage's __all__ that the API reference does not render: {missing}"


def test_doc_comments_become_docstrings() -> None:
    """An attribute documented by ``#:`` comments gets them as its docstring (reST converted)."""
    import griffe

    ext = _load(DOCS / "_griffe_rst.py", "_docs_griffe_rst")
    pkg = griffe.load("milpreach", extensions=griffe.load_extensions(ext.RstToMarkdown))
    tol = pkg["control.crossval.RESIMULATION_TOL"].docstring
    assert tol is not None and tol.value.startswith("Largest allowed ``|encoded - NNDM.rollout|``")
    member = pkg["control.results.StepStatus.OPTIMAL"].docstring
    assert member is not None and "global optimum" in member.value
    # Several lines stay several lines, and their reST roles are converted.
    methods = pkg["bounds.reach.REACH_METHODS"].docstring
    assert methods is not None and methods.value.splitlines()[-1] == "A new method is one entry here."
    registry = pkg["control.mpc.FORMULATIONS"].docstring
    assert registry is not None and "[`register`][milpreach.control.mpc.register]" in registry.value
    # An attribute without a comment keeps no docstring.
    assert pkg["control.mpc._PLUGIN_MODULES"].docstring is None


def test_reference_directives_name_real_objects() -> None:
    for path in sorted(_documented_paths()):
        obj = importlib.import_module(path.split(".")[0])
        for part in path.split(".")[1:]:
            try:
                obj = getattr(obj, part)
            except AttributeError:
                obj = importlib.import_module(f"{obj.__name__}.{part}")
        assert obj is not None, path


# ---------------------------------------------------------------------- code in the pages
_PAGES = sorted(
    [p for p in DOCS.rglob("*.md") if any(not b.startswith("--8<--") for b in _FENCE.findall(p.read_text("utf-8")))]
    + [p for p in (ROOT / "README.md", ROOT / "CONTRIBUTING.md") if p.is_file()]
)


# Runs the python blocks of one Markdown file in order, in one namespace, naming the block that
# fails. Blocks that include a tutorial script (pymdownx.snippets) are left out: the tutorial
# tests run those scripts.
_PAGE_RUNNER = """
import re, sys, traceback
path = sys.argv[1]
text = open(path, encoding="utf-8").read()
namespace = {"__name__": "__main__"}
blocks = [b for b in re.findall(sys.argv[2], text, re.S | re.M) if not b.startswith("--8<--")]
for i, block in enumerate(blocks):
    exec(compile(block, f"{path} [python block {i}]", "exec"), namespace)
"""


# README.md belongs to the lead and its example may solve exact MILPs (a minute or more on
# 2 cores): it runs with the slow tests, the docs pages in the default run.
_PAGE_PARAMS = [
    pytest.param(p, id=str(p.relative_to(ROOT)), marks=[pytest.mark.slow] if p.name == "README.md" else [])
    for p in _PAGES
]


@pytest.mark.parametrize("page", _PAGE_PARAMS)
def test_page_code_blocks_run(page: Path, tmp_path: Path) -> None:
    """The ``python`` blocks of one page run in order in a fresh interpreter, as a reader would paste them."""
    result = subprocess.run(
        [sys.executable, "-c", _PAGE_RUNNER, str(page), _FENCE.pattern],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        env=_env(),
        timeout=600,
    )
    assert result.returncode == 0, result.stderr[-4000:]


# ---------------------------------------------------------------------- command lines
_BASH = re.compile(r"^```bash[^\n]*\n(.*?)^```", re.S | re.M)
_DOC_FILES = sorted(DOCS.rglob("*.md")) + [p for p in (ROOT / "README.md", ROOT / "CONTRIBUTING.md") if p.is_file()]


def _cli_lines() -> list[tuple[str, list[str]]]:
    out = []
    for page in _DOC_FILES:
        for block in _BASH.findall(page.read_text(encoding="utf-8")):
            for line in block.splitlines():
                for command in line.split("&&"):
                    argv = shlex.split(command, comments=True)
                    if argv and argv[0] == "milpreach":
                        out.append((f"{page.relative_to(ROOT)}: {command.strip()}", argv[1:]))
    return out


def test_documented_command_lines_parse() -> None:
    """Every ``milpreach ...`` command in a bash block of the docs is accepted by the CLI's parser."""
    from milpreach.cli import build_parser

    lines = _cli_lines()
    assert lines, "no milpreach command found in the docs"
    for where, argv in lines:
        try:
            build_parser().parse_args(argv)
        except SystemExit as exc:
            raise AssertionError(f"{where}: rejected by the milpreach parser") from exc


# ---------------------------------------------------------------------- tutorials
_SCRIPTS = sorted(TUTORIALS.glob("[0-9][0-9]_*.py"))


def _figures(script: Path) -> list[str]:
    return _FIGURE.findall(script.with_suffix(".md").read_text(encoding="utf-8"))


# Each tutorial takes 4-8 s on 2 cores (torch, IPOPT, HiGHS); together they would double
# the default run, so they run with the slow tests (`pytest -m slow`, and in CI).
@pytest.mark.slow
@pytest.mark.parametrize("script", _SCRIPTS, ids=[s.stem for s in _SCRIPTS])
def test_tutorial_runs_and_writes_its_figures(script: Path, tmp_path: Path) -> None:
    result = subprocess.run(
        [sys.executable, str(script)], cwd=tmp_path, capture_output=True, text=True, env=_env(), timeout=600
    )
    assert result.returncode == 0, result.stderr[-4000:]
    figures = _figures(script)
    assert figures, f"{script.with_suffix('.md').name} shows no figure"
    for name in figures:
        assert (tmp_path / name).is_file(), f"{script.name} did not write {name}"
        assert (TUTORIALS / "figures" / name).is_file(), f"docs/tutorials/figures/{name} is not committed"


_SECTION = re.compile(r"^# --8<-- \[(start|end):(\w+)\]\s*$", re.M)


def test_every_tutorial_page_shows_its_whole_script() -> None:
    """Each tutorial has a page that includes it with pymdownx.snippets, every section of it.

    A script is either included whole or cut into ``# --8<-- [start:name]`` ...
    ``[end:name]`` sections shown between prose; then every section must be included
    and every line of code must lie in a section, so the page hides none of it.
    """
    for script in _SCRIPTS:
        page = script.with_suffix(".md")
        assert page.is_file(), f"{script.name} has no page {page.name}"
        text = page.read_text(encoding="utf-8")
        source = script.read_text(encoding="utf-8")
        sections = [name for kind, name in _SECTION.findall(source) if kind == "start"]
        if not sections:
            assert f'--8<-- "tutorials/{script.name}"' in text, f"{page.name} does not include {script.name}"
            continue
        for name in sections:
            assert f'--8<-- "tutorials/{script.name}:{name}"' in text, f"{page.name} leaves out section {name!r}"
        module = ast.parse(source)
        body = module.body[1:] if ast.get_docstring(module) is not None else module.body
        inside = set()
        for start, end in zip(*(iter(m.start() for m in _SECTION.finditer(source)),) * 2, strict=True):
            first, last = source.count("\n", 0, start), source.count("\n", 0, end)
            inside.update(range(first + 1, last + 2))
        outside = [node.lineno for node in body if node.lineno not in inside]
        assert not outside, f"{script.name}: code outside every section at lines {outside}"
