"""The package's public face: every exported name resolves to the object of its defining module."""

from __future__ import annotations

import importlib

import pytest

import oldpf_td
from oldpf_td import _EXPORTS


@pytest.mark.parametrize("name", sorted(_EXPORTS))
def test_each_exported_name_is_its_modules_object_and_documented(name):
    obj = getattr(oldpf_td, name)
    assert obj is getattr(importlib.import_module(_EXPORTS[name]), name)
    assert (obj.__doc__ or "").strip(), f"{name} has no docstring"


def test_the_public_names_are_listed_and_an_unknown_one_is_refused():
    assert sorted(oldpf_td.__all__) == sorted(_EXPORTS) == dir(oldpf_td)
    with pytest.raises(AttributeError, match="has no attribute 'Filter'"):
        oldpf_td.Filter  # noqa: B018
