"""Online methods as a registry: each names the loss it minimises and whether it learns.

:class:`~oldpf_td.online.OnlineLearner` takes a method by name or as a :class:`Method`, or
any torchrl ``LossModule`` through ``loss_module=``; it never compares method names. The
built-in methods:

- ``pretrained``: the frozen filter (its ELBO is computed as a metric; no update);
- ``ol_dpf``: minimise :class:`~oldpf_td.objectives.OnlineELBOLoss` (no ground truth);
- ``oracle``: minimise :class:`~oldpf_td.objectives.SupervisedLoss` (a label every step);
- ``replay``: learn only from replayed pre-training trajectories (a control);
- ``oracle_likelihood``: minimise :class:`~oldpf_td.objectives.WindowLikelihoodLoss`, each
  component's teacher-forced likelihood on the window's labels (the pre-training objective,
  online; a label every step);
- ``semi``: minimise :class:`~oldpf_td.objectives.SemiSupervisedLoss`, the ELBO plus the
  labels the stream carries now and then (``label_scale`` and ``weight`` in the options).

A loss's value is the sum of its scalar ``loss_*`` entries (torchrl's convention):

>>> import torch
>>> from tensordict import TensorDict
>>> total_loss(TensorDict({"loss_a": torch.tensor(1.0), "loss_b": torch.tensor(2.0),
...                        "loss_per_member": torch.ones(3)}, []))
tensor(3.)
>>> sorted(method_names())
['ol_dpf', 'oracle', 'oracle_likelihood', 'pretrained', 'replay', 'semi']
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import torch
from tensordict import TensorDictBase
from torchrl.objectives import LossModule

from oldpf_td.modules.filter import ParticleFilter
from oldpf_td.objectives import OnlineELBOLoss, SemiSupervisedLoss, SupervisedLoss, WindowLikelihoodLoss

__all__ = ["Method", "get_method", "method_names", "register_method", "total_loss"]

#: ``make_loss(particle_filter, ensemble_size, options) -> LossModule``.
LossFactory = Callable[[ParticleFilter, "int | None", Mapping[str, Any]], LossModule]


@dataclass(frozen=True)
class Method:
    """An online method.

    Attributes:
        name: its name in configs, metrics and checkpoints.
        make_loss: builds the window's loss module from the filter, the ensemble size and the
            method's options (``elbo_options`` and any others the learner was given).
        learns: whether it takes optimiser steps (``pretrained``: no).
        learns_from_window: whether the window's loss is minimised (``replay``: no, the window
            pass only records; it learns from the replayed loss alone).
        needs: stream keys it reads besides the observations (``oracle``: ``state``).
        takes_options: whether ``make_loss`` uses the options (they are then part of the
            set-up a checkpoint must match).
    """

    name: str
    make_loss: LossFactory
    learns: bool = True
    learns_from_window: bool = True
    needs: tuple[str, ...] = ()
    takes_options: bool = False


_REGISTRY: dict[str, Method] = {}


def register_method(method: Method) -> Method:
    """Add ``method`` to the registry under its name (refusing a name already taken).

    Args:
        method: the method, registered under ``method.name``.
    """
    if method.name in _REGISTRY:
        raise ValueError(f"method {method.name!r} is already registered")
    _REGISTRY[method.name] = method
    return method


def get_method(method: str | Method) -> Method:
    """The registered method of that name (a :class:`Method` is returned as it is).

    Args:
        method: a registered name (see :func:`method_names`) or a :class:`Method`.
    """
    if isinstance(method, Method):
        return method
    if method not in _REGISTRY:
        raise ValueError(f"unknown method {method!r}; known: {list(_REGISTRY)}")
    return _REGISTRY[method]


def method_names() -> tuple[str, ...]:
    """The registered methods' names, in the order of registration."""
    return tuple(_REGISTRY)


def total_loss(out: TensorDictBase) -> torch.Tensor:
    """The sum of a loss module output's scalar ``loss_*`` entries."""
    terms = [out.get(key) for key in out.keys() if isinstance(key, str) and key.startswith("loss_")]
    terms = [term for term in terms if term.dim() == 0]
    if not terms:
        raise KeyError(f"loss module output has no scalar 'loss_*' entry; keys: {sorted(out.keys())}")
    return torch.stack(terms).sum() if len(terms) > 1 else terms[0]


def _elbo(options: bool) -> LossFactory:
    def make(pf: ParticleFilter, ensemble_size: int | None, given: Mapping[str, Any]) -> LossModule:
        return OnlineELBOLoss(pf, ensemble_size=ensemble_size, **(dict(given) if options else {}))

    return make


def _supervised(pf: ParticleFilter, ensemble_size: int | None, given: Mapping[str, Any]) -> LossModule:
    return SupervisedLoss(pf, ensemble_size=ensemble_size)


def _window_likelihood(pf: ParticleFilter, ensemble_size: int | None, given: Mapping[str, Any]) -> LossModule:
    return WindowLikelihoodLoss(pf, ensemble_size=ensemble_size)


def _semi(pf: ParticleFilter, ensemble_size: int | None, given: Mapping[str, Any]) -> LossModule:
    options = dict(given)
    if "label_scale" not in options:
        raise ValueError("method 'semi' needs the option 'label_scale' (the state's scale, in its units)")
    label_key = options.pop("label_key", None)
    loss = SemiSupervisedLoss(pf, ensemble_size=ensemble_size, **options)
    if label_key is not None:
        loss.set_keys(label=label_key)
    return loss


register_method(Method("pretrained", _elbo(False), learns=False, learns_from_window=False))
register_method(Method("ol_dpf", _elbo(True), takes_options=True))
register_method(Method("oracle", _supervised, needs=("state",)))
register_method(Method("replay", _elbo(False), learns_from_window=False))
register_method(Method("semi", _semi, takes_options=True))
register_method(Method("oracle_likelihood", _window_likelihood, needs=("state",)))
