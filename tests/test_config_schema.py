"""The configs' schema (oldpf_td.experiments.config_schema): a wrong key or type fails at composition, with an
error naming the key, and every schema default is the value the YAML gives."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
from hydra import compose, initialize_config_dir
from hydra.errors import ConfigCompositionException
from omegaconf import OmegaConf

from oldpf_td.experiments.config_schema import (
    MOVED_KEYS,
    AdamConfig,
    AdamWConfig,
    BaselinesConfig,
    ConvergedPretrainConfig,
    FilterConfig,
    LabelsConfig,
    LgssmExperimentConfig,
    OnlineConfig,
    OnlineJobConfig,
    PaperPretrainConfig,
    ReproduceConfig,
    RuntimeConfig,
    StudyConfig,
    TrackingExperimentConfig,
    refuse_moved_overrides,
)

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


def _compose(name: str, overrides: list[str], configs: Path = CONFIGS):
    with initialize_config_dir(config_dir=str(configs), version_base="1.3"):
        return compose(name, overrides=overrides)


def _messages(error: BaseException) -> str:
    """The messages of ``error`` and of its causes, the way hydra prints them."""
    parts = []
    while error is not None:
        parts.append(str(error))
        error = error.__cause__
    return "\n".join(parts)


@pytest.mark.parametrize("name", ["online_tracking", "online_lgssm", "reproduce"])
def test_a_misspelt_key_fails_at_composition(name: str) -> None:
    with pytest.raises(ConfigCompositionException, match="window_lenght"):
        _compose(name, ["window_lenght=5"])


@pytest.mark.parametrize(
    ("override", "key"),
    [
        ("online.window_length=abc", "full_key: online.window_length"),
        ("filter.num_blocks=two", "full_key: filter.num_blocks"),
        ("online.labels.assimilate=maybe", "full_key: online.labels.assimilate"),
        ("pretrain.epochs=1.5", "full_key: pretrain.epochs"),
        ("experiment.d=ten", "full_key: experiment.d"),
    ],
)
def test_a_wrong_type_fails_at_composition(override: str, key: str) -> None:
    with pytest.raises(ConfigCompositionException) as caught:
        _compose("online_lgssm", [override])
    assert key in _messages(caught.value)


def test_a_misspelt_key_in_a_yaml_file_fails_at_composition(tmp_path: Path) -> None:
    configs = tmp_path / "configs"
    shutil.copytree(CONFIGS, configs)
    online = configs / "online" / "default.yaml"
    online.write_text(online.read_text().replace("window_length: 10", "window_lenght: 10"))
    with pytest.raises(ConfigCompositionException) as caught:
        _compose("online_tracking", [], configs)
    assert "window_lenght" in _messages(caught.value)


def _agree(schema: Any, yaml: Any, path: str = "") -> list[str]:
    """The dotted keys where a schema default (``???``: none) differs from the YAML's value."""
    if isinstance(schema, dict):
        return [m for key, value in schema.items() for m in _agree(value, yaml[key], f"{path}{key}.")]
    return [] if schema == "???" or schema == yaml else [f"{path[:-1]}: schema {schema!r}, YAML {yaml!r}"]


def _defaults(node: type) -> dict:
    return OmegaConf.to_container(OmegaConf.structured(node))


def _yaml(*parts: str) -> dict:
    loaded = OmegaConf.merge(*(OmegaConf.load(CONFIGS / part) for part in parts))
    return {k: v for k, v in OmegaConf.to_container(loaded).items() if k != "defaults"}


@pytest.mark.parametrize(
    ("node", "files"),
    [
        (FilterConfig, ["filter/nf.yaml"]),
        (LgssmExperimentConfig, ["experiment/lgssm.yaml"]),
        (TrackingExperimentConfig, ["experiment/tracking.yaml"]),
        (AdamConfig, ["optimizer/adam.yaml"]),
        (AdamWConfig, ["optimizer/adamw.yaml"]),
        (PaperPretrainConfig, ["pretrain/paper.yaml"]),
        (ConvergedPretrainConfig, ["pretrain/paper.yaml", "pretrain/converged.yaml"]),
        (BaselinesConfig, ["baselines/default.yaml"]),
        (OnlineConfig, ["online/default.yaml"]),
        (StudyConfig, ["study/none.yaml"]),
        (RuntimeConfig, ["runtime/default.yaml"]),
    ],
)
def test_a_group_schema_has_the_keys_and_defaults_of_its_yaml(node: type, files: list[str]) -> None:
    defaults, yaml = _defaults(node), _yaml(*files)
    assert sorted(defaults) == sorted(yaml)
    assert _agree(defaults, yaml) == []


def test_the_run_schema_defaults_are_the_composed_yaml() -> None:
    # online_lgssm: the groups' own values (online_tracking's setup=sensor changes some on purpose)
    defaults = _defaults(OnlineJobConfig)
    composed = OmegaConf.to_container(_compose("online_lgssm", []))
    assert sorted(defaults) == sorted(composed)
    assert _agree(defaults, composed) == []
    # reproduce's own keys (its shared ones are reproduce.yaml's choices: progress, record_nonfinite)
    own = {k: v for k, v in _defaults(ReproduceConfig).items() if k not in defaults}
    assert _agree(own, OmegaConf.to_container(_compose("reproduce", []))) == []


def test_labels_assimilate_is_off_by_default() -> None:
    assert LabelsConfig().assimilate is False
    for name in ("online_tracking", "online_lgssm", "reproduce"):
        assert _compose(name, []).online.labels.assimilate is False


def test_the_groups_are_sections_of_the_run_config() -> None:
    cfg = _compose(
        "online_tracking", ["online.window_length=20", "runtime.threads=2", "study.anchor_rate=0.1"]
    )
    assert (cfg.online.window_length, cfg.runtime.threads, cfg.study.anchor_rate) == (20, 2, 0.1)
    assert not set(MOVED_KEYS) & set(cfg), "a moved key is still at the top level"
    assert len(cfg) <= 16, sorted(cfg)


@pytest.mark.parametrize("old", sorted(MOVED_KEYS))
def test_an_old_top_level_override_is_refused_naming_the_new_key(old: str) -> None:
    new = MOVED_KEYS[old]
    with pytest.raises(ValueError, match=f"the key moved to {re.escape(new)}; write {re.escape(new)}=1"):
        refuse_moved_overrides([f"{old}=1"])
    section, _, key = new.partition(".")
    assert key in _defaults({"online": OnlineConfig, "study": StudyConfig, "runtime": RuntimeConfig}[section])
    with pytest.raises(ConfigCompositionException):  # and hydra alone refuses it too
        _compose("online_lgssm", [f"{old}=1"])


def test_a_nested_old_override_names_the_nested_new_key() -> None:
    with pytest.raises(ValueError, match=r"write study\.replay\.weight=0\.5"):
        refuse_moved_overrides(["seed=1", "+replay.weight=0.5"])
    refuse_moved_overrides(["online.gate.enabled=true", "setup=sensor", "-m"])  # new keys pass


def test_the_main_job_refuses_an_old_override_before_it_starts() -> None:
    script = CONFIGS.parent / "examples" / "online_tracking.py"
    run = subprocess.run([sys.executable, str(script), "window_length=20"], capture_output=True, text=True)
    assert run.returncode != 0
    assert "the key moved to online.window_length; write online.window_length=20" in run.stderr
