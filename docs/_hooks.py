"""MkDocs hooks: pages whose content comes from the repository at build time.

- ``benchmarks.md``: the marker ``<!-- benchmark-results -->`` becomes the text of
  ``benchmarks/results.md`` (written by ``python -m benchmarks``), or a note saying how to
  produce it when the file does not exist, so the strict build passes either way. The
  figures it shows are published under ``benchmark-figures/``.
- ``reference/index.md``: the marker ``<!-- public-api -->`` becomes a table of every
  name in ``milpreach.__all__``, each linked to its entry in the reference. A name whose
  entry is missing leaves a dangling link, which fails the strict build.
- ``reference/index.md``: the marker ``<!-- module-constants -->`` becomes a table of the
  module constants of the public modules that are documented by ``#:`` comments (name,
  value, the comment), each linked to its entry when the reference renders it (its
  module's ``__all__`` lists it).

Loaded through ``hooks: [docs/_hooks.py]`` in ``mkdocs.yml``.
"""

from __future__ import annotations

import importlib
import inspect
import re
from collections.abc import Mapping
from pathlib import Path
from types import ModuleType
from typing import Any

BENCHMARK_MARKER = "<!-- benchmark-results -->"
#: Where the figures of ``benchmarks/results.md`` are published in the site.
BENCHMARK_FIGURES = "benchmark-figures"
_IMAGE = re.compile(r"(!\[[^\]]*\]\()([^)\s]+)(\))")
API_MARKER = "<!-- public-api -->"
CONSTANTS_MARKER = "<!-- module-constants -->"
_DOC_COMMENT = re.compile(r"^#:[ ]?(.*)$")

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


_CODE_SPAN = re.compile(r"``(.+?)``|`([^`]+)`")


def _roles_to_markdown(text: str) -> str:
    """One line of reST for a table cell: roles as in :func:`_summary`, pipes escaped.

    A ``|`` inside inline code cannot be escaped in Markdown (the backslash would show),
    so such a span becomes an HTML ``<code>`` element with the pipe as an entity.
    """
    import html

    text = re.sub(r":math:`([^`]+)`", r"$\1$", text)
    text = re.sub(r":[a-z]+:`~?(?:[\w.]*\.)?([^`.]+)`", r"`\1`", text)
    out, last = [], 0
    for m in _CODE_SPAN.finditer(text):
        out.append(text[last : m.start()].replace("|", "\\|"))
        code = m.group(1) if m.group(1) is not None else m.group(2)
        if "|" in code:
            out.append("<code>" + html.escape(code).replace("|", "&#124;") + "</code>")
        else:
            out.append(f"`{code}`")
        last = m.end()
    out.append(text[last:].replace("|", "\\|"))
    return "".join(out)


def module_constants(package: str = "milpreach") -> list[tuple[str, str, Any, str, bool]]:
    """``(module, name, value, comment, rendered)`` of every ``#:``-documented module constant.

    Public modules only (no ``_`` in the path) and public names; ``rendered`` says whether
    the module's ``__all__`` lists the name (then the reference has an entry for it).
    """
    import ast
    import pkgutil

    root = importlib.import_module(package)
    names = [package] + [m.name for m in pkgutil.walk_packages(root.__path__, package + ".")]
    out = []
    for modname in names:
        if any(part.startswith("_") for part in modname.split(".")):
            continue
        module = importlib.import_module(modname)
        source = Path(inspect.getsourcefile(module) or "").read_text(encoding="utf-8")
        lines = source.splitlines()
        exported = set(getattr(module, "__all__", ()))
        for node in ast.parse(source).body:
            if isinstance(node, ast.Assign) and len(node.targets) == 1 and isinstance(node.targets[0], ast.Name):
                name = node.targets[0].id
            elif isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name):
                name = node.target.id
            else:
                continue
            comment = []
            i = node.lineno - 2
            while i >= 0 and (m := _DOC_COMMENT.match(lines[i])) is not None:
                comment.append(m.group(1).strip())
                i -= 1
            if name.startswith("_") or not comment or not hasattr(module, name):
                continue
            value = getattr(module, name)
            if callable(value):  # a type alias (``Heuristic = Callable[...]``), not a constant
                continue
            text = " ".join(reversed(comment))
            out.append((modname, name, value, text, name in exported))
    return out


def _shown_value(value: Any) -> str:
    # A registry's values are functions or classes, whose reprs carry memory addresses.
    registry = isinstance(value, Mapping) and any(callable(v) for v in value.values())
    text = "keys " + ", ".join(repr(k) for k in value) if registry else repr(value)
    if len(text) > 60:
        text = text[:57] + "..."
    return _roles_to_markdown("`" + text.replace("`", "'") + "`")


def module_constants_table(package: str = "milpreach") -> str:
    """A Markdown table of :func:`module_constants`: name (linked when rendered), value, description."""
    rows = ["| constant | value | description |", "| --- | --- | --- |"]
    for modname, name, value, comment, rendered in module_constants(package):
        path = f"{modname}.{name}"
        cell = f"[`{path}`][{path}]" if rendered else f"`{path}`"
        rows.append(f"| {cell} | {_shown_value(value)} | {_roles_to_markdown(comment)} |")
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
    if CONSTANTS_MARKER in markdown:
        markdown = markdown.replace(CONSTANTS_MARKER, module_constants_table())
    return markdown
