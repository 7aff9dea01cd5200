"""Replay: ring buffer, demo buffer and the half-and-half batches."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from early.n_step import n_step_transitions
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
    buf.add(*transitions(3), np.full(3, 0.99))
    buf.add(*transitions(4, start=10), np.full(4, 0.99))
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


def test_one_step_rows_bootstrap_with_gamma_unless_terminal():
    replay = DualReplay(4, 2, capacity=100, gamma=0.9)
    obs, actions, rewards, next_obs, terminated = transitions(4)
    terminated[2] = 1.0
    replay.add_agent(obs, actions, rewards, next_obs, terminated)
    replay.add_demo(demo(3))
    assert replay.agent.discounts[:4].tolist() == pytest.approx([0.9, 0.9, 0.0, 0.9])
    assert replay.demo.discounts[:3].tolist() == pytest.approx([0.9, 0.9, 0.0])


def walk(n: int, start: float, terminated: bool) -> Trajectory:
    """An episode of ``n`` steps along a line, rewards 1, 2, ...: every row tells its step."""
    obs = np.arange(start, start + n + 1, dtype=np.float32)[:, None].repeat(4, 1)
    rewards = np.arange(1, n + 1, dtype=np.float32)
    return Trajectory(obs, np.zeros((n, 2), np.float32), rewards, terminated, not terminated)


def rows(buffer: TransitionBuffer) -> list[tuple[float, ...]]:
    """(obs, reward, next obs, terminated, discount) of every row, sorted."""
    n = len(buffer)
    columns = (
        buffer.observations[:n, 0],
        buffer.rewards[:n],
        buffer.next_observations[:n, 0],
        buffer.terminated[:n],
        buffer.discounts[:n],
    )
    return sorted(zip(*(c.tolist() for c in columns), strict=True))


def as_steps(episode: Trajectory):
    obs = episode.observations
    ended = np.zeros(episode.length, dtype=bool)
    ended[-1] = True
    terminated = ended & episode.terminated
    return obs[:-1], episode.actions, episode.rewards, obs[1:], terminated.astype(np.float32), ended


def test_n_step_rows_hold_the_return_the_state_m_steps_on_and_its_discount():
    replay = DualReplay(4, 2, capacity=100, gamma=0.5, n_step=2)
    replay.add_demo(walk(3, start=0.0, terminated=True))
    # (obs, return, s_{t+m}, terminated, discount): 1 + 0.5 * 2 then bootstrap 0.25 at s_2;
    # the last two returns end at the terminal step and do not bootstrap.
    assert rows(replay.demo) == [
        (0.0, 2.0, 2.0, 0.0, 0.25),
        (1.0, 3.5, 3.0, 1.0, 0.0),
        (2.0, 3.0, 3.0, 1.0, 0.0),
    ]
    agent = DualReplay(4, 2, capacity=100, gamma=0.5, n_step=2)
    agent.add_agent(*as_steps(walk(3, start=0.0, terminated=True)))
    assert rows(agent.agent) == rows(replay.demo)  # roll-out steps and demos alike


def test_n_step_chains_each_actors_steps_apart_however_their_batches_interleave():
    episodes = {"a0": walk(7, 0.0, False), "a1": walk(5, 100.0, True)}
    alone = DualReplay(4, 2, capacity=100, n_step=3)
    for episode in episodes.values():
        alone.add_agent(*as_steps(episode))
    mixed = DualReplay(4, 2, capacity=100, n_step=3)
    for lo in range(0, 7, 2):  # batches of two steps, the actors taking turns
        for actor, episode in episodes.items():
            steps = as_steps(episode)
            if lo < episode.length:
                mixed.add_agent(*(column[lo : lo + 2] for column in steps), stream=actor)
    assert len(mixed.agent) == 12 and rows(mixed.agent) == rows(alone.agent)


def test_a_break_in_a_stream_ends_the_returns_that_waited_there():
    # An episode cut off unmarked (say, its actor died and came back), then a new one.
    first, second = walk(4, 0.0, False), walk(2, 50.0, True)
    replay = DualReplay(4, 2, capacity=100, gamma=0.5, n_step=3)
    obs, actions, rewards, next_obs, terminated, _ = as_steps(first)
    replay.add_agent(obs[:3], actions[:3], rewards[:3], next_obs[:3], terminated[:3])
    replay.add_agent(*as_steps(second))
    expected = n_step_transitions(walk(3, 0.0, False), 3, 0.5)  # as if truncated at step 3
    got = [row for row in rows(replay.agent) if row[0] < 50]
    assert [row[1] for row in got] == pytest.approx(expected["n_returns"].tolist())
    assert [row[4] for row in got] == pytest.approx(expected["n_discounts"].tolist())
    assert len(replay.agent) == 5
