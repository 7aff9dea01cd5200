"""Torch's process settings: thread count and denormal flushing."""

from __future__ import annotations

import torch

from early.torch_setup import configure_torch


def test_configure_torch_sets_the_threads_and_flushes_denormals() -> None:
    # Other tests in this process may have configured torch already: start from the CPU's
    # default, which keeps denormals.
    torch.set_flush_denormal(False)
    denormal = torch.tensor([torch.finfo(torch.float32).tiny], dtype=torch.float32) / 4
    assert float(denormal / 1) > 0.0

    assert configure_torch(1) == 1
    assert torch.get_num_threads() == 1
    assert float(denormal / 1) == 0.0
