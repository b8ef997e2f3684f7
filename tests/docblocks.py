"""The fenced code blocks of the Markdown docs (README.md and the site's pages), for the tests
that run them (``test_readme.py``, ``test_docs.py``).

A block is a fenced code block (three or more backticks or tildes, possibly indented, as in a
list item); its language is the first word of the fence's info string (````python title="x"``
is ``python``). A page's python blocks run in order in one namespace, as a reader would run
them, with tracebacks that point at the page and line.
"""

from __future__ import annotations

import re
import textwrap
from dataclasses import dataclass
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
MKDOCS = ROOT / "mkdocs.yml"
PYTHON = ("python", "py")

_FENCE = re.compile(r"^(?P<indent>[ \t]*)(?P<fence>`{3,}|~{3,})(?P<info>.*)$")
_HEADING = re.compile(r"^(?P<hashes>#{1,6})[ \t]+(?P<title>.*?)[ \t#]*$")


@dataclass(frozen=True)
class Block:
    """One fenced block: where it is, its language and its code (dedented)."""

    path: Path
    line: int  # the first line of the code (1-based), the one after the opening fence
    language: str
    code: str
    sections: tuple[str, ...]  # the headings it is under, outermost first ("# oldpf_td", "## Quickstart")


def fenced_blocks(path: Path) -> list[Block]:
    """Every fenced block of the Markdown file ``path``, in order.

    >>> import tempfile
    >>> page = Path(tempfile.mkdtemp()) / "page.md"
    >>> _ = page.write_text("# A\\n\\n```python\\nx = 1\\n```\\n\\n## B\\n\\n```bash\\nls\\n```\\n")
    >>> [(b.sections, b.language, b.line, b.code) for b in fenced_blocks(page)]
    [(('# A',), 'python', 4, 'x = 1\\n'), (('# A', '## B'), 'bash', 10, 'ls\\n')]
    """
    lines = path.read_text().split("\n")
    blocks: list[Block] = []
    sections: list[str] = []
    i = 0
    while i < len(lines):
        opening = _FENCE.match(lines[i])
        if opening is None:
            heading = _HEADING.match(lines[i])
            if heading:
                level = len(heading["hashes"])
                sections = [h for h in sections if len(h) - len(h.lstrip("#")) < level]
                sections.append(f"{heading['hashes']} {heading['title']}")
            i += 1
            continue
        fence, info = opening["fence"], opening["info"].strip().lstrip("{.")
        closing = re.compile(rf"^[ \t]*{re.escape(fence[0])}{{{len(fence)},}}[ \t]*$")
        end = next((j for j in range(i + 1, len(lines)) if closing.match(lines[j])), len(lines))
        code = textwrap.dedent("\n".join(lines[i + 1 : end]) + "\n")
        language = info.split()[0].lower() if info else ""
        blocks.append(Block(path, i + 2, language, code, tuple(sections)))
        i = end + 1
    return blocks


def python_blocks(path: Path, under: str | None = None) -> list[Block]:
    """The python blocks of ``path``; with ``under`` (a heading as written, ``"## Quickstart"``),
    only those in that heading's section."""
    return [b for b in fenced_blocks(path) if b.language in PYTHON and (under is None or under in b.sections)]


def run_blocks(blocks: list[Block], namespace: dict | None = None) -> dict:
    """Run ``blocks`` in order in one namespace (returned); a failure's traceback names the
    page and the line of the page."""
    namespace = {"__name__": "__docs__"} if namespace is None else namespace
    for block in blocks:
        code = "\n" * (block.line - 1) + block.code  # line numbers as in the page
        exec(compile(code, str(block.path), "exec"), namespace)
    return namespace


def nav_pages() -> list[str]:
    """The pages of the docs site's navigation (``mkdocs.yml``), relative to ``docs/``."""
    config = yaml.safe_load(MKDOCS.read_text())

    def pages(entry) -> list[str]:
        if isinstance(entry, str):
            return [entry] if entry.endswith(".md") else []
        if isinstance(entry, dict):
            return [page for value in entry.values() for page in pages(value)]
        return [page for item in entry for page in pages(item)]

    return pages(config["nav"])


def docs_dir() -> Path:
    """The site's source folder (``docs_dir`` of ``mkdocs.yml``)."""
    return ROOT / yaml.safe_load(MKDOCS.read_text()).get("docs_dir", "docs")
