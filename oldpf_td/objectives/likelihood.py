"""Teacher-forced maximum likelihood of a filter's components on labelled trajectories."""

from __future__ import annotations

import functools
import weakref
from collections.abc import Callable
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.objectives import LossModule

from oldpf_td.modules.filter import ParticleFilter
from oldpf_td.modules.fused_step import recompile_limit
from oldpf_td.objectives.elbo import OnlineELBOLoss

__all__ = [
    "ComponentLikelihoodLoss",
    "WindowLikelihoodLoss",
    "component_log_density",
    "filter_components",
    "has_density",
]


def filter_components(particle_filter: ParticleFilter) -> dict[str, torch.nn.Module | None]:
    """The filter's models by role: ``dynamics``, ``proposal``, ``measurement``.

    A :class:`~oldpf_td.modules.defensive.RobustTransition` gives its inner dynamics (the jump
    is a fixed part of the model) and a :class:`~oldpf_td.modules.defensive.MixtureProposal`
    its main component; a bootstrap filter has no proposal of its own.
    """
    modules = particle_filter.step.module
    dynamics = modules["propose"].dynamics
    dynamics = getattr(dynamics, "dynamics", dynamics) if hasattr(dynamics, "birth") else dynamics
    proposal = modules["propose"].proposal
    proposal = getattr(proposal, "main", proposal)
    if proposal is not None and getattr(proposal, "dynamics", None) is dynamics:
        proposal = None  # the dynamics proposing: no parameters of its own
    return {"dynamics": dynamics, "proposal": proposal, "measurement": modules["likelihood"].measurement}


class ComponentLikelihoodLoss(LossModule):
    """Minus the mean log-density of each labelled transition, observation and proposal draw.

    With ground truth every component of a filter can be fitted on its own, without running
    the filter: ``-log p(x_t | x_{t-1})`` for the dynamics, ``-log p(y_t | x_t)`` for the
    measurement model and ``-log q(x_t | x_{t-1}, y_t)`` for a learned proposal (the proposal
    then approximates the posterior of one step given the true previous state), each averaged
    over the window's ``T - 1`` labelled steps and summed. It is in nats per step whatever the
    units of the state, it needs no particles, and it does not suffer from the chaos of
    unrolled filtering, so it converges reliably; a component without a density
    (``log_prob``) is skipped.

    Args:
        particle_filter: the filter whose components are fitted.
        ensemble_size: ``E`` independent members (member-contiguous rows), or ``None``.
        compiled: the densities through ``torch.compile`` (:func:`compiled_log_density`: the
            same values to float tolerance; a first call compiles, then a step costs less where
            per-operation overhead dominates, as at one filter's few hundred rows).

    >>> from oldpf_td.modules.linear_gaussian import random_walk_dynamics, identity_measurement
    >>> from oldpf_td.modules.priors import GaussianPrior
    >>> from oldpf_td.modules.filter import build_filter
    >>> pf = build_filter(dynamics=random_walk_dynamics(2), measurement=identity_measurement(2),
    ...                   prior=GaussianPrior(torch.zeros(2), torch.eye(2)), num_particles=10)
    >>> window = TensorDict({"observation": torch.zeros(3, 5, 2), "state": torch.zeros(3, 5, 2)}, [3, 5])
    >>> round(ComponentLikelihoodLoss(pf)(window)["loss_likelihood"].item(), 4)  # two N(0, I) terms
    3.6758
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable keys: ``observation`` and the ground-truth ``state``."""

        observation: str = "observation"
        state: str = "state"

    default_keys = _AcceptedKeys

    def __init__(
        self, particle_filter: ParticleFilter, ensemble_size: int | None = None, compiled: bool = False
    ) -> None:
        super().__init__()
        self.particle_filter = particle_filter
        self.ensemble_size = ensemble_size
        self.compiled = compiled

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        """``loss_likelihood`` (summed over members) and ``loss_per_member`` ``(E,)``, detached."""
        keys = self.tensor_keys
        for key in (keys.state, keys.observation):
            if key not in tensordict.keys(include_nested=True):
                raise KeyError(f"ComponentLikelihoodLoss needs {key!r} in the trajectories")
        if tensordict.batch_dims != 2 or tensordict.batch_size[1] < 2:
            raise ValueError(
                f"trajectories: expected batch size [B, T] with T >= 2, got {list(tensordict.batch_size)}"
            )
        state, observation = tensordict.get(keys.state), tensordict.get(keys.observation)
        batch, steps = state.shape[:2]
        # Rows (B * (T - 1), 1, d): every labelled step is one stream of one particle, so the
        # models' (B, N, d) conventions and member-contiguous ensembles apply unchanged.
        x_prev = state[:, :-1].reshape(-1, 1, state.shape[-1])
        x = state[:, 1:].reshape(-1, 1, state.shape[-1])
        y = observation[:, 1:].reshape(-1, observation.shape[-1])
        components = filter_components(self.particle_filter)
        with_dynamics = has_density(components["dynamics"], x, x_prev)
        if self.compiled:
            with recompile_limit():
                log_density = compiled_log_density()(components, with_dynamics, x, x_prev, y)
        else:
            log_density = component_log_density(components, with_dynamics, x, x_prev, y)
        log_density = log_density.reshape(batch, steps - 1)
        if (
            torch.is_grad_enabled()
            and not log_density.requires_grad
            and any(p.requires_grad for p in self.particle_filter.parameters())
        ):
            raise ValueError(
                "ComponentLikelihoodLoss: no learned parameter of this filter enters a density "
                "(e.g. known dynamics without log_prob and a fixed measurement model); pre-train it "
                "with the filtering objective (pretrain.objective=filter, or pretrain=paper)"
            )
        members = self.ensemble_size or 1
        per_member = -log_density.reshape(members, -1).mean(-1)
        return TensorDict(
            {"loss_likelihood": per_member.sum(), "loss_per_member": per_member.detach()}, batch_size=[]
        )


def has_density(dynamics: torch.nn.Module, x: torch.Tensor, x_prev: torch.Tensor) -> bool:
    """Whether ``dynamics.log_prob`` exists: a model without a density says so by raising
    ``NotImplementedError`` (asked once per model, without gradient).

    >>> from oldpf_td.experiments.tasks.tracking.simulator import initial_state, tracking_params
    >>> from oldpf_td.modules.linear_gaussian import random_walk_dynamics
    >>> from oldpf_td.experiments.tasks.tracking.models import TrackingDynamics
    >>> x = initial_state(tracking_params("online"), 3)[:, None]
    >>> has_density(TrackingDynamics(tracking_params("online")), x, x)
    False
    >>> has_density(random_walk_dynamics(5), x, x)
    True
    """
    known = _DENSITY_KNOWN.get(dynamics)
    if known is None:
        with torch.no_grad():
            try:
                dynamics.log_prob(x, x_prev)
                known = True
            except NotImplementedError:
                known = False
        _DENSITY_KNOWN[dynamics] = known
    return known


_DENSITY_KNOWN: weakref.WeakKeyDictionary[torch.nn.Module, bool] = weakref.WeakKeyDictionary()


def component_log_density(
    components: dict[str, torch.nn.Module | None],
    with_dynamics: bool,
    x: torch.Tensor,
    x_prev: torch.Tensor,
    y: torch.Tensor,
) -> torch.Tensor:
    """The summed log-densities of the labelled rows under each component
    (:func:`filter_components`; the dynamics' only ``with_dynamics``).

    >>> from oldpf_td.modules.linear_gaussian import identity_measurement, random_walk_dynamics
    >>> components = {"dynamics": random_walk_dynamics(1), "proposal": None,
    ...               "measurement": identity_measurement(1)}
    >>> x = torch.zeros(2, 1, 1)
    >>> density = component_log_density(components, True, x, x, torch.zeros(2, 1))
    >>> density.shape, round(density[0, 0].item(), 4)  # two N(0, 1) log-densities at 0 a row
    (torch.Size([2, 1]), -1.8379)
    """
    terms = []
    if with_dynamics:
        terms.append(components["dynamics"].log_prob(x, x_prev))
    if components["proposal"] is not None:
        terms.append(components["proposal"].log_prob(x, x_prev, y))
    terms.append(components["measurement"].log_prob(y, x))
    return torch.stack(terms).sum(0)


@functools.cache
def compiled_log_density() -> Callable:
    """:func:`component_log_density` through ``torch.compile`` (made at the first call): no random
    draw, so the same values as eager to float tolerance; a graph per shape, gradient mode and
    filter."""
    return torch.compile(component_log_density, dynamic=False)


class WindowLikelihoodLoss(LossModule):
    """The oracle's online objective with the pre-training loss: each component's teacher-forced
    likelihood on the window's labelled steps.

    The window is filtered from the carried particles without gradient (the estimates, the
    evidence and the carried particles are the filter's, as for every method), and the loss is
    :class:`ComponentLikelihoodLoss` on the window's true states and observations: what the
    components were pre-trained on, now on the online regime. It needs a label at every step
    (``state``), as the MSE oracle (:class:`~oldpf_td.objectives.SupervisedLoss`) does.

    Args:
        particle_filter: the filter whose components are fitted.
        ensemble_size: ``E`` independent members (member-contiguous rows), or ``None``.

    >>> from oldpf_td.modules.linear_gaussian import random_walk_dynamics, identity_measurement
    >>> from oldpf_td.modules.priors import GaussianPrior
    >>> from oldpf_td.modules.filter import build_filter
    >>> pf = build_filter(dynamics=random_walk_dynamics(2), measurement=identity_measurement(2),
    ...                   prior=GaussianPrior(torch.zeros(2), torch.eye(2)), num_particles=10)
    >>> window = TensorDict({"observation": torch.zeros(3, 5, 2), "state": torch.zeros(3, 5, 2)}, [3, 5])
    >>> out = WindowLikelihoodLoss(pf)(window)
    >>> round(out["loss_likelihood"].item(), 4), out["particles"].batch_size
    (3.6758, torch.Size([3, 10]))
    """

    def __init__(self, particle_filter: ParticleFilter, ensemble_size: int | None = None) -> None:
        super().__init__()
        self.particle_filter = particle_filter
        self.filtering = OnlineELBOLoss(particle_filter, ensemble_size)
        self.likelihood = ComponentLikelihoodLoss(particle_filter, ensemble_size)

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    def forward(self, tensordict: TensorDictBase, particles: TensorDictBase | None = None) -> TensorDict:
        """Filter the window (no gradient), then ``loss_likelihood`` on its labels."""
        with torch.no_grad():
            filtered = self.filtering(tensordict, particles)
        fit = self.likelihood(tensordict)
        out = filtered.exclude("loss_elbo")
        out.set("loss_likelihood", fit.get("loss_likelihood"))
        out.set("loss_per_member", fit.get("loss_per_member"))
        return out
