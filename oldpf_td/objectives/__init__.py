"""Objectives: the online ELBO, the supervised and semi-supervised losses, as torchrl ``LossModule``s."""

from __future__ import annotations

from oldpf_td.objectives.elbo import OnlineELBOLoss
from oldpf_td.objectives.likelihood import ComponentLikelihoodLoss, WindowLikelihoodLoss
from oldpf_td.objectives.semi import SemiSupervisedLoss
from oldpf_td.objectives.supervised import SupervisedLoss

__all__ = [
    "ComponentLikelihoodLoss",
    "OnlineELBOLoss",
    "SemiSupervisedLoss",
    "SupervisedLoss",
    "WindowLikelihoodLoss",
]
