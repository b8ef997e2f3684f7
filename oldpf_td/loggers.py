"""Loggers for the training loops: torchrl's, with a wandb that never blocks a run.

:func:`make_logger` returns a torchrl logger (``log_scalar``, ``log_hparams``)
of the requested kind. For wandb it decides the mode up front: online only
when credentials exist and ``WANDB_MODE`` does not say otherwise; else offline
(files under the run folder), announced once. If wandb cannot start at all,
the run falls back to CSV and says so once, instead of failing.
"""

from __future__ import annotations

import netrc
import os
import warnings
from pathlib import Path
from typing import Any

__all__ = ["LOGGER_KINDS", "close_logger", "make_logger", "wandb_mode"]

LOGGER_KINDS = ("wandb", "csv", "tensorboard", "none")


def _has_wandb_credentials() -> bool:
    if os.environ.get("WANDB_API_KEY"):
        return True
    try:
        return netrc.netrc().authenticators("api.wandb.ai") is not None
    except (FileNotFoundError, netrc.NetrcParseError, OSError):
        return False


def wandb_mode() -> str:
    """``"online"`` when credentials exist and ``WANDB_MODE`` allows it, else ``"offline"``.

    >>> wandb_mode() in ("online", "offline")
    True
    """
    requested = os.environ.get("WANDB_MODE", "").lower()
    if requested in ("offline", "disabled", "dryrun"):
        return "offline"
    return "online" if _has_wandb_credentials() else "offline"


def make_logger(
    kind: str,
    experiment_name: str,
    log_dir: str | Path,
    config: dict[str, Any] | None = None,
    project: str = "oldpf_td",
):
    """A torchrl logger of ``kind`` (one of :data:`LOGGER_KINDS`), or ``None`` for ``"none"``.

    Args:
        kind: ``wandb``, ``csv``, ``tensorboard`` or ``none``.
        experiment_name: the run's name.
        log_dir: folder for the logger's files.
        config: hyper-parameters to record (e.g. the resolved hydra config).
        project: the wandb project.

    >>> import tempfile
    >>> logger = make_logger("csv", "demo", tempfile.mkdtemp())
    >>> logger.log_scalar("x", 1.0, step=0)
    """
    if kind not in LOGGER_KINDS:
        raise ValueError(f"unknown logger {kind!r}; known: {list(LOGGER_KINDS)}")
    log_dir = Path(log_dir)
    log_dir.mkdir(parents=True, exist_ok=True)
    if kind == "none":
        return None
    if kind == "wandb":
        logger = _wandb_logger(experiment_name, log_dir, config, project)
        if logger is not None:
            return logger
        kind = "csv"
    if kind == "csv":
        from torchrl.record.loggers.csv import CSVLogger

        logger = CSVLogger(exp_name=experiment_name, log_dir=str(log_dir))
    else:
        from torchrl.record.loggers.tensorboard import TensorboardLogger

        try:
            logger = TensorboardLogger(exp_name=experiment_name, log_dir=str(log_dir))
        except ImportError as err:
            raise ImportError("the tensorboard logger needs `pip install oldpf_td[tensorboard]`") from err
    if config:
        logger.log_hparams(_flat(config))
    return logger


def _wandb_logger(experiment_name: str, log_dir: Path, config: dict[str, Any] | None, project: str):
    mode = wandb_mode()
    if mode == "offline":
        print(f"wandb: no credentials or WANDB_MODE=offline; logging offline under {log_dir}")
        os.environ.setdefault("WANDB_MODE", "offline")
    try:
        from torchrl.record.loggers.wandb import WandbLogger

        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)
            return WandbLogger(
                exp_name=experiment_name,
                offline=mode == "offline",
                save_dir=str(log_dir),
                project=project,
                config=config or {},
                log_env_packages=False,
                settings={"init_timeout": 30, "silent": True},
            )
    except Exception as err:  # wandb unavailable: never fail the run for logging
        print(f"wandb unavailable ({type(err).__name__}: {err}); logging to CSV under {log_dir} instead")
        return None


def _flat(config: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    flat: dict[str, Any] = {}
    for key, value in config.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            flat.update(_flat(value, f"{name}."))
        else:
            flat[name] = value if isinstance(value, int | float | str | bool) else str(value)
    return flat


def close_logger(logger) -> None:
    """Finish a logger's run (wandb needs it to flush its files)."""
    experiment = getattr(logger, "experiment", None)
    finish = getattr(experiment, "finish", None)
    if callable(finish):
        finish()
