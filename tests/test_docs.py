"""The docs site's pages: every python block of a page in the navigation runs as written, the
home page's quickstart is the README's, and the API page lists every public name."""

from __future__ import annotations

import importlib
import os
import re

import pytest
import torch
from docblocks import README, docs_dir, nav_pages, python_blocks, run_blocks

import oldpf_td

DOCS = docs_dir()
PAGES = nav_pages()
PAGES_WITH_CODE = [page for page in PAGES if python_blocks(DOCS / page)]


def test_the_navigation_lists_pages_that_exist_and_some_have_code() -> None:
    assert [page for page in PAGES if not (DOCS / page).is_file()] == []
    assert {"index.md", "concepts.md", "custom-dpf.md", "live-streams.md"} <= set(PAGES_WITH_CODE)


@pytest.mark.parametrize("page", PAGES_WITH_CODE)
def test_the_python_blocks_of_a_page_run(page: str, tmp_path, monkeypatch) -> None:
    monkeypatch.chdir(tmp_path)  # a block that writes a relative path writes here
    environment = dict(os.environ)
    torch.manual_seed(0)
    try:
        run_blocks(python_blocks(DOCS / page))
    finally:  # a block may set variables (WANDB_MODE): none leaks into the other tests
        os.environ.clear()
        os.environ.update(environment)


def test_the_home_page_quickstart_is_the_readme_quickstart() -> None:
    home = [b.code for b in python_blocks(DOCS / "index.md", under="## Quickstart")]
    assert home == [b.code for b in python_blocks(README, under="## Quickstart")]


def test_the_api_page_documents_every_public_name() -> None:
    entries = set(re.findall(r"^::: (\S+)$", (DOCS / "api.md").read_text(), re.MULTILINE))
    modules = {"oldpf_td.objectives", "oldpf_td.methods"}  # documented whole: their __all__
    assert modules <= entries
    in_modules = {name for module in modules for name in importlib.import_module(module).__all__}
    experiments = importlib.import_module("oldpf_td.experiments")
    missing = [
        f"{getattr(package, name).__module__}.{name}"
        for package in (oldpf_td, experiments)
        for name in package.__all__
        if name not in in_modules and f"{getattr(package, name).__module__}.{name}" not in entries
    ]
    assert missing == []
