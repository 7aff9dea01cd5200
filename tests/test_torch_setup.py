"""Torch's process settings: thread count and denormal flushing."""

from __future__ import annotations

import re

import pytest
import torch

import early.torch_setup as torch_setup
from early.config import TrainConfig
from early.learner import Learner
from early.run_dir import RunDirectory
from early.torch_setup import configure_torch, threads_from_environment, torch_threads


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


def test_torch_threads_split_the_cores_for_the_learner_alone(monkeypatch: pytest.MonkeyPatch):
    roles = ("learner", "broker", "demonstrator", "actor")
    monkeypatch.delenv("EARLY_TORCH_THREADS", raising=False)
    monkeypatch.setattr(torch_setup, "usable_cores", lambda: 8)
    assert [torch_threads(role) for role in roles] == [4, 1, 1, 1]
    monkeypatch.setattr(torch_setup, "usable_cores", lambda: 1)
    assert [torch_threads(role) for role in roles] == [1, 1, 1, 1]
    monkeypatch.setenv("EARLY_TORCH_THREADS", "3")  # the user's choice, for every process
    assert [torch_threads(role) for role in roles] == [3, 3, 3, 3]


def test_an_inline_learner_takes_half_the_cores(monkeypatch: pytest.MonkeyPatch, tmp_path):
    monkeypatch.delenv("EARLY_TORCH_THREADS", raising=False)
    monkeypatch.setattr(torch_setup, "usable_cores", lambda: 2)
    Learner(TrainConfig(steps=1000, eval_episodes=10), RunDirectory(tmp_path), mode="inline")
    assert torch.get_num_threads() == 1
