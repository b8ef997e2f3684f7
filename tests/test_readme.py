"""The README's quickstart runs as written, and its filter's evidence matches the Kalman filter's."""

from __future__ import annotations

import pytest
import torch
from docblocks import README, python_blocks

from oldpf_td.data.kalman import kalman_filter


def _quickstart() -> str:
    blocks = python_blocks(README, under="## Quickstart")
    assert blocks, "README: no python block under '## Quickstart'"
    return "\n" * (blocks[0].line - 1) + blocks[0].code.replace("print(", "_ = (")


@pytest.mark.usefixtures("single_thread")
def test_the_quickstart_runs_and_estimates_the_exact_log_likelihood():
    torch.manual_seed(0)
    names: dict = {}
    exec(compile(_quickstart(), str(README), "exec"), names)
    estimate = names["out"]["log_evidence"].sum(-1)
    exact = kalman_filter(names["params"], names["stream"]["observation"]).log_likelihood
    # 2,000 particles over 100 steps (measured on seeds 0-2, 24 streams): the estimate sits
    # below the exact value (log Z-hat is biased low) by a median 0.6 nats, with a spread of
    # about 1 nat and a heavy left tail (one stream at -3.8). A wrong model is tens of nats off.
    difference = estimate - exact
    assert -1.5 < difference.median().item() < 0.5
    assert difference.abs().max().item() < 6.0
