"""A griffe extension for the docs site: docstrings' doctests as code, their Sphinx roles as code spans.

The package's docstrings carry doctests (``>>>`` lines and their output) outside any
``Examples:`` section, where the Google-style parser leaves them as Markdown text: the lines
would run together into one paragraph, and their brackets would read as links. This extension
fences each doctest block (from a ``>>>`` line to the next blank line, as doctest reads it) as
a ``pycon`` code block when the API pages are rendered; the source docstrings are unchanged.
Sphinx cross-reference roles (``:class:`~oldpf_td.modules.filter.ParticleFilter```) become code
spans of the name they show (``ParticleFilter``). ``mkdocs.yml`` loads this file by its path,
relative to the repository root (where mkdocs runs).
"""

from __future__ import annotations

import re
from typing import Any

import griffe

_ROLE = re.compile(r":(?:py:)?(?:func|class|meth|mod|data|attr|exc|obj|const):`(~?)([^`]+)`")


def plain_roles(text: str) -> str:
    """Each Sphinx role as a code span: ``:func:`~a.b` `` shows ``b``, ``:func:`a.b` `` shows ``a.b``."""
    return _ROLE.sub(lambda m: f"``{m[2].rsplit('.', 1)[-1] if m[1] else m[2]}``", text)


def fence_doctests(text: str) -> str:
    """``text`` with each doctest block fenced as ``pycon`` (blocks already fenced are kept)."""
    lines, out, fenced, i = text.split("\n"), [], False, 0
    while i < len(lines):
        line = lines[i]
        stripped = line.lstrip()
        if not fenced and stripped.startswith(">>>"):
            indent = line[: len(line) - len(stripped)]
            out.append(f"{indent}```pycon")
            while i < len(lines) and lines[i].strip():
                out.append(lines[i])
                i += 1
            out.append(f"{indent}```")
            continue
        if stripped.startswith(("```", "~~~")):
            fenced = not fenced
        out.append(line)
        i += 1
    return "\n".join(out)


class MarkdownDocstrings(griffe.Extension):
    """Fence the doctests and plain the roles of every docstring the API pages render."""

    def on_object(self, *, obj: griffe.Object, **kwargs: Any) -> None:
        if obj.docstring is not None:
            obj.docstring.value = plain_roles(fence_doctests(obj.docstring.value))
