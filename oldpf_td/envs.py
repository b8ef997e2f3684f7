"""Particle filters inside torchrl pipelines: a stream environment and a filter policy.

:class:`StreamEnv` replays a recorded or simulated stream (a TensorDict of batch
``[B, T]`` with ``"observation"`` and, optionally, the ground-truth ``"state"``)
as a torchrl environment of batch size ``[B]``, one time step per env step.
:class:`ParticleFilterPolicy` runs a :class:`~oldpf_td.modules.filter.ParticleFilter`
as a torchrl policy: it carries the particle cloud as recurrent state the way
torchrl's ``LSTMModule`` carries its hidden state (read at the root, written
under ``"next"``, reset where ``"is_init"`` from
:class:`~torchrl.envs.transforms.InitTracker` is set, declared to the env by
:meth:`ParticleFilterPolicy.make_tensordict_primer`), except that a reset draws
fresh particles from the filter's prior instead of zeros.

With a :class:`torchrl.collectors.Collector` the filter runs as any other
torchrl policy; each collected batch (batch size ``[B, L]``, in stream order)
holds the filter's ``"estimate"``, ``"ess"``, ``"log_evidence"`` and the particle
state each step started from (``"particles"``) and ended with (``("next", "particles")``), the
keyed form of :mod:`~oldpf_td.modules.particle_state`: a collected batch is a window that
``pf(batch)`` reruns from the cloud it started from.

>>> import warnings
>>> from torchrl.envs import Compose, InitTracker, TransformedEnv
>>> from oldpf_td.data.lgssm import lgssm_params, simulate_lgssm
>>> from oldpf_td.modules.filter import build_filter
>>> from oldpf_td.modules.linear_gaussian import known_linear_gaussian
>>> with warnings.catch_warnings():  # torchrl.collectors warns (DeprecationWarning) on import
...     warnings.simplefilter("ignore", DeprecationWarning)
...     from torchrl.collectors import Collector
>>> params = lgssm_params(2)
>>> dynamics, measurement, prior = known_linear_gaussian(params)
>>> pf = build_filter(dynamics=dynamics, measurement=measurement, prior=prior, num_particles=100)
>>> B, T, L = 4, 12, 4
>>> stream = simulate_lgssm(params, B, T, generator=torch.Generator().manual_seed(0))
>>> policy = ParticleFilterPolicy(pf)
>>> env = TransformedEnv(StreamEnv(stream), Compose(InitTracker(), policy.make_tensordict_primer()))
>>> collector = Collector(env, policy, frames_per_batch=B * L, total_frames=B * T)
>>> batches = [batch.clone() for batch in collector]
>>> collector.shutdown()
>>> [batch["time"][0, :, 0].tolist() for batch in batches]
[[0, 1, 2, 3], [4, 5, 6, 7], [8, 9, 10, 11]]
>>> batches[0]["estimate"].shape, bool(torch.cat([b["estimate"] for b in batches], 1).isfinite().all())
(torch.Size([4, 4, 2]), True)

Learning versus deployment. A collector rolls out under ``torch.no_grad()``,
so the collected estimates and log-evidence increments carry no graph. To learn
from the ELBO the filter has to run a second time, with gradients, over each
collected window (``pf(batch)`` reads the particle state stored in the batch at its
first step). That costs the collector's own overhead
(env step, transforms, ``step_mdp``, storing the particle cloud every step: the
collector alone took 1.5-3x the time of a plain ``no_grad`` pass) plus a full
second pass: per window, collecting and learning measured 2-7x slower (on a
shared 2-core CPU, LGSSM ``d = 2``, ``B = 4..16``, ``N = 32..1024``, ``L = 10``;
about 6x in the project's earlier measurement) than the plain iterator
:class:`~oldpf_td.data.windows.RollingWindows`
feeding :class:`~oldpf_td.objectives.elbo.OnlineELBOLoss`, which runs the filter
once, with gradients. Use the iterator for (online) learning, and the
collector path for deployment and inference inside torchrl pipelines
(logging, replay buffers, a downstream controller reading the estimate, ...).

Random draws. Neither the env nor the policy draws random numbers besides the
filter itself, and the policy declares its outputs (:attr:`ParticleFilterPolicy.spec`),
so a collector does not make a trial call to discover them: under one torch
seed, ``env.rollout(T, policy)`` and a collector both reproduce ``pf(stream)``
exactly.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.data import Bounded, Categorical, Composite, TensorSpec, Unbounded
from torchrl.envs import EnvBase
from torchrl.envs.transforms import TensorDictPrimer

from oldpf_td.data.labels import labelled_rows
from oldpf_td.modules.filter import STEP_OUTPUT_KEYS, ParticleFilter, split_missing
from oldpf_td.modules.particle_state import PARTICLES_KEY, next_key, particles_at

__all__ = ["ParticleFilterPolicy", "StreamEnv"]


class StreamEnv(EnvBase):
    """Replay a stream TensorDict of batch ``[B, T]`` as a torchrl environment of batch ``[B]``.

    ``reset`` delivers the observation at time ``start``; each ``step`` moves one
    time step on. The ``T - start``-th step (the one taken at the stream's last
    observation) ends the episode with ``done = terminated = True``; as it has
    no further observation, its ``("next", "observation")`` repeats the last one.
    So a rollout of ``T - start`` steps presents every observation once at the
    root, where the policy reads it.

    Specs (per env): ``"observation"`` ``(d_y,)``; ``"state"`` ``(d_x,)`` when the
    stream has ground truth (for evaluation only: a filter policy must not read
    it); ``"time"`` ``(1,)`` int64, the stream index of the observation. The action
    is a dummy ``(1,)`` float (ignored: the filter does not act) and the reward a
    constant zero ``(1,)``. The data are fixed, so seeding is a no-op.

    Rows keep their own time index, so a partial reset (``"_reset"`` mask) restarts
    only the masked rows.

    Args:
        stream: TensorDict of batch ``[B, T]`` with ``"observation"`` ``(B, T, d_y)``
            and optionally ``"state"`` ``(B, T, d_x)``; other entries are ignored.
            A missing measurement is an all-NaN observation row (the policy
            handles it as :class:`~oldpf_td.modules.filter.ParticleFilter` does).
        start: the stream index ``reset`` starts from, ``0 <= start < T``.
        device: the env's device (the stream is moved there); ``None``: the
            stream's device.

    Raises:
        ValueError: if the stream is not a TensorDict of batch ``[B, T]`` with
            ``T >= 1``, lacks ``"observation"``, or an entry has the wrong shape,
            or ``start`` is out of range.

    >>> from torchrl.envs.utils import check_env_specs
    >>> stream = TensorDict({"observation": torch.randn(3, 5, 2), "state": torch.randn(3, 5, 4)}, [3, 5])
    >>> env = StreamEnv(stream)
    >>> env.batch_size, env.observation_spec["observation"].shape, env.observation_spec["state"].shape
    (torch.Size([3]), torch.Size([3, 2]), torch.Size([3, 4]))
    >>> td = env.rollout(10)  # stops when the stream ends
    >>> td.batch_size, bool((td["observation"] == stream["observation"]).all())
    (torch.Size([3, 5]), True)
    >>> td["next", "done"][:, -1].squeeze(-1).tolist()
    [True, True, True]
    >>> check_env_specs(env)
    """

    def __init__(
        self, stream: TensorDictBase, start: int = 0, device: torch.device | str | None = None
    ) -> None:
        observation, state = _checked_stream(stream)
        batch, length = stream.batch_size
        if isinstance(start, bool) or not isinstance(start, int) or not 0 <= start < length:
            raise ValueError(f"start: expected an int in [0, {length}), got {start!r}")
        if device is None:
            device = stream.device if stream.device is not None else observation.device
        super().__init__(device=device, batch_size=torch.Size([batch]))
        self.stream_length = length
        self.start = start
        self._observation = observation.to(self.device)
        self._state = None if state is None else state.to(self.device)
        self._time = torch.full((batch,), start, dtype=torch.long, device=self.device)
        self._rows = torch.arange(batch, device=self.device)
        dtype = observation.dtype
        obs_spec = {
            "observation": Unbounded((batch, observation.shape[-1]), dtype=dtype, device=self.device),
            "time": Bounded(0, length - 1, (batch, 1), dtype=torch.long, device=self.device),
        }
        if self._state is not None:
            obs_spec["state"] = Unbounded((batch, self._state.shape[-1]), dtype=dtype, device=self.device)
        self.observation_spec = Composite(obs_spec, shape=(batch,))
        self.action_spec = Unbounded((batch, 1), dtype=dtype, device=self.device)
        self.reward_spec = Unbounded((batch, 1), dtype=dtype, device=self.device)
        flag = Categorical(2, (batch, 1), dtype=torch.bool, device=self.device)
        self.done_spec = Composite(done=flag, terminated=flag.clone(), shape=(batch,))

    @property
    def has_state(self) -> bool:
        """Whether the stream carries the ground-truth ``"state"``."""
        return self._state is not None

    def _observe(self, time: torch.Tensor) -> TensorDict:
        out = {"observation": self._observation[self._rows, time], "time": time.unsqueeze(-1).clone()}
        if self._state is not None:
            out["state"] = self._state[self._rows, time]
        return TensorDict(out, batch_size=self.batch_size, device=self.device)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        reset = None if tensordict is None else tensordict.get("_reset", None)
        if reset is None:
            self._time.fill_(self.start)
        else:
            self._time = torch.where(reset.reshape(self._time.shape), self.start, self._time)
        out = self._observe(self._time)
        flag = torch.zeros(*self.batch_size, 1, dtype=torch.bool, device=self.device)
        out.update({"done": flag, "terminated": flag.clone()})
        return out

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        following = self._time + 1
        ended = following >= self.stream_length
        self._time = following.clamp_(max=self.stream_length - 1)
        out = self._observe(self._time)
        done = ended.unsqueeze(-1)
        out.update(
            {
                "reward": torch.zeros(*self.batch_size, 1, dtype=self._observation.dtype, device=self.device),
                "done": done,
                "terminated": done.clone(),
            }
        )
        return out

    def _set_seed(self, seed: int | None) -> None:
        """No-op: the stream is fixed data."""


def _checked_stream(stream: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor | None]:
    if not isinstance(stream, TensorDictBase):
        raise ValueError(f"stream: expected a TensorDict of batch size [B, T], got {type(stream).__name__}")
    if stream.batch_dims != 2:
        raise ValueError(
            f"stream: expected a TensorDict of batch size [B, T], got batch size {list(stream.batch_size)}"
        )
    batch, length = stream.batch_size
    if batch < 1 or length < 1:
        raise ValueError(f"stream: expected B >= 1 and T >= 1, got batch size {list(stream.batch_size)}")
    if "observation" not in stream.keys():
        raise ValueError(f"stream: missing key 'observation' (keys: {sorted(stream.keys())})")
    entries = {}
    for key in ("observation", "state"):
        value = stream.get(key, None)
        if value is None:
            entries[key] = None
            continue
        if not isinstance(value, torch.Tensor) or value.dim() != 3 or not value.is_floating_point():
            shape = tuple(value.shape) if isinstance(value, torch.Tensor) else type(value).__name__
            raise ValueError(f"stream {key!r}: expected a floating tensor of shape (B, T, d), got {shape}")
        entries[key] = value
    observation, state = entries["observation"], entries["state"]
    if state is not None and state.dtype != observation.dtype:
        raise ValueError(f"stream 'state': expected dtype {observation.dtype}, got {state.dtype}")
    if state is not None:  # sparse labels: NaN rows on the unlabelled steps, never a partly NaN row
        labelled_rows(state, key="stream 'state'")
    return observation, state


class ParticleFilterPolicy(TensorDictModuleBase):
    """Run a :class:`~oldpf_td.modules.filter.ParticleFilter` one step per env step, as a torchrl policy.

    The particle cloud is recurrent state, handled like torchrl's ``LSTMModule``
    handles its hidden state: it is read at the root, ``("particles", "x")`` ``(N, d_x)``
    and ``("particles", "log_weight")`` ``(N,)`` per env, and the updated cloud is written
    under ``("next", "particles")`` so that ``step_mdp`` carries it to the next step (the
    keyed form of :mod:`~oldpf_td.modules.particle_state`, as in a window). Where ``"is_init"`` (from
    :class:`~torchrl.envs.transforms.InitTracker`) is set, the incoming cloud is
    replaced by a fresh draw from the filter's prior (the primer's zeros are only a
    placeholder), and the draw is written back at the root so that the recorded
    input state is the one the filter used. One ``pf.step`` then runs on the
    observation, and the policy writes the step's ``"estimate"`` ``(d_x,)``,
    ``"ess"``, ``"log_evidence"``, ``"resampled"`` and ``"degenerate"`` (scalars per
    env) at the root, with a zero dummy action ``(1,)``.

    The state's TensorDict has the env's batch ``[*batch]`` (the particles' axis ``N`` is
    inside its leaves), not ``[*batch, N]``: torchrl's ``TensorDictPrimer`` creates the
    nested TensorDicts with the env's batch size, so this is the shape its specs can hold;
    :meth:`particles` gives one step's cloud as the ``[*batch, N]`` TensorDict that
    :meth:`~oldpf_td.modules.filter.ParticleFilter.filter` takes.

    Prior draws happen only when some ``is_init`` is set, with one ``init_particles(B)``
    call, so a rollout from a reset draws random numbers in the same order as
    ``pf(stream)``. Gradients flow when the policy is called outside ``no_grad``.

    Args:
        particle_filter: the particle filter (kept as ``self.filter``).
        observation_key: where the observation is read.
        particles_key: the root key of the particle state (``"x"`` and ``"log_weight"``
            inside).
        action_key: where the dummy action is written.

    Raises:
        KeyError: at call time, if ``"is_init"`` or the particle state is missing
            (add ``InitTracker()`` and :meth:`make_tensordict_primer` to the env).

    >>> from torchrl.envs import Compose, InitTracker, TransformedEnv
    >>> from oldpf_td.modules.filter import build_filter
    >>> from oldpf_td.modules.linear_gaussian import identity_measurement, random_walk_dynamics
    >>> from oldpf_td.modules.priors import GaussianPrior
    >>> pf = build_filter(dynamics=random_walk_dynamics(2), measurement=identity_measurement(2),
    ...                   prior=GaussianPrior(torch.zeros(2), torch.eye(2)), num_particles=64)
    >>> policy = ParticleFilterPolicy(pf)
    >>> stream = TensorDict({"observation": torch.randn(3, 6, 2)}, [3, 6])
    >>> env = TransformedEnv(StreamEnv(stream), Compose(InitTracker(), policy.make_tensordict_primer()))
    >>> _ = torch.manual_seed(0)
    >>> with torch.no_grad():
    ...     rollout = env.rollout(6, policy)
    >>> rollout["estimate"].shape, rollout["particles", "x"].shape, policy.particles(rollout[:, 2]).batch_size
    (torch.Size([3, 6, 2]), torch.Size([3, 6, 64, 2]), torch.Size([3, 64]))
    >>> _ = torch.manual_seed(0)
    >>> with torch.no_grad():
    ...     outputs, _ = pf.filter(stream)
    >>> bool((rollout["estimate"] == outputs["estimate"]).all())
    True
    """

    def __init__(
        self,
        particle_filter: ParticleFilter,
        observation_key: NestedKey = "observation",
        particles_key: NestedKey = PARTICLES_KEY,
        action_key: NestedKey = "action",
    ) -> None:
        super().__init__()
        if not isinstance(particle_filter, ParticleFilter):
            raise ValueError(
                f"particle_filter: expected a ParticleFilter, got {type(particle_filter).__name__}"
            )
        self.filter = particle_filter
        self.observation_key = observation_key
        self.particles_key = particles_key
        self.x_key, self.log_weight_key = _inside(particles_key, "x"), _inside(particles_key, "log_weight")
        self.action_key = action_key
        self.output_keys = STEP_OUTPUT_KEYS
        self.in_keys = [observation_key, self.x_key, self.log_weight_key, "is_init"]
        self.out_keys = [
            *self.output_keys,
            action_key,
            self.x_key,
            self.log_weight_key,
            next_key(self.x_key),
            next_key(self.log_weight_key),
        ]

    def _dtype_device(self) -> tuple[torch.dtype, torch.device]:
        reference = self.filter._reference()
        if reference.numel():
            return reference.dtype, reference.device
        return torch.get_default_dtype(), torch.device("cpu")

    def _state_specs(self) -> dict[NestedKey, Unbounded]:
        n, dx = self.filter.num_particles, self.filter.state_dim
        dtype, device = self._dtype_device()
        return {
            self.x_key: Unbounded((n, dx), dtype=dtype, device=device),
            self.log_weight_key: Unbounded((n,), dtype=dtype, device=device),
        }

    @property
    def spec(self) -> Composite:
        """Specs (per env, no batch dims) of everything the policy writes.

        A collector reads it to pre-allocate its buffers instead of calling the
        policy once to discover its outputs (which would draw random numbers).
        """
        dtype, device = self._dtype_device()
        flag = Categorical(2, (), dtype=torch.bool, device=device)
        specs: dict[NestedKey, TensorSpec] = {
            "estimate": Unbounded((self.filter.state_dim,), dtype=dtype, device=device),
            "ess": Unbounded((), dtype=dtype, device=device),
            "log_evidence": Unbounded((), dtype=dtype, device=device),
            "resampled": flag,
            "degenerate": flag.clone(),
            self.action_key: Unbounded((1,), dtype=dtype, device=device),
        }
        for key, value in self._state_specs().items():
            specs[key] = value
            specs[next_key(key)] = value.clone()
        composite = Composite(device=device)
        for key, value in specs.items():
            composite[key] = value
        return composite

    def make_tensordict_primer(self) -> TensorDictPrimer:
        """A ``TensorDictPrimer`` declaring the particle state, ``(N, d_x)`` and ``(N,)`` per env.

        Append it to the env (with ``InitTracker()``) so the state appears in the
        env's specs and ``step_mdp`` carries it from ``"next"`` to the root. Its zero
        fill is a placeholder: the policy draws from the prior where ``is_init`` is set.

        >>> from oldpf_td.modules.filter import build_filter
        >>> from oldpf_td.modules.linear_gaussian import identity_measurement, random_walk_dynamics
        >>> from oldpf_td.modules.priors import GaussianPrior
        >>> pf = build_filter(dynamics=random_walk_dynamics(2), measurement=identity_measurement(2),
        ...                   prior=GaussianPrior(torch.zeros(2), torch.eye(2)), num_particles=8)
        >>> primer = ParticleFilterPolicy(pf).make_tensordict_primer()
        >>> primer.primers["particles", "x"].shape, primer.primers["particles", "log_weight"].shape
        (torch.Size([8, 2]), torch.Size([8]))
        """
        _, device = self._dtype_device()
        primers = Composite(device=device)
        for key, value in self._state_specs().items():
            primers[key] = value
        return TensorDictPrimer(primers, expand_specs=True)

    def particles(self, tensordict: TensorDictBase, next_state: bool = False) -> TensorDict:
        """The particle state of ``tensordict`` (batch ``[*batch]``) as a TensorDict of batch ``[*batch, N]``.

        Args:
            tensordict: e.g. one time slice ``batch[:, t]`` of a collected batch.
            next_state: read the state under ``"next"`` (after the step) instead of the
                root (before it).

        Returns:
            ``"x"`` and ``"log_weight"``, as :class:`~oldpf_td.modules.filter.ParticleFilter`
            takes them, e.g. to rerun a collected window with gradients from the state
            the collector started it from: ``pf.filter(batch, policy.particles(batch[:, 0]))``
            (what ``pf(batch)`` does). The leaves are made contiguous
            (:func:`~oldpf_td.modules.particle_state.particles_at`).
        """
        key = next_key(self.particles_key) if next_state else self.particles_key
        return particles_at(tensordict, 0, key)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """One filter step on every env of ``tensordict`` (any batch shape)."""
        keys = tensordict.keys(include_nested=True)
        for key, hint in ((self.x_key, "policy.make_tensordict_primer()"), ("is_init", "InitTracker()")):
            if key not in keys:
                raise KeyError(
                    f"ParticleFilterPolicy: missing key {key!r}; add {hint} to the env's transforms"
                )
        shape = tensordict.batch_size
        flat = tensordict.select(*self.in_keys).reshape(-1)
        batch = flat.batch_size[0]
        x, log_weight = flat.get(self.x_key), flat.get(self.log_weight_key)
        is_init = flat.get("is_init").reshape(batch)
        if bool(is_init.any()):
            fresh = self.filter.init_particles(batch)
            x = torch.where(is_init[:, None, None], fresh.get("x"), x)
            log_weight = torch.where(is_init[:, None], fresh.get("log_weight"), log_weight)
        particles = TensorDict(
            {"x": x, "log_weight": log_weight}, batch_size=[batch, self.filter.num_particles], device=x.device
        )
        root = TensorDict({"particles": particles}, batch_size=[batch], device=x.device)
        observation, observed = split_missing(flat.get(self.observation_key), self.observation_key)
        if observed is not None:
            root.set("observed", observed)
        root.set(self.filter.observation_key, observation)
        root = self.filter.step(root)
        new = root.get("particles")
        out = TensorDict(
            {key: root.get(key) for key in self.output_keys}, batch_size=[batch], device=x.device
        )
        out.set(self.action_key, torch.zeros(batch, 1, dtype=x.dtype, device=x.device))
        out.set(self.x_key, x)
        out.set(self.log_weight_key, log_weight)
        out.set(next_key(self.x_key), new.get("x"))
        out.set(next_key(self.log_weight_key), new.get("log_weight"))
        tensordict.update(out.reshape(shape))
        return tensordict


def _inside(key: NestedKey, leaf: str) -> tuple[str, ...]:
    return (*key, leaf) if isinstance(key, tuple) else (key, leaf)
