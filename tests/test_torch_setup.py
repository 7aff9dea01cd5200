"""Torch's process settings: thread count and denormal flushing."""

from __future__ import annotations

import re

import pytest
import torch

from early.torch_setup import configure_torch, threads_from_environment


def test_configure_torch_sets_the_threads_and_flushes_denormals() -> None:
    # Other tests in this process may have configured torch already: start from the CPU's
    # default, which keeps denormals.
    torch.set_flush_denormal(False)
    denormal = torch.tensor([torch.finfo(torch.float32).tiny], dtype=torch.float32) / 4
    assert float(denormal / 1) > 0.0

    assert configure_torch(1) == 1
    assert torch.get_num_threads() == 1
    assert float(denormal / 1) == 0.0


def test_the_thread_count_in_the_environment_is_read_and_checked(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    for value, threads in (("3", 3), (" 2 ", 2), ("0", None), ("", None)):
        monkeypatch.setenv("EARLY_TORCH_THREADS", value)
        assert threads_from_environment() == threads
    monkeypatch.delenv("EARLY_TORCH_THREADS")
    assert threads_from_environment() is None
    for bad in ("two", "-1", "1.5"):
        monkeypatch.setenv("EARLY_TORCH_THREADS", bad)
        with pytest.raises(ValueError, match=f"got '{re.escape(bad)}'"):
            threads_from_environment()
