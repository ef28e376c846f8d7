"""MkDocs hooks: pages whose content comes from the repository at build time.

- ``benchmarks.md``: the marker ``<!-- benchmark-results -->`` becomes the text of
  ``benchmarks/results.md`` (written by ``python -m benchmarks``), or a note saying how to
  produce it when the file does not exist, so the strict build passes either way. The
  figures it shows are published under ``benchmark-figures/``.
- ``reference/index.md``: the marker ``<!-- public-api -->`` becomes a table of every
  name in ``milpreach.__all__``, each linked to its entry in the reference. A name whose
  entry is missing leaves a dangling link, which fails the strict build.

Loaded through ``hooks: [docs/_hooks.py]`` in ``mkdocs.yml``.
"""

from __future__ import annotations

import importlib
import inspect
import re
from pathlib import Path
from types import ModuleType
from typing import Any

BENCHMARK_MARKER = "<!-- benchmark-results -->"
#: Where the figures of ``benchmarks/results.md`` are published in the site.
BENCHMARK_FIGURES = "benchmark-figures"
_IMAGE = re.compile(r"(!\[[^\]]*\]\()([^)\s]+)(\))")
API_MARKER = "<!-- public-api -->"

MISSING_RESULTS = """\
!!! note "No results yet"
    `benchmarks/results.md` has not been generated in this checkout. Run

    ```bash
    python -m benchmarks
    ```

    from the repository root, then rebuild the docs.
"""


def benchmark_results(path: Path) -> str:
    """The Markdown of the benchmark results file, or a note when it does not exist.

    The file's own top-level title is dropped (the page has one); if it has further
    top-level headings, every heading is pushed one level down to nest under the page's.
    """
    if not path.is_file():
        return MISSING_RESULTS
    folder = path.parent
    text = _IMAGE.sub(lambda m: m.group(1) + _figure_link(folder, m.group(2)) + m.group(3), path.read_text("utf-8"))
    lines = text.splitlines()
    if lines and re.match(r"#\s", lines[0]):
        lines = lines[1:]
    headings = [i for i, line in enumerate(lines) if _is_heading(lines, i)]
    if any(re.match(r"#\s", lines[i]) for i in headings):
        for i in headings:
            lines[i] = "#" + lines[i]
    return "\n".join(lines).strip("\n") + "\n"


def _local_figure(folder: Path, target: str) -> Path | None:
    """The file a relative image link of the results points to, if it is one."""
    if "://" in target or target.startswith("/"):
        return None
    candidate = folder / target
    return candidate if candidate.is_file() else None


def _figure_link(folder: Path, target: str) -> str:
    """Image links of the results, relative to ``benchmarks/``, rewritten to their published copy."""
    return f"{BENCHMARK_FIGURES}/{target}" if _local_figure(folder, target) is not None else target


def benchmark_figures(path: Path) -> list[tuple[str, Path]]:
    """``(site path, file)`` of every local image the results file shows."""
    if not path.is_file():
        return []
    out = []
    for m in _IMAGE.finditer(path.read_text("utf-8")):
        found = _local_figure(path.parent, m.group(2))
        if found is not None:
            out.append((f"{BENCHMARK_FIGURES}/{m.group(2)}", found))
    return out


def _is_heading(lines: list[str], index: int) -> bool:
    """Whether ``lines[index]`` is an ATX heading outside a fenced code block."""
    fences = sum(1 for line in lines[:index] if line.lstrip().startswith("```"))
    return fences % 2 == 0 and re.match(r"#{1,5}\s", lines[index]) is not None


def _canonical(obj: Any, name: str) -> str | None:
    """Dotted path of the documented object behind ``milpreach.<name>``, or None for plain values."""
    if isinstance(obj, ModuleType):
        return obj.__name__
    if inspect.isclass(obj) or inspect.isfunction(obj):
        return f"{obj.__module__}.{obj.__qualname__}"
    return None


def _summary(obj: Any) -> str:
    doc = inspect.getdoc(obj) if (inspect.isclass(obj) or inspect.isfunction(obj) or inspect.ismodule(obj)) else None
    if not doc:
        return ""
    first = doc.strip().split("\n\n", 1)[0].replace("\n", " ")
    # reST roles read badly in a table cell: math becomes arithmatex math, a
    # cross-reference its (last) name in code.
    first = re.sub(r":math:`([^`]+)`", r"$\1$", first)
    first = re.sub(r":[a-z]+:`~?(?:[\w.]*\.)?([^`.]+)`", r"`\1`", first)
    return first.replace("|", "\\|")


def public_api_table(package: str = "milpreach") -> str:
    """A Markdown table of ``package.__all__``: name, kind, summary, each name linked to its reference entry."""
    mod = importlib.import_module(package)
    rows = ["| name | kind | summary |", "| --- | --- | --- |"]
    for name in mod.__all__:
        obj = getattr(mod, name)
        path = _canonical(obj, name)
        if isinstance(obj, ModuleType):
            kind = "module"
        elif inspect.isclass(obj):
            kind = "exception" if issubclass(obj, BaseException) else "class"
        elif inspect.isfunction(obj):
            kind = "function"
        else:
            kind = type(obj).__name__
        cell = f"[`{name}`][{path}]" if path else f"`{name}`"
        summary = _summary(obj) if path else f"`{obj!r}`"
        rows.append(f"| {cell} | {kind} | {summary} |")
    return "\n".join(rows) + "\n"


def on_files(files: Any, config: Any, **kwargs: Any) -> Any:
    """Publish the figures of ``benchmarks/results.md`` beside the Benchmarks page."""
    from mkdocs.structure.files import File

    root = Path(config["config_file_path"]).parent
    for uri, source in benchmark_figures(root / "benchmarks" / "results.md"):
        files.append(File.generated(config, uri, abs_src_path=str(source)))
    return files


def on_page_markdown(markdown: str, page: Any, config: Any, files: Any, **kwargs: Any) -> str:
    """Fill the markers of the benchmark page and the reference index."""
    root = Path(config["config_file_path"]).parent
    if BENCHMARK_MARKER in markdown:
        markdown = markdown.replace(BENCHMARK_MARKER, benchmark_results(root / "benchmarks" / "results.md"))
    if API_MARKER in markdown:
        markdown = markdown.replace(API_MARKER, public_api_table())
    return markdown
