"""Tests of the process-wide CPU settings (:mod:`oldpf_td.runtime`).

Flushing is a per-thread CPU mode, so each check runs in a fresh interpreter. With two
threads, an elementwise product over a large tensor of subnormals (made from their bit
pattern, so that no flushed arithmetic makes them) is split between the main thread and a
pool thread. After ``configure_cpu`` every element comes out zero, the pool thread's share
included; a pool started before it keeps the pool thread's share unflushed, which is why the
function must run first.
"""

from __future__ import annotations

import subprocess
import sys

import pytest
import torch

from oldpf_td.modules.mlp_kernels import set_network_kernels, uses_fast_kernels
from oldpf_td.runtime import configure_cpu

N = 4_000_000
_CHILD = """
import torch
from oldpf_td.runtime import configure_cpu
if {pool_first}:
    torch.set_num_threads(2)
    (torch.ones({n}) * 2.0).sum()
flushing = configure_cpu(2, flush_denormal={flush})
subnormal = torch.full(({n},), 1 << 20, dtype=torch.int32).view(torch.float32)  # about 1.5e-39
print(flushing, int(((subnormal * 1.0) != 0).sum()))
"""


def _nonzero_after(flush: bool, pool_first: bool) -> tuple[str, int]:
    code = _CHILD.format(flush=flush, pool_first=pool_first, n=N)
    child = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    flushing, nonzero = child.stdout.split()
    return flushing, int(nonzero)


@pytest.mark.parametrize("flush", [True, False])
def test_flushing_reaches_every_thread_of_the_pool(flush: bool) -> None:
    flushing, nonzero = _nonzero_after(flush, pool_first=False)
    assert flushing == str(flush)
    assert nonzero == (0 if flush else N)


def test_a_pool_started_earlier_keeps_its_threads_unflushed() -> None:
    flushing, nonzero = _nonzero_after(True, pool_first=True)
    assert flushing == "True"
    assert 0 < nonzero < N  # the main thread's share flushed, the pool thread's not


def test_configure_cpu_refuses_no_threads() -> None:
    with pytest.raises(ValueError, match="threads must be >= 1, got 0"):
        configure_cpu(0)


def test_configure_cpu_sets_the_network_kernels() -> None:
    threads = torch.get_num_threads()
    try:
        configure_cpu(threads, network_kernels="fast")
        assert uses_fast_kernels()
        configure_cpu(threads)  # None leaves the choice
        assert uses_fast_kernels()
        with pytest.raises(ValueError, match="'fastest'"):
            configure_cpu(threads, network_kernels="fastest")
    finally:
        set_network_kernels("reference")
    assert not uses_fast_kernels()
