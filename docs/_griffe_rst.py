"""Griffe extension: turn the reST markup of milpreach's numpydoc docstrings into Markdown.

The docstrings follow numpydoc, which writes math and cross-references as reST roles
(``:math:`x```, ``:class:`~milpreach.core.sets.Box```, ``.. math::`` blocks). mkdocstrings
renders docstrings as Markdown, so without this the site would show the raw roles. Math
becomes pymdownx.arithmatex input, and a cross-reference becomes an autorefs link when its
target is a public object of the package (otherwise inline code), so a reference to a
page that is missing from the API reference fails the strict build instead of rendering
as dead text.

It also gives the docstring of a ``#:`` comment (the Sphinx convention the package uses
for module constants and enum members: comment lines starting ``#:`` right above the
assignment) to an attribute that has no docstring, which griffe alone does not read.

Loaded by mkdocstrings through ``extensions: [docs/_griffe_rst.py]`` in ``mkdocs.yml``.
"""

from __future__ import annotations

import re
import textwrap
from typing import Any

import griffe

_MATH_ROLE = re.compile(r":math:`([^`]+)`")
# A paragraph ending in "::" introduces a reST literal block; Markdown renders the indented
# block as code already, so only the marker goes (``text::`` -> ``text:``, a lone ``::`` line).
_LITERAL_AFTER_TEXT = re.compile(r"(?<=\S)::[ \t]*$", re.M)
_LITERAL_ALONE = re.compile(r"^[ \t]*::[ \t]*\n", re.M)
# A numpydoc "name : type" line (at the left margin of a section); the reference shows the
# type as code already, so reST literal markup inside it would show as backquotes.
_PARAM_LINE = re.compile(r"^([A-Za-z_*][\w*, ]*) : (.+)$", re.M)
_XREF_ROLE = re.compile(r":(?:class|func|meth|attr|data|mod|obj|exc):`(~?)([^`]+)`")
# ".. math::" with an optional first line, then the lines indented deeper than the directive.
_MATH_BLOCK = re.compile(
    r"^(?P<indent>[ \t]*)\.\. math::[ \t]*(?P<first>.*)\n(?P<body>(?:(?P=indent)[ \t]+.*\n|[ \t]*\n)*)", re.M
)


# Dunder methods that are implementation plumbing, not API: kept out of the reference.
_PLUMBING = frozenset({"__post_init__", "__repr__", "__str__", "__hash__", "__eq__"})


def _public(path: str) -> bool:
    return not any(part.startswith("_") for part in path.split("."))


def _lookup(package: griffe.Module, path: str) -> griffe.Object | griffe.Alias | None:
    if path == package.path:
        return package
    prefix = package.path + "."
    if not path.startswith(prefix):
        return None
    try:
        return package[path[len(prefix) :]]
    except (KeyError, ValueError, griffe.AliasResolutionError, griffe.CyclicAliasError):
        return None


def _canonical(obj: griffe.Object | griffe.Alias) -> str:
    if isinstance(obj, griffe.Alias):
        try:
            return obj.final_target.path
        except (griffe.AliasResolutionError, griffe.CyclicAliasError):
            return obj.target_path
    return obj.path


_DOC_COMMENT = re.compile(r"^[ \t]*#:[ ]?(.*)$")


def comment_docstring(obj: griffe.Object) -> str | None:
    """The text of the ``#:`` comment lines right above ``obj``'s assignment, or None.

    For ``#: Largest allowed error.`` on the line above ``TOL = 1e-6``, the docstring of
    ``TOL`` is ``Largest allowed error.``; several ``#:`` lines make several lines.
    """
    if obj.lineno is None or obj.filepath is None or isinstance(obj.filepath, list):
        return None
    try:
        lines = obj.lines_collection[obj.filepath]
    except KeyError:
        return None
    found: list[str] = []
    i = obj.lineno - 2  # the line above the assignment, 0-based
    while i >= 0:
        m = _DOC_COMMENT.match(lines[i])
        if m is None:
            break
        found.append(m.group(1).rstrip())
        i -= 1
    return "\n".join(reversed(found)).strip() or None


class RstToMarkdown(griffe.Extension):
    """Rewrite reST roles and math blocks in every docstring of the loaded package.

    Also hides plumbing dunders (``__post_init__``, ``__repr__``, ...) from the reference,
    and reads the ``#:`` comment of an attribute without a docstring as its docstring.
    """

    def on_package(self, *, pkg: griffe.Module, **kwargs: Any) -> None:
        """Walk the package once it is fully loaded, so every cross-reference can be resolved."""
        self._walk(pkg, pkg)

    def _walk(self, package: griffe.Module, obj: griffe.Object) -> None:
        if obj.name in _PLUMBING:
            obj.public = False
        if obj.docstring is None and obj.is_attribute:
            text = comment_docstring(obj)
            if text:
                obj.docstring = griffe.Docstring(text, parent=obj, lineno=obj.lineno)
        if obj.docstring is not None:
            obj.docstring.value = self._convert(package, obj, obj.docstring.value)
        for member in obj.members.values():
            if not isinstance(member, griffe.Alias):
                self._walk(package, member)

    def _resolve(self, package: griffe.Module, obj: griffe.Object, target: str) -> str | None:
        scopes = [obj.path]
        parent = obj.parent
        while parent is not None:
            scopes.append(parent.path)
            parent = parent.parent
        candidates = [target] + [f"{scope}.{target}" for scope in scopes]
        for path in candidates:
            found = _lookup(package, path)
            if found is None:
                continue
            # Link only to what the reference renders: public objects (``__all__`` counts),
            # under their canonical path, or the public path they are re-exported under.
            for link in (_canonical(found), found.path):
                if _public(link) and _lookup(package, link) is not None and _lookup(package, link).is_public:
                    return link
            return None
        return None

    def _convert(self, package: griffe.Module, obj: griffe.Object, text: str) -> str:
        def block(m: re.Match[str]) -> str:
            indent = m.group("indent")
            body = textwrap.dedent(m.group("body")).strip("\n")
            first = m.group("first").strip()
            math = "\n".join(part for part in (first, body) if part)
            fenced = "$$\n" + math + "\n$$"
            return textwrap.indent(fenced, indent) + "\n\n"

        def xref(m: re.Match[str]) -> str:
            short, target = m.group(1) == "~", m.group(2).strip()
            # Sphinx's "label <target>" form.
            explicit = re.fullmatch(r"(.+?)\s*<(.+)>", target)
            label = None
            if explicit:
                label, target = explicit.group(1), explicit.group(2)
            target = target.rstrip("()")
            shown = label or (target.rsplit(".", 1)[-1] if short else target)
            resolved = self._resolve(package, obj, target)
            if resolved is None:
                return f"`{shown}`"
            return f"[`{shown}`][{resolved}]"

        text = _MATH_BLOCK.sub(block, text)
        text = _PARAM_LINE.sub(lambda m: f"{m.group(1)} : {m.group(2).replace('``', '')}", text)
        text = _LITERAL_AFTER_TEXT.sub(":", text)
        text = _LITERAL_ALONE.sub("", text)
        text = _MATH_ROLE.sub(lambda m: f"${m.group(1)}$", text)
        return _XREF_ROLE.sub(xref, text)
