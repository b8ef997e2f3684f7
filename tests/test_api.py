"""The package's public face: every exported name resolves to the object of its defining module,
and the online loop stands without the research add-ons."""

from __future__ import annotations

import importlib
import os
import subprocess
import sys
from pathlib import Path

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


def _callables_taking_both_dimensions():
    """Every function and class (its ``__init__``) in ``oldpf_td`` with ``state_dim`` and ``obs_dim``."""
    import inspect
    import pkgutil

    found = {}
    for info in pkgutil.walk_packages(oldpf_td.__path__, "oldpf_td."):
        module = importlib.import_module(info.name)
        for name, obj in vars(module).items():
            if getattr(obj, "__module__", None) != info.name or not callable(obj):
                continue
            try:
                parameters = list(inspect.signature(obj).parameters)
            except (TypeError, ValueError):
                continue
            if {"state_dim", "obs_dim"} <= set(parameters):
                found[f"{info.name}.{name}"] = parameters
    return found


def test_state_dim_comes_before_obs_dim_everywhere():
    found = _callables_taking_both_dimensions()
    assert {"oldpf_td.modules.measurement.GaussianMeasurement", "oldpf_td.modules.nfdpf.nf_dpf"} <= set(found)
    flipped = [name for name, p in found.items() if p.index("state_dim") > p.index("obs_dim")]
    assert not flipped, f"obs_dim before state_dim in {flipped}"



def test_the_online_loop_imports_nothing_from_the_add_ons():
    """``oldpf_td.online`` and what it imports load no module of ``oldpf_td.addons`` (a fresh
    interpreter, so no other test's imports count); the add-ons plug in instead."""
    root = str(Path(oldpf_td.__file__).resolve().parents[1])
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([root, os.environ.get("PYTHONPATH", "")])}
    code = "import sys, oldpf_td.online; print([m for m in sys.modules if m.startswith('oldpf_td.addons')])"
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"
