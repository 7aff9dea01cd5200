"""Replay: ring buffer, demo buffer and the half-and-half batches."""

from __future__ import annotations

import numpy as np
import torch

from early.replay import DualReplay, TransitionBuffer
from early.trajectory import Trajectory


def transitions(n: int, start: float = 0.0):
    obs = np.arange(start, start + n, dtype=np.float32)[:, None].repeat(4, 1)
    return obs, np.zeros((n, 2)), np.full(n, -1.0), obs + 1, np.zeros(n)


def demo(length: int, marker: float = 500.0) -> Trajectory:
    obs = np.full((length + 1, 4), marker, dtype=np.float32)
    return Trajectory(
        obs,
        np.zeros((length, 2), np.float32),
        np.r_[np.full(length - 1, -1.0), 1000.0].astype(np.float32),
        True,
        False,
    )


def test_ring_buffer_overwrites_oldest():
    buf = TransitionBuffer(4, 2, capacity=5)
    buf.add(*transitions(3))
    buf.add(*transitions(4, start=10))
    assert len(buf) == 5
    kept = sorted(buf.observations[:, 0].tolist())
    assert kept == [2.0, 10.0, 11.0, 12.0, 13.0]


def test_batches_are_agent_only_until_demos_arrive_then_half_and_half():
    replay = DualReplay(4, 2, capacity=100)
    replay.add_agent(*transitions(50))
    batch = replay.sample(64, torch.Generator().manual_seed(0))
    assert (batch.observations[:, 0] < 500).all()
    replay.add_demo(demo(10))
    batch = replay.sample(64, torch.Generator().manual_seed(0))
    from_demo = (batch.observations[:, 0] == 500).sum().item()
    assert from_demo == 32
    assert batch.rewards.shape == (64,)


def test_demo_terminal_flag_only_on_last_step():
    replay = DualReplay(4, 2, capacity=100)
    replay.add_demo(demo(5))
    assert replay.demo.terminated[:5].tolist() == [0, 0, 0, 0, 1]


def test_demo_buffer_grows_and_keeps_every_demo():
    replay = DualReplay(4, 2, capacity=100)
    for i in range(40):
        replay.add_demo(demo(60, marker=float(i)))
    assert len(replay.demo) == 40 * 60 and replay.demo_episodes == 40
    markers = set(replay.demo.observations[: len(replay.demo), 0].tolist())
    assert markers == {float(i) for i in range(40)}


def test_ready_needs_one_batch_of_agent_data():
    replay = DualReplay(4, 2, capacity=1000)
    replay.add_demo(demo(200))
    assert not replay.ready(128)
    replay.add_agent(*transitions(128))
    assert replay.ready(128)
