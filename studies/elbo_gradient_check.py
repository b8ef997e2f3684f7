"""Does the online ELBO's gradient point uphill? A directional check at the pre-trained filter.

    python studies/elbo_gradient_check.py --component proposal -- \
        experiment.variant=paper online_obs_norm=true

Everything after ``--`` is a hydra override of ``configs/online_lgssm.yaml``; with
``filter.resampler=multinomial filter.resampling_gradient=score`` the checked gradient includes
the score-function term of the ancestor draws (``filter.score_baseline=leave_one_out`` uses the
other draws of the same window as its baseline). The script
pre-trains the filter, runs it frozen over the stream to collect ``--windows`` windows (every
second one from window 100) with the particles carried into each, and then, with common random
numbers (the same seed for each window and draw in every evaluation):

1. averages the gradient ``g`` of the window loss (minus the ELBO) over windows and
   ``--draws`` draws (run as one batch of copies of the window and its carried particles),
   with respect to one component's parameters: the gradient online learning follows (the
   cosine between the gradients of the first and second half of the windows measures its noise);
2. evaluates the mean loss at ``theta - eps * g/|g|`` (the step online learning takes) and at
   ``theta + eps * g/|g|``, for each ``--eps``.

If ``g`` were the gradient of the expected loss, the loss would fall along ``-g`` by about
``eps * |g|`` for small ``eps``, and rise along ``+g``. Each change is printed with twice its
standard error over the window-draw pairs.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch
from hydra import compose, initialize_config_dir

import oldpf_td.experiments.config_schema  # noqa: F401  (registers the configs' schema before compose)
from oldpf_td.data.windows import RollingWindows
from oldpf_td.experiments.filters_from_config import COMPONENTS, elbo_options
from oldpf_td.experiments.run_pretraining import pretrained_filter
from oldpf_td.experiments.runner import observation_norm
from oldpf_td.objectives.elbo import OnlineELBOLoss

CONFIGS = Path(__file__).resolve().parent.parent / "configs"


def _config(overrides: list[str]):
    with initialize_config_dir(config_dir=str(CONFIGS), version_base="1.3"):
        return compose("online_lgssm", overrides=["logger=none", "runtime.progress=false", *overrides])


def collect_windows(loss_module, data, window_length: int, norm_enabled: bool, count: int, first: int = 100):
    """``count`` (window, carried particles) pairs of the frozen filter, every 2nd window from ``first``."""
    norm = observation_norm(data, norm_enabled)
    cases, particles = [], None
    with torch.no_grad():
        for k, window in enumerate(RollingWindows(data.stream, window_length)):
            seen = window if norm is None else norm(window)
            if norm is not None:
                norm.update(window)
            if k >= first and (k - first) % 2 == 0 and len(cases) < count:
                cases.append((seen, particles))
            particles = loss_module(seen, particles)["particles"]
    if len(cases) < count:
        raise ValueError(f"the stream holds {len(cases)} usable windows, fewer than --windows {count}")
    return cases


def _copies(tensordict, draws: int):
    return None if tensordict is None else tensordict.expand(draws, *tensordict.batch_size[1:]).clone()


def losses(
    loss_module, cases, draws: int, params=None, first: int = 0
) -> tuple[torch.Tensor, list[torch.Tensor] | None]:
    """Per (window, draw) loss ``(windows * draws,)`` and, with ``params``, the mean gradient.

    ``cases`` start at window number ``first`` of the collected ones: window ``i`` is always
    run with seed ``1000 * i``, so every evaluation sees the same random numbers.
    """
    values, grads = [], None if params is None else [torch.zeros_like(p) for p in params]
    for i, (window, particles) in enumerate(cases, start=first):
        torch.manual_seed(1000 * i)
        out = loss_module(_copies(window, draws), _copies(particles, draws))
        if grads is not None:
            for total, grad in zip(grads, torch.autograd.grad(out["loss_elbo"], params), strict=True):
                total += grad
        values.append(-out["log_evidence"].sum(-1))
    return torch.cat(values), None if grads is None else [g / len(cases) for g in grads]


def main() -> None:
    argv = sys.argv[1:]
    overrides = argv[argv.index("--") + 1 :] if "--" in argv else []
    own = argv[: argv.index("--")] if "--" in argv else argv
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--component", choices=sorted(COMPONENTS), default="proposal")
    parser.add_argument("--windows", type=int, default=100)
    parser.add_argument("--draws", type=int, default=4)
    parser.add_argument("--eps", type=float, nargs="+", default=[0.01, 0.03, 0.1, 0.3])
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args(own)
    torch.set_num_threads(args.threads)
    cfg = _config([*overrides, "steps=" + str(10 * (100 + 2 * args.windows + 1))])
    if cfg.seeds:
        raise ValueError("run the check on one seed (seed=...), not an ensemble")
    pre = pretrained_filter(cfg)
    loss_module = OnlineELBOLoss(pre.particle_filter, **elbo_options(cfg.filter))
    norm_enabled = cfg.study.obs_norm
    cases = collect_windows(
        OnlineELBOLoss(pre.particle_filter), pre.data, cfg.online.window_length, norm_enabled, args.windows
    )
    module_name, attribute = COMPONENTS[args.component]
    params = list(getattr(pre.particle_filter.step.module[module_name], attribute).parameters())
    half = len(cases) // 2
    first_values, first = losses(loss_module, cases[:half], args.draws, params)
    second_values, second = losses(loss_module, cases[half:], args.draws, params, first=half)
    assert first is not None and second is not None
    base_values = torch.cat([first_values, second_values])
    grad = [(half * a + (len(cases) - half) * b) / len(cases) for a, b in zip(first, second, strict=True)]
    norm = torch.sqrt(sum((g**2).sum() for g in grad))
    agreement = sum((a * b).sum() for a, b in zip(first, second, strict=True)) / torch.sqrt(
        sum((a**2).sum() for a in first) * sum((b**2).sum() for b in second)
    )
    start = [p.detach().clone() for p in params]
    print(
        f"LGSSM d={cfg.experiment.d}, variant {cfg.experiment.variant}, online_obs_norm "
        f"{cfg.study.obs_norm}, seed {cfg.seed}, N = {cfg.num_particles}; component "
        f"{args.component} ({sum(p.numel() for p in params)} parameters); {args.windows} windows x "
        f"{args.draws} draws; resampler {cfg.filter.resampler}, gradient {elbo_options(cfg.filter)}; "
        f"torch threads {args.threads}"
    )
    print(
        f"mean loss (minus ELBO per window) {base_values.mean().item():.4f}, |g| = {norm.item():.3f}, "
        f"cosine between the two halves' gradients {agreement.item():.3f}"
    )
    print(f"{'eps':>6} {'predicted along -g':>19} {'measured along -g':>22} {'measured along +g':>22}")
    for eps in args.eps:
        changes = []
        for sign in (1.0, -1.0):
            with torch.no_grad():
                for p, p0, g in zip(params, start, grad, strict=True):
                    p.copy_(p0 - sign * eps * g / norm)
                values, _ = losses(loss_module, cases, args.draws)
            diff = values - base_values
            changes.append(f"{diff.mean().item():+.4f} ± {2 * diff.std().item() / len(diff) ** 0.5:.4f}")
        with torch.no_grad():
            for p, p0 in zip(params, start, strict=True):
                p.copy_(p0)
        print(f"{eps:>6g} {-eps * norm.item():>+19.4f} {changes[0]:>22} {changes[1]:>22}")


if __name__ == "__main__":
    main()
