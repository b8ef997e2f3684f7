"""Tables, JSON and figures of an experiment's results."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import torch

__all__ = [
    "baseline_summaries",
    "fall_given_back",
    "format_baselines",
    "format_table",
    "last_over_lowest",
    "member_last_over_lowest",
    "member_pretraining_summary",
    "per_seed_rmse",
    "plot_rmse",
    "pretraining_summary",
    "write_results",
]

_SUMMARY_KEYS = ("rmse", "rmse_std", "rmse_final", "ess", "log_evidence", "wall_time")


def format_table(results: dict[str, dict[str, Any]]) -> str:
    """A markdown table of the pooled RMSE (mean ± std), final-window RMSE, ESS, the mean online
    ELBO per window (``log_evidence``: each window's log-evidence estimate, averaged over the
    streams and windows; blank where a result has none) and time.

    >>> print(format_table({"m": {"rmse": 1.0, "rmse_std": 0.5, "rmse_final": 0.9, "ess": 50.0,
    ...                           "log_evidence": -12.25, "wall_time": 2.0}}).splitlines()[2])
    | m | 1.000 ± 0.500 | 0.900 | 50.0 | -12.2 | 2.0 |
    """
    lines = [
        "| method | pooled RMSE | final RMSE | mean ESS | ELBO / window | wall time (s) |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for method, r in results.items():
        elbo = r.get("log_evidence")
        lines.append(
            f"| {method} | {r['rmse']:.3f} ± {r['rmse_std']:.3f} | {r['rmse_final']:.3f} | "
            f"{r['ess']:.1f} | {'' if elbo is None else f'{elbo:.1f}'} | {r['wall_time']:.1f} |"
        )
    return "\n".join(lines)


def pretraining_summary(losses: list[float]) -> str:
    """One line on the pre-training loss: first, lowest and last, and how far the last is above
    the lowest (a loss that ends far above its lowest means pre-training diverged).

    >>> print(pretraining_summary([4.0, 1.0, 2.0]))
    pre-training loss (3 steps): first 4.000e+00, lowest 1.000e+00 (step 1), last 2.000e+00 = 2.0 x lowest
    """
    if not losses:
        return "pre-training: no steps"
    lowest = min(range(len(losses)), key=losses.__getitem__)
    ratio = last_over_lowest(losses)
    return (
        f"pre-training loss ({len(losses)} steps): first {losses[0]:.3e}, lowest {losses[lowest]:.3e} "
        f"(step {lowest}), last {losses[-1]:.3e} = {ratio:.1f} x lowest"
    )


def last_over_lowest(losses: list[float]) -> float:
    """The last loss over the lowest (``NaN`` when the lowest is not positive): near 1 for a
    pre-training that settled, far above 1 for one that diverged after its best step.

    >>> last_over_lowest([4.0, 1.0, 2.0])
    2.0
    """
    lowest = min(losses)
    return losses[-1] / lowest if lowest > 0 else float("nan")


def member_last_over_lowest(member_losses: list[list[float]]) -> list[float]:
    """:func:`last_over_lowest` of each member, from per-step lists of the members' losses
    (``pretrain(..., member_losses=...)``); empty when there were no steps.

    >>> member_last_over_lowest([[4.0, 3.0], [1.0, 2.0], [2.0, 1.5]])
    [2.0, 1.0]
    """
    return [last_over_lowest(list(member)) for member in zip(*member_losses)]


def fall_given_back(losses: list[float]) -> float:
    """The share of its fall (first loss to lowest) that a run's last loss gives back:
    0 for a run that ended at its lowest, 1 for one back at its first loss, above 1 for one
    that ended worse than it started. Unlike :func:`last_over_lowest` it holds for losses of
    any sign (a negative log-likelihood is often below 0); a run that never fell gives 0 if
    it ended where it started and ``inf`` if it ended higher.

    >>> fall_given_back([4.0, 1.0, 2.0]), fall_given_back([1.0, -3.0, -2.0]), fall_given_back([1.0, 1.5])
    (0.3333333333333333, 0.25, inf)
    """
    first, lowest, last = losses[0], min(losses), losses[-1]
    if first > lowest:
        return (last - lowest) / (first - lowest)
    return 0.0 if last == lowest else math.inf


def member_pretraining_summary(member_losses: list[list[float]], seeds: list[int], share: float = 0.5) -> str:
    """One line on each seed's pre-training: the median of each seed's :func:`fall_given_back`
    and the seeds whose last loss gives back more than ``share`` of their fall.

    >>> print(member_pretraining_summary([[4.0, 3.0, 2.0], [1.0, 2.0, 1.0], [2.0, -1.5, 9.0]], [7, 8, 9]))
    pre-training, share of the fall given back per seed: median 0.33; above 0.5 on 1 of 3 seeds: 9 (8.00)
    """
    members = [list(member) for member in zip(*member_losses)]
    if not members:
        return "pre-training: no steps"
    if len(members) != len(seeds):
        raise ValueError(f"{len(seeds)} seeds, but member_losses has {len(members)} members")
    given_back = [fall_given_back(member) for member in members]
    above = [(seed, g) for seed, g in zip(seeds, given_back, strict=True) if not g <= share]
    listed = ", ".join(f"{seed} ({g:.2f})" for seed, g in above)
    return (
        f"pre-training, share of the fall given back per seed: median "
        f"{torch.tensor(given_back).median().item():.2f}; "
        f"above {share:g} on {len(above)} of {len(members)} seeds" + (f": {listed}" if above else "")
    )


def per_seed_rmse(errors: torch.Tensor) -> list[float]:
    """Each stream's mean per-step error (its pooled RMSE), in the order of the seeds.

    >>> per_seed_rmse(torch.tensor([[1.0, 3.0], [2.0, float("nan")]]))
    [2.0, 2.0]
    """
    return [row[torch.isfinite(row)].mean().item() for row in errors]


def baseline_summaries(baselines: dict[str, torch.Tensor]) -> dict[str, dict[str, Any]]:
    """``rmse`` (pooled), ``rmse_final`` (last 1,000 steps) and ``rmse_per_seed`` of each baseline.

    >>> baseline_summaries({"zero": torch.tensor([[1.0, 3.0]])})["zero"]["rmse_per_seed"]
    [2.0]
    """
    return {
        name: {
            "rmse": errors[torch.isfinite(errors)].mean().item(),
            "rmse_final": errors[:, -1000:].mean().item(),
            "rmse_per_seed": per_seed_rmse(errors),
        }
        for name, errors in baselines.items()
    }


def write_results(
    results: dict[str, dict[str, Any]],
    path: str | Path,
    seeds: list[int] | None = None,
    baselines: dict[str, dict[str, Any]] | None = None,
) -> None:
    """Write ``{"seeds", "methods", "baselines"}`` as JSON (no per-step arrays).

    ``methods.<name>`` holds the pooled ``rmse`` and the other summaries, with
    ``rmse_per_seed`` in the order of ``seeds``; ``baselines.<name>`` the same keys.
    """
    methods = {}
    for method, r in results.items():
        methods[method] = {k: float(r[k]) for k in _SUMMARY_KEYS if k in r}
        if "errors" in r:
            methods[method]["rmse_per_seed"] = per_seed_rmse(r["errors"])
    document = {"seeds": seeds or [], "methods": methods, "baselines": baselines or {}}
    Path(path).write_text(json.dumps(document, indent=2))


def format_baselines(baselines: dict[str, dict[str, Any]]) -> str:
    """Rows of the baselines below :func:`format_table`'s (the ``*`` row is not attainable).

    >>> print(format_baselines({"zero": {"rmse": 2.0, "rmse_final": 1.0}}))
    | zero | 2.000 | 1.000 | | | |
    """
    return "\n".join(
        f"| {name} | {b['rmse']:.3f} | {b['rmse_final']:.3f} | | | |" for name, b in baselines.items()
    )


def plot_rmse(
    results: dict[str, dict[str, Any]],
    path: str | Path,
    window: int = 10,
    title: str = "",
    baselines: dict[str, torch.Tensor] | None = None,
    smooth: int = 25,
) -> None:
    """Per-window RMSE against time (like the paper's Fig. 2): each method's per-window error
    faint, its rolling mean over ``smooth`` windows bold; each baseline's per-step errors
    ``(E, T)`` in ``baselines`` as a dashed rolling mean (the inverted observation, the
    true-model filter), so that a reader can tell the methods apart and see where they stand."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 4))
    for method, r in results.items():
        steps, raw = _per_window(r["errors"], window)
        (line,) = ax.plot(steps, raw, linewidth=0.5, alpha=0.25)
        ax.plot(steps, _rolling_mean(raw, smooth), color=line.get_color(), label=method, linewidth=1.5)
    styles = ["--", ":", "-.", (0, (5, 1))]
    for index, (name, errors) in enumerate((baselines or {}).items()):
        steps, raw = _per_window(errors, window)
        ax.plot(
            steps,
            _rolling_mean(raw, smooth),
            linestyle=styles[index % len(styles)],
            linewidth=1.2,
            label=name,
            color="0.35" if name.startswith("reference") else "0.6",
        )
    ax.set_xlabel("time step")
    ax.set_ylabel(f"RMSE (per window; bold: rolling mean of {smooth})")
    ax.set_yscale("log")
    ax.set_title(title)
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _per_window(errors: torch.Tensor, window: int):
    """The streams' mean error per window of ``window`` steps, and each window's last step."""
    mean = errors.mean(0)
    usable = mean.shape[0] // window * window
    per_window = mean[:usable].reshape(-1, window).mean(-1)
    return (torch.arange(per_window.shape[0]) * window + window).numpy(), per_window.numpy()


def _rolling_mean(values, width: int):
    """The trailing mean over up to ``width`` values (shorter at the start).

    >>> _rolling_mean(torch.tensor([1.0, 3.0, 5.0]).numpy(), 2).tolist()
    [1.0, 2.0, 4.0]
    """
    cumulative = torch.cat([torch.zeros(1, dtype=torch.float64), torch.as_tensor(values).double().cumsum(0)])
    index = torch.arange(1, cumulative.shape[0])
    start = (index - width).clamp_min(0)
    return ((cumulative[index] - cumulative[start]) / (index - start)).numpy()
