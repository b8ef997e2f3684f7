"""The house's layers: the library imports nothing from the experiments, and no module imports
itself back through others (every ``import`` counted, those inside functions too)."""

from __future__ import annotations

import ast
import importlib
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "oldpf_td"
EXPERIMENTS = "oldpf_td.experiments"


def _module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports(path: Path) -> set[str]:
    """Every ``oldpf_td`` module that ``path`` imports, at any depth of its code."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            found.add(node.module)
    return {name for name in found if name == "oldpf_td" or name.startswith("oldpf_td.")}


MODULES = {_module_name(path): path for path in sorted(PACKAGE.rglob("*.py"))}
LIBRARY = sorted(name for name in MODULES if not name.startswith(EXPERIMENTS))


def test_the_split_is_what_the_layout_says() -> None:
    assert "oldpf_td.online" in LIBRARY and "oldpf_td.modules.filter" in LIBRARY
    assert "oldpf_td.experiments.runner" in MODULES and "oldpf_td.experiments.runner" not in LIBRARY


@pytest.mark.parametrize("module", LIBRARY)
def test_the_library_imports_nothing_from_the_experiments(module: str) -> None:
    wrong = sorted(name for name in _imports(MODULES[module]) if name.startswith(EXPERIMENTS))
    assert not wrong, f"{module} imports {wrong}"


@pytest.mark.parametrize("package", ["oldpf_td", "oldpf_td.addons"])
def test_the_library_exports_nothing_from_the_experiments(package: str) -> None:
    exports = importlib.import_module(package)._EXPORTS
    wrong = sorted(name for name, module in exports.items() if module.startswith(EXPERIMENTS))
    assert not wrong, f"{package} re-exports {wrong} from the experiments"


def test_the_filter_parts_import_no_data_but_labels_and_references() -> None:
    allowed = {"oldpf_td.data.labels", "oldpf_td.data.point_mass"}
    for module in (name for name in LIBRARY if name.startswith("oldpf_td.modules.")):
        data = {name for name in _imports(MODULES[module]) if name.startswith("oldpf_td.data")}
        assert data <= allowed, f"{module} imports {sorted(data - allowed)}"


def _cycle() -> list[str] | None:
    graph = {name: sorted(_imports(path) & set(MODULES)) for name, path in MODULES.items()}
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(name: str) -> list[str] | None:
        state[name] = 1
        stack.append(name)
        for target in graph[name]:
            if state.get(target) == 1:
                return [*stack[stack.index(target) :], target]
            if target not in state and (found := visit(target)):
                return found
        stack.pop()
        state[name] = 2
        return None

    for name in graph:
        if name not in state and (found := visit(name)):
            return found
    return None


def test_no_import_cycle() -> None:
    assert _cycle() is None, " -> ".join(_cycle() or [])


def test_the_cycle_check_finds_a_cycle(monkeypatch: pytest.MonkeyPatch) -> None:
    """The check itself can fail: a planted edge back from the filter's parts is a cycle."""
    real = _imports

    def planted(path: Path) -> set[str]:
        extra = {"oldpf_td.online"} if path == MODULES["oldpf_td.modules.filter"] else set()
        return real(path) | extra

    monkeypatch.setitem(globals(), "_imports", planted)
    assert "oldpf_td.modules.filter" in (_cycle() or [])
