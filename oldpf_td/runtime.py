"""Process-wide CPU settings of a run: torch's thread count and subnormal flushing.

Subnormal (denormal) floats, below about ``1.2e-38`` in float32, take a slow path on x86
CPUs: ``tanh`` of a tensor of them runs about 50 times slower than of normal numbers. A
filter meets them where a saturated ``tanh`` (the bounded means and log-scales) passes back
a gradient of ``1 - tanh(r)**2`` that underflows, e.g. when the observations are much
larger than in pre-training (``docs/speed.md``). Flushing them to zero changes only values
that small; the runs measured with and without it gave bit-identical errors.
"""

from __future__ import annotations

import torch

__all__ = ["configure_cpu"]


def configure_cpu(threads: int, flush_denormal: bool = True) -> bool:
    """Set subnormal flushing, then torch's CPU thread count, for this process.

    Call it before the process computes anything with torch: threads of torch's
    pool inherit the flushing mode of the thread that starts them, so a pool
    started earlier keeps the old mode in its other threads.

    Args:
        threads: ``torch.set_num_threads``.
        flush_denormal: flush subnormal floats to zero (``torch.set_flush_denormal``).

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
    flushing = bool(torch.set_flush_denormal(flush_denormal)) and flush_denormal
    torch.set_num_threads(threads)
    return flushing
