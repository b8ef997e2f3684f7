"""What subnormal floats cost on this CPU, and what flushing them saves.

    python benchmarks/subnormal.py

Times ``tanh``, ``exp`` and two products on 320,000 float32 values (one hidden layer of a
pre-training chunk: 50 members x 2 trajectories x 100 particles x 32 units) that are normal,
tiny (``x * x`` is subnormal) or subnormal, without and with
``oldpf_td.runtime.configure_cpu(flush_denormal=True)``, in one process, one thread.
"""

from __future__ import annotations

import time

import torch

from oldpf_td.runtime import configure_cpu

SIZE = 320_000


def _microseconds(op, x: torch.Tensor, calls: int = 100) -> float:
    op(x)
    started = time.perf_counter()
    for _ in range(calls):
        op(x)
    return (time.perf_counter() - started) / calls * 1e6


def _inputs() -> dict[str, torch.Tensor]:
    # Subnormals from their bit pattern: no arithmetic (flushed or not) makes them.
    subnormal = torch.full((SIZE,), 1 << 20, dtype=torch.int32).view(torch.float32)
    return {
        "normal (N(0, 1))": torch.randn(SIZE),
        "tiny (1e-19 N(0, 1))": 1e-19 * torch.randn(SIZE),
        "subnormal (1.5e-39)": subnormal,
    }


def main() -> None:
    ops = {"tanh": torch.tanh, "exp": torch.exp, "x * 1": lambda x: x * 1.0, "x * x": lambda x: x * x}
    print(f"torch {torch.__version__}, 1 thread, {SIZE:,} float32 values; microseconds per call")
    print("| input | flush | " + " | ".join(ops) + " |")
    print("| --- | --- | " + " | ".join("---" for _ in ops) + " |")
    for flush in (False, True):
        configure_cpu(1, flush_denormal=flush)
        for name, x in _inputs().items():
            times = " | ".join(f"{_microseconds(op, x):.0f}" for op in ops.values())
            print(f"| {name} | {flush} | {times} |", flush=True)


if __name__ == "__main__":
    main()
