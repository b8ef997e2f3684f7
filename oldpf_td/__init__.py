"""oldpf_td: online-learning differentiable particle filters as TorchRL/tensordict components."""

from __future__ import annotations

__version__ = "0.1.0"
