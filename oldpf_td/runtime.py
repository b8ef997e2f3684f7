"""Process-wide CPU settings of a run: torch's thread count, subnormal flushing, network kernels.

Arithmetic that reads or writes subnormal (denormal) floats, below about ``1.2e-38`` in
float32, takes a slow path on x86 CPUs: a product over 320,000 of them runs 14-24 times
slower than over normal numbers (``benchmarks/subnormal.py``). Flushing them to zero removes
that cost and changes only values that small. On the ``paper`` linear Gaussian variant the
oracle ran 15-25% faster with it, with bit-identical errors (``docs/speed.md``).
"""

from __future__ import annotations

import torch

from oldpf_td.modules.mlp_kernels import set_network_kernels

__all__ = ["configure_cpu"]


def configure_cpu(threads: int, flush_denormal: bool = True, network_kernels: str | None = None) -> bool:
    """Set subnormal flushing, then torch's CPU thread count (and the MLP kernels), for this process.

    Call it before the process computes anything with torch: threads of torch's
    pool inherit the flushing mode of the thread that starts them, so a pool
    started earlier keeps the old mode in its other threads.

    Args:
        threads: ``torch.set_num_threads``.
        flush_denormal: flush subnormal floats to zero (``torch.set_flush_denormal``).
        network_kernels: ``"fast"`` or ``"reference"``
            (:func:`~oldpf_td.modules.mlp_kernels.set_network_kernels`); ``None`` leaves them.

    Returns:
        Whether flushing is on (``False`` if asked but the CPU cannot).

    >>> configure_cpu(torch.get_num_threads(), flush_denormal=True)
    True
    >>> (torch.tensor([1e-39]) * 0.5).item()
    0.0
    >>> configure_cpu(torch.get_num_threads(), flush_denormal=False)
    False
    >>> (torch.tensor([1e-39]) * 0.5).item() > 0
    True
    """
    if threads < 1:
        raise ValueError(f"threads must be >= 1, got {threads}")
    if network_kernels is not None:
        set_network_kernels(network_kernels)
    flushing = bool(torch.set_flush_denormal(flush_denormal)) and flush_denormal
    torch.set_num_threads(threads)
    return flushing
