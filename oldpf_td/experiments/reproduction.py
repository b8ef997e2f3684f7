"""The paper's Tables I-II and Figures 1-2 for many seeds, with optimal references.

Each *setting* (``lgssm2``, ``lgssm5``, ``lgssm10``, ``tracking``) runs all its
seeds as one ensemble of independent filters in a single vectorised pass
(:func:`oldpf_td.experiments.runner.run_experiment` with ``seeds``), next to an optimal
reference that knows the true online model: the Kalman filter for the linear
Gaussian model, and a bootstrap particle filter with the true tracking model
and many particles.

Statistics follow the paper: the *pooled* mean ± std over all seeds and steps
(what its tables report), plus the mean ± std across seeds of each seed's
pooled RMSE, and per-step means over seeds with a 95% t-interval for figures.

``benchmarks/reproduce.py -m`` runs each setting as its own hydra job (the ``setting`` key),
which saves its result (:func:`save_result`); :class:`CollectResults`, a hydra callback, then
gathers them into the sweep folder (:func:`collect`) as a single run writes its own.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path
from typing import Any

import torch
from hydra.experimental.callback import Callback
from omegaconf import DictConfig, OmegaConf

from oldpf_td.experiments.baselines import constant_errors, optimal_reference_errors
from oldpf_td.experiments.config_schema import (
    typed_experiment,  # (importing it registers the configs' schema)
)
from oldpf_td.experiments.registry import experiment_data
from oldpf_td.experiments.reporting import member_last_over_lowest, member_pretraining_summary
from oldpf_td.experiments.runner import check_obs_norm_supported, run_experiment

__all__ = [
    "SETTINGS",
    "SETTING_FILTERS",
    "SETTING_METHODS",
    "SETTING_OVERRIDES",
    "CollectResults",
    "check_settings",
    "collect",
    "expected_cost",
    "load_results",
    "longest_first",
    "optimal_reference_errors",
    "plot_setting",
    "reference_inflation",
    "run_setting",
    "save_errors",
    "save_result",
    "seed_statistics",
    "setting_summary",
    "t_quantile_975",
    "write_outputs",
    "write_tables",
]

#: setting name -> (experiment name, state dimension or None, learning rate of the published code)
SETTINGS: dict[str, tuple[str, int | None, float]] = {
    "lgssm2": ("lgssm", 2, 0.002),
    "lgssm5": ("lgssm", 5, 0.002),
    "lgssm10": ("lgssm", 10, 0.002),
    "tracking": ("tracking", None, 0.005),
    "tracking_known": ("tracking", None, 0.005),
    "tracking_kinematic": ("tracking", None, 0.005),
    "lgssm2_known": ("lgssm", 2, 0.002),
    "lgssm5_known": ("lgssm", 5, 0.002),
    "lgssm10_known": ("lgssm", 10, 0.002),
}

#: Filter overrides of a setting (neither is in the paper): ``tracking_known`` gives the tracking
#: filter the true measurement form, with the sensor position, gain and path-loss exponent learned;
#: ``tracking_kinematic`` also the true kinematic form, with the turn constant learned (a bootstrap
#: filter, no networks); ``lgssm<d>_known`` the linear Gaussian form, with ``A`` and ``C`` learned
#: and the locally optimal proposal (no networks).
_KNOWN_FORMS = {"measurement": "known", "dynamics": "known"}
SETTING_FILTERS: dict[str, dict[str, Any]] = {
    "tracking_known": {"measurement": "known"},
    "tracking_kinematic": _KNOWN_FORMS,
    **{f"lgssm{d}_known": _KNOWN_FORMS for d in (2, 5, 10)},
}

#: Methods a setting runs besides ``methods``: the ``*_starts`` ones need the learned turn constant.
SETTING_METHODS: dict[str, list[str]] = {"tracking_kinematic": ["ol_dpf_starts", "oracle_starts"]}

#: Top-level overrides of a setting. The known-form settings learn constants in physical
#: units (the turn ``a``, +5 -> -5; the emission ``C``, 0.5 I -> 10 I in the ``paper`` variant):
#: Adam moves a parameter by about its learning rate per step, so at the published rates
#: (0.005, 0.002) 500 windows move it by 2.5 or 1 at most; every online method of these settings
#: uses 0.05 instead.
SETTING_OVERRIDES: dict[str, dict[str, Any]] = {
    setting: {"online": {"lr": 0.05}}
    for setting in ("tracking_kinematic", "lgssm2_known", "lgssm5_known", "lgssm10_known")
}


def t_quantile_975(df: int) -> float:
    """The 0.975 quantile of Student's t with ``df`` degrees of freedom.

    A Cornish-Fisher expansion around the normal quantile; error below 0.003 for ``df >= 10``.

    >>> round(t_quantile_975(49), 3)
    2.01
    """
    z = 1.959963984540054
    return z + (z**3 + z) / (4 * df) + (5 * z**5 + 16 * z**3 + 3 * z) / (96 * df**2)


def seed_statistics(errors: torch.Tensor) -> dict[str, float]:
    """Pooled mean ± std over all (seed, step) errors; mean ± std and median of the seeds' pooled means.

    >>> s = seed_statistics(torch.tensor([[1.0, 1.0], [3.0, 3.0], [8.0, 8.0]]))
    >>> s["pooled_mean"], s["seed_mean"], s["seed_median"]
    (4.0, 4.0, 3.0)
    """
    per_seed = errors.mean(1)
    return {
        "pooled_mean": errors.mean().item(),
        "pooled_std": errors.std().item() if errors.numel() > 1 else 0.0,
        "seed_mean": per_seed.mean().item(),
        "seed_std": per_seed.std().item() if per_seed.numel() > 1 else 0.0,
        "seed_median": per_seed.median().item(),
        "final_mean": errors[:, -1000:].mean().item(),
    }


def expected_cost(setting: str) -> tuple[int, int]:
    """A sort key ranking settings by their cost, for scheduling them longest first.

    Measured on the `code` protocol (one core each, idle machine): tracking 1,197 s (its
    10,000-particle reference included), then the LGSSM by dimension: 751, 600, 482 s for
    d = 10, 5, 2.

    >>> sorted(["lgssm2", "tracking", "lgssm10", "lgssm5"], key=expected_cost, reverse=True)
    ['tracking', 'lgssm10', 'lgssm5', 'lgssm2']
    """
    name, d, _ = SETTINGS[setting]
    return (1 if name == "tracking" else 0, d or 0)


def longest_first(settings: list[str]) -> str:
    """The settings as one hydra sweep value (comma-separated), longest first by :func:`expected_cost`.

    ``configs/reproduce.yaml`` sweeps ``setting`` over ``${longest_first:${settings}}``, so that a
    launcher with fewer workers than settings starts the long one first.

    >>> longest_first(["lgssm2", "tracking", "lgssm10"])
    'tracking,lgssm10,lgssm2'
    >>> longest_first(["lgssm3"])  # doctest: +ELLIPSIS
    Traceback (most recent call last):
        ...
    ValueError: unknown settings ['lgssm3']; known: ['lgssm2', ...]
    """
    _check_known(list(settings))
    return ",".join(sorted(settings, key=expected_cost, reverse=True))


if not OmegaConf.has_resolver("longest_first"):
    OmegaConf.register_new_resolver("longest_first", longest_first)


def _check_known(settings: list[str]) -> None:
    unknown = [s for s in settings if s not in SETTINGS]
    if unknown:
        raise ValueError(f"unknown settings {unknown}; known: {list(SETTINGS)}")


def check_settings(base: DictConfig) -> None:
    """Refuse, before anything runs, settings the run could not finish.

    >>> bad = OmegaConf.create({"settings": ["lgssm2", "tracking"], "study": {"obs_norm": True}})
    >>> check_settings(bad)  # doctest: +ELLIPSIS
    Traceback (most recent call last):
        ...
    ValueError: setting 'tracking': study.obs_norm supports the lgssm experiment only, ...
    """
    _check_known(list(base.settings))
    if base.study.obs_norm:
        for setting in base.settings:
            try:
                check_obs_norm_supported(SETTINGS[setting][0])
            except ValueError as error:
                raise ValueError(
                    f"setting {setting!r}: {error}; drop it or set study.obs_norm=false"
                ) from None


def setting_config(base: DictConfig, setting: str) -> DictConfig:
    """The experiment config one setting of a reproduction runs: ``base`` (a ``reproduce``
    config) with the setting's experiment, learning rate, filter, methods and overrides, and
    the seeds ``first_seed .. first_seed + num_seeds - 1``.

    >>> base = OmegaConf.create({"variant": "paper", "optimizer": {"lr": 1.0}, "filter": {},
    ...                          "methods": ["pretrained"], "first_seed": 3, "num_seeds": 2})
    >>> cfg = setting_config(base, "lgssm5")
    >>> cfg.experiment.d, cfg.optimizer.lr, list(cfg.seeds)
    (5, 0.002, [3, 4])
    >>> setting_config(base, "lgssm3")  # doctest: +ELLIPSIS
    Traceback (most recent call last):
        ...
    KeyError: "unknown setting 'lgssm3'; known: ['lgssm2', ...]"
    """
    if setting not in SETTINGS:
        raise KeyError(f"unknown setting {setting!r}; known: {list(SETTINGS)}")
    name, d, lr = SETTINGS[setting]
    experiment = {"name": name, "variant": base.variant, "lr": lr}
    if d is not None:
        experiment["d"] = d
    cfg = OmegaConf.to_container(base, resolve=True)
    cfg["experiment"] = OmegaConf.to_container(typed_experiment(experiment))
    cfg["optimizer"]["lr"] = lr
    cfg["filter"].update(SETTING_FILTERS.get(setting, {}))
    cfg["methods"] = [
        *cfg["methods"],
        *(m for m in SETTING_METHODS.get(setting, []) if m not in cfg["methods"]),
    ]
    cfg = OmegaConf.merge(OmegaConf.create(cfg), SETTING_OVERRIDES.get(setting, {}))
    cfg.seeds = list(range(base.first_seed, base.first_seed + base.num_seeds))
    return cfg


def reference_inflation(reference: Any, variant: str) -> float:
    """The tracking reference's process-noise inflation: one number, or one per variant.

    >>> reference_inflation(OmegaConf.create({"noise_inflation": {"code": 10.0, "paper": 1.0}}), "paper")
    1.0
    """
    inflation = reference.noise_inflation
    if isinstance(inflation, (int, float)):
        return float(inflation)
    if variant not in inflation:
        raise KeyError(f"reference.noise_inflation has no entry for variant {variant!r}")
    return float(inflation[variant])


def run_setting(base: DictConfig, setting: str) -> dict[str, Any]:
    """All methods of one setting for all seeds (one vectorised pass each), plus the reference."""
    cfg = setting_config(base, setting)
    results = run_experiment(cfg)
    data = experiment_data(cfg, cfg.seeds)
    # The reference's draws depend only on its own inputs, not on what ran before it.
    torch.manual_seed(base.first_seed)
    reference = optimal_reference_errors(
        data, cfg.variant, base.reference.particles, reference_inflation(base.reference, cfg.variant)
    )
    out: dict[str, Any] = {"setting": setting, "methods": {}, "reference": reference}
    out["baselines"] = constant_errors(data)
    first = next(iter(results.values()))
    out["pretrain_losses"] = first["pretrain_losses"]
    out["pretrain_member_losses"] = first["pretrain_member_losses"]
    for method, r in results.items():
        if "stopped" in r:
            out["methods"][method] = {"stopped": r["stopped"]}
        else:
            out["methods"][method] = {
                "errors": r["errors"],
                "wall_time": r["wall_time"],
                "ess": r["ess"],
                "log_evidence": r["log_evidence"],
                "window_elbo": seed_window_elbo(r["window_evidence"], r["errors"].shape[0]),
            }
    out["seeds"] = list(cfg.seeds)
    return out


def seed_window_elbo(window_evidence: torch.Tensor, num_seeds: int) -> torch.Tensor | None:
    """Each seed's mean online ELBO per window (its filter's log-evidence estimate of the window,
    with the parameters it had then), ``(num_seeds,)``; ``None`` where the rows are not one
    per seed.

    >>> seed_window_elbo(torch.tensor([[1.0, 3.0], [-2.0, float("nan")]]), 2).tolist()
    [2.0, -2.0]
    >>> seed_window_elbo(torch.zeros(4, 3), 2) is None
    True
    """
    if window_evidence.shape[0] != num_seeds:
        return None
    return window_evidence.nanmean(-1)


_COLUMNS = ("pooled_mean", "pooled_std", "seed_mean", "seed_std", "seed_median", "final_mean")


def _table_rows(settings: list[dict[str, Any]]) -> list[dict[str, Any]]:
    rows = []
    for s in settings:
        ref = seed_statistics(s["reference"])
        rows.append({"setting": s["setting"], "method": "optimal reference", **ref, "ratio": 1.0})
        for name, errors in s.get("baselines", {}).items():
            stats = seed_statistics(errors)
            ratio = stats["pooled_mean"] / ref["pooled_mean"]
            rows.append({"setting": s["setting"], "method": name, **stats, "ratio": ratio})
        for method, r in s["methods"].items():
            row: dict[str, Any] = {"setting": s["setting"], "method": method}
            if "stopped" in r:
                row["stopped"] = r["stopped"]
            else:
                stats = seed_statistics(r["errors"])
                row.update(stats, ratio=stats["pooled_mean"] / ref["pooled_mean"], wall=r["wall_time"])
            rows.append(row)
    return rows


def _markdown_row(row: dict[str, Any]) -> str:
    head = f"| {row['setting']} | {row['method']} |"
    if "stopped" in row:
        return f"{head} stopped: {row['stopped']} | | | | | |"
    wall = row.get("wall")
    return (
        f"{head} {row['pooled_mean']:.3f} ± {row['pooled_std']:.3f} | "
        f"{row['seed_mean']:.3f} ± {row['seed_std']:.3f} | {row['seed_median']:.3f} | "
        f"{row['final_mean']:.3f} | {row['ratio']:.2f} | {'' if wall is None else f'{wall:.0f}'} |"
    )


def write_tables(settings: list[dict[str, Any]], out_dir: Path, variant: str) -> str:
    """Markdown and CSV tables of every setting, and each seed's pooled RMSE; returns the markdown.

    Writes ``table_<variant>.md``, ``table_<variant>.csv`` and ``seeds_<variant>.csv``
    (one row per setting, method and seed). A method stopped by a non-finite
    value gets a row saying where.
    """
    rows = _table_rows(settings)
    lines = [
        f"Variant `{variant}`. Pooled: mean ± std over all seeds and steps (the paper's tables); "
        "across seeds: mean ± std and median of each seed's pooled RMSE; ratio: pooled mean / reference's.",
        "",
        "| setting | method | pooled RMSE | across seeds | median seed | final-1000 | ratio to optimal "
        "| wall time (s) |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
        *(_markdown_row(row) for row in rows),
    ]
    markdown = "\n".join(lines)
    (out_dir / f"table_{variant}.md").write_text(markdown + "\n")
    fields = ["setting", "method", *_COLUMNS, "ratio", "wall", "stopped"]
    with open(out_dir / f"table_{variant}.csv", "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=fields, restval="")
        writer.writeheader()
        writer.writerows(rows)
    _write_seed_table(settings, out_dir / f"seeds_{variant}.csv")
    return markdown


def _write_seed_table(settings: list[dict[str, Any]], path: Path) -> None:
    """One row per setting, method and seed; ``pretrain_last_over_lowest`` is the seed's
    last pre-training loss over its lowest (blank for the reference, which is not trained) and
    ``window_elbo`` its mean online ELBO per window (:func:`seed_window_elbo`; for a method of
    several starts, that of the candidate followed in each window; blank for the reference)."""
    with open(path, "w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(
            [
                "setting",
                "method",
                "seed",
                "pooled_rmse",
                "final_rmse",
                "pretrain_last_over_lowest",
                "window_elbo",
            ]
        )
        for s in settings:
            growth = member_last_over_lowest(s.get("pretrain_member_losses", []))
            methods = {"optimal reference": {"errors": s["reference"]}, **s["methods"]}
            for method, r in methods.items():
                if "errors" not in r:
                    continue
                seeds = s.get("seeds", range(r["errors"].shape[0]))
                trained = method != "optimal reference" and bool(growth)
                elbo = r.get("window_elbo")
                for i, (seed, row) in enumerate(zip(seeds, r["errors"], strict=True)):
                    pooled, final = row.mean().item(), row[-1000:].mean().item()
                    writer.writerow(
                        [
                            s["setting"],
                            method,
                            seed,
                            pooled,
                            final,
                            growth[i] if trained else "",
                            "" if elbo is None else elbo[i].item(),
                        ]
                    )


def plot_setting(result: dict[str, Any], path: Path, every: int = 25, title: str = "") -> None:
    """Per-step mean over seeds with a 95% t-interval, every ``every`` steps; the reference as a line."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 3.5))
    for method, r in result["methods"].items():
        if "errors" not in r:
            continue
        errors = r["errors"][:, every - 1 :: every]
        seeds = errors.shape[0]
        mean = errors.mean(0)
        steps = (torch.arange(errors.shape[1]) + 1) * every
        ax.plot(steps.numpy(), mean.numpy(), label=method, linewidth=1)
        if seeds > 1:
            half = t_quantile_975(seeds - 1) * errors.std(0) / math.sqrt(seeds)
            ax.fill_between(steps.numpy(), (mean - half).numpy(), (mean + half).numpy(), alpha=0.25)
    reference = result["reference"].mean().item()
    ax.axhline(reference, color="black", linestyle="--", linewidth=1, label="optimal reference")
    ax.set_yscale("log")
    ax.set_xlabel("time step")
    ax.set_ylabel("RMSE")
    ax.set_title(title)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def setting_summary(result: dict[str, Any], epochs: int) -> str:
    """Two lines on one setting's run: its time and pre-training loss per epoch, and each seed's
    pre-training (:func:`~oldpf_td.experiments.reporting.member_pretraining_summary`).

    >>> result = {"setting": "lgssm2", "seconds": 12.3, "pretrain_losses": [4.0, 2.0, 3.0, 1.0],
    ...           "pretrain_member_losses": [[2.0, 1.0], [1.0, 0.5], [2.0, 0.5], [0.5, 0.5]], "seeds": [0, 1]}
    >>> print(setting_summary(result, epochs=2))
    lgssm2: 12 s; pre-training loss per epoch (sum over members) 3, 2
    lgssm2: pre-training, share of the fall given back per seed: median 0.00; above 0.5 on 0 of 2 seeds
    """
    name = result["setting"]
    losses = torch.tensor(result["pretrain_losses"])
    per_epoch = losses.reshape(epochs, -1).mean(1) if len(losses) else losses
    return (
        f"{name}: {result['seconds']:.0f} s; pre-training loss per epoch (sum over members) "
        + ", ".join(f"{v:.4g}" for v in per_epoch.tolist())
        + f"\n{name}: {member_pretraining_summary(result['pretrain_member_losses'], result['seeds'])}"
    )


def save_errors(results: list[dict[str, Any]], path: Path) -> None:
    """Every setting's seeds, reference errors, pre-training losses and each method's per-step
    errors (``None`` for a stopped method), keyed by setting, in one ``torch.save`` file."""
    torch.save(
        {
            r["setting"]: {
                "seeds": r["seeds"],
                "reference": r["reference"],
                "pretrain_losses": r["pretrain_losses"],
                "pretrain_member_losses": r["pretrain_member_losses"],
                **{m: v.get("errors") for m, v in r["methods"].items()},
            }
            for r in results
        },
        path,
    )


def write_outputs(results: list[dict[str, Any]], out_dir: Path, cfg: DictConfig) -> str:
    """What a reproduction writes for its settings' results, into ``out_dir``: one
    ``fig_<setting>_<variant>.png`` per setting, the tables of :func:`write_tables` and
    ``errors_<variant>.pt`` (:func:`save_errors`); returns the markdown table."""
    for result in results:
        name = result["setting"]
        plot_setting(result, out_dir / f"fig_{name}_{cfg.variant}.png", title=f"{name} ({cfg.variant})")
    markdown = write_tables(results, out_dir, cfg.variant)
    save_errors(results, out_dir / f"errors_{cfg.variant}.pt")
    return markdown


def save_result(result: dict[str, Any], job_dir: Path) -> Path:
    """Save one setting's result (:func:`run_setting`, plus its ``seconds``) as
    ``result_<setting>.pt`` in a job's folder, for :func:`collect`; returns the file."""
    path = job_dir / f"result_{result['setting']}.pt"
    torch.save(result, path)
    return path


def load_results(sweep_dir: Path, settings: list[str]) -> list[dict[str, Any]]:
    """The results the jobs of a sweep saved (``<job folder>/result_<setting>.pt``), in the
    order of ``settings``.

    Raises:
        FileNotFoundError: a setting has no result in the sweep folder (its job failed, or the
            sweep did not run it).
        ValueError: a setting has results in several job folders (a sweep over more than the
            settings), or a job ran a setting that is not in ``settings``.
    """
    found: dict[str, list[Path]] = {}
    for path in sorted(Path(sweep_dir).glob("*/result_*.pt")):
        found.setdefault(path.stem.removeprefix("result_"), []).append(path)
    missing = [s for s in settings if s not in found]
    if missing:
        raise FileNotFoundError(f"no result for settings {missing} in {sweep_dir} (found {sorted(found)})")
    extra = sorted(set(found) - set(settings))
    if extra:
        raise ValueError(f"{sweep_dir} has results for settings {extra}, which are not in {list(settings)}")
    several = {s: [p.parent.name for p in paths] for s, paths in found.items() if len(paths) > 1}
    if several:
        raise ValueError(f"several results for one setting in {sweep_dir}: {several} (one sweep, one run)")
    return [torch.load(found[s][0], weights_only=True) for s in settings]


def collect(sweep_dir: Path, cfg: DictConfig) -> str:
    """Gather a sweep's results into its folder: the figures, tables and errors file a single
    run writes (:func:`write_outputs`), the settings in the order of ``cfg.settings``; prints
    each setting's :func:`setting_summary` and returns the markdown table.

    Args:
        sweep_dir: the sweep folder, whose job folders hold the ``result_<setting>.pt`` files.
        cfg: the reproduction config (``settings``, ``variant``, ``pretrain.epochs``).
    """
    results = load_results(Path(sweep_dir), list(cfg.settings))
    for result in results:
        print(setting_summary(result, cfg.pretrain.epochs))
    return write_outputs(results, Path(sweep_dir), cfg)


class CollectResults(Callback):
    """Hydra callback (``hydra.callbacks`` of ``configs/reproduce.yaml``): at the end of a
    multirun, :func:`collect` the jobs' results into the sweep folder."""

    def on_multirun_end(self, config: DictConfig, **kwargs: Any) -> None:
        """Gather the sweep of ``config`` (``config.hydra.sweep.dir``) and print its table."""
        sweep_dir = Path(config.hydra.sweep.dir)
        print(collect(sweep_dir, config))
        print(f"gathered {len(config.settings)} settings into {sweep_dir}")
