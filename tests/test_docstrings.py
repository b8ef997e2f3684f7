"""Every public callable's docstring documents its signature: the names of its Google-style
``Args:`` section (``Attributes:`` for a dataclass) are its parameters, each of them once, and a
public method with an ``Args:`` section lists its own parameters too (issue 37, item 6)."""

from __future__ import annotations

import dataclasses
import importlib
import inspect
import re

import pytest

#: The packages whose ``__all__`` is the public API.
PACKAGES = ("oldpf_td", "oldpf_td.objectives", "oldpf_td.addons")
_SECTION = re.compile(r"^(Args|Attributes):\s*$")
_ENTRY = re.compile(r"^\*{0,2}(\w+)(\s*\([^)]*\))?:(\s|$)")


def documented_names(doc: str | None, sections: tuple[str, ...] = ("Args",)) -> list[str] | None:
    """The entry names of ``doc``'s ``sections`` (``None``: it has none of them).

    >>> documented_names('''Do it.
    ...
    ...     Args:
    ...         a: the first,
    ...             over two lines.
    ...         b (int): the second.
    ...
    ...     Returns:
    ...         nothing.
    ... ''')
    ['a', 'b']
    """
    if not doc:
        return None
    names, inside, indent, found = [], False, None, False
    for line in inspect.cleandoc(doc).splitlines():
        header = _SECTION.match(line.strip())
        if header and len(line) - len(line.lstrip()) == 0:
            inside = header.group(1) in sections
            found |= inside
            indent = None
            continue
        if not inside or not line.strip():
            continue
        depth = len(line) - len(line.lstrip())
        if depth == 0:
            inside = False
            continue
        indent = depth if indent is None else indent
        entry = _ENTRY.match(line.strip())
        if depth == indent and entry:
            names.append(entry.group(1))
    return names if found else None


_VARIADIC = (inspect.Parameter.VAR_POSITIONAL, inspect.Parameter.VAR_KEYWORD)


def _parameters(function, variadic: bool = False) -> list[str]:
    """The named parameters of ``function`` (no ``self``), ``*args`` and ``**kwargs`` with ``variadic``."""
    parameters = inspect.signature(function).parameters.values()
    return [
        p.name for p in parameters if p.name not in ("self", "cls") and (variadic or p.kind not in _VARIADIC)
    ]


def _public_callables() -> dict[str, object]:
    found = {}
    for package in PACKAGES:
        module = importlib.import_module(package)
        for name in module.__all__:
            obj = getattr(module, name)
            if callable(obj):
                found.setdefault(f"{obj.__module__}.{obj.__qualname__}", obj)
    return found


def _cases() -> list[tuple[str, object, str | None, tuple[str, ...], bool]]:
    """``(name, function, docstring, sections, required)``: the callables, the classes'
    constructors (documented in the class docstring) and their public methods with an
    ``Args:`` section."""
    cases = []
    for name, obj in sorted(_public_callables().items()):
        if not inspect.isclass(obj):
            cases.append((name, obj, obj.__doc__, ("Args",), True))
            continue
        sections = ("Args", "Attributes") if dataclasses.is_dataclass(obj) else ("Args",)
        cases.append((name, obj.__init__, obj.__doc__, sections, "__init__" in vars(obj)))
        for method_name, method in vars(obj).items():
            if method_name.startswith("_") or not inspect.isfunction(method):
                continue
            cases.append((f"{name}.{method_name}", method, method.__doc__, ("Args",), False))
    return cases


CASES = _cases()


@pytest.mark.parametrize(
    ("name", "function", "doc", "sections", "required"), CASES, ids=[c[0] for c in CASES]
)
def test_the_docstring_documents_each_parameter_of_the_signature(name, function, doc, sections, required):
    documented = documented_names(doc, sections)
    parameters = _parameters(function)
    if documented is None:
        if required and parameters:
            pytest.fail(f"{name}: no {' or '.join(sections)} section for the parameters {parameters}")
        return
    unknown = [n for n in documented if n not in _parameters(function, variadic=True)]
    undocumented = [p for p in parameters if p not in documented]
    repeated = sorted({n for n in documented if documented.count(n) > 1})
    assert (unknown, undocumented, repeated) == ([], [], []), (
        f"{name}: documented but not parameters {unknown}, parameters not documented {undocumented}, "
        f"documented twice {repeated}"
    )


def test_the_check_finds_a_stale_entry_and_a_missing_one() -> None:
    def stale(a: int, b: int) -> None:
        """Do it.

        Args:
            a: the first.
            c: a parameter that was renamed.
        """

    documented, parameters = documented_names(stale.__doc__), _parameters(stale)
    assert [n for n in documented if n not in parameters] == ["c"]
    assert [p for p in parameters if p not in documented] == ["b"]
