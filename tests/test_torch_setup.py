"""Torch's process settings: thread count and denormal flushing."""

from __future__ import annotations

import torch

from early.torch_setup import configure_torch


def test_configure_torch_sets_the_threads_and_flushes_denormals() -> None:
    smallest_normal = torch.finfo(torch.float32).tiny
    denormal = torch.tensor([smallest_normal], dtype=torch.float32) / 4
    torch.set_flush_denormal(False)
    assert float(denormal / 1) > 0.0  # the CPU keeps a denormal unless told not to

    assert configure_torch(1) == 1
    assert torch.get_num_threads() == 1
    assert float(denormal / 1) == 0.0
