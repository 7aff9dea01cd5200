"""Hindsight relabelling: goals the episode reached, rewards as the task would give them."""

from __future__ import annotations

import numpy as np
import pytest

from early.envs.dynamics import COLLISION_REWARD, GOAL_REWARD, STEP_REWARD
from early.hindsight import HindsightRelabeller, relabel_episode


def straight_episode(steps: int = 4, crash_last: bool = False):
    """An agent moving right by one per step from (1, 4), the task's goal far away."""
    xs = np.arange(steps + 1, dtype=np.float32) + 1.0
    positions = np.stack([xs, np.full_like(xs, 4.0)], axis=1)
    goal = np.float32([10.0, 16.0])
    observations = np.concatenate([positions, np.tile(goal, (steps + 1, 1))], axis=1)
    rewards = np.full(steps, STEP_REWARD, dtype=np.float32)
    next_observations = observations[1:].copy()
    if crash_last:
        rewards[-1] = COLLISION_REWARD
        next_observations[-1] = observations[-2]  # a crash leaves the agent where it was
    actions = np.tile(np.float32([1.0, 0.0]), (steps, 1))
    return observations[:-1], actions, rewards, next_observations


def test_each_step_gets_goals_it_or_a_later_step_reached_with_recomputed_rewards():
    obs, actions, rewards, next_obs = straight_episode()
    rng = np.random.default_rng(0)
    o, a, r, n, term, disc = relabel_episode(obs, actions, rewards, next_obs, 3, 1.0, 0.99, rng)
    assert len(r) == 12
    steps = np.repeat(np.arange(4), 3)
    np.testing.assert_array_equal(o[:, :2], obs[steps, :2])  # positions untouched
    np.testing.assert_array_equal(o[:, 2:], n[:, 2:])  # the goal is the same on both sides
    reached_x = o[:, 2]  # the goal's x is some later next position's x: 2..5, not before t
    assert ((reached_x >= obs[steps, 0] + 1) & (reached_x <= 5)).all()
    assert (o[:, 3] == 4.0).all()
    within = np.abs(n[:, 0] - o[:, 2]) <= 1.0
    np.testing.assert_array_equal(r, np.where(within, GOAL_REWARD, STEP_REWARD))
    np.testing.assert_array_equal(term, within.astype(np.float32))
    np.testing.assert_allclose(disc, 0.99 * (1 - term))
    np.testing.assert_array_equal(a, actions[steps])


def test_a_crash_stays_a_crash_whatever_the_goal():
    obs, actions, rewards, next_obs = straight_episode(crash_last=True)
    rng = np.random.default_rng(1)
    _, _, r, _, term, _ = relabel_episode(obs, actions, rewards, next_obs, 4, 1.0, 0.99, rng)
    last = slice(12, 16)  # the last step's four copies
    assert (r[last] == COLLISION_REWARD).all() and (term[last] == 1).all()


def test_the_relabeller_waits_for_each_streams_episode_end():
    obs, actions, rewards, next_obs = straight_episode()
    relabeller = HindsightRelabeller(2, 1.0, 0.99, np.random.default_rng(0))
    no_end = np.zeros(2, dtype=bool)
    assert relabeller.add("a", obs[:2], actions[:2], rewards[:2], next_obs[:2], no_end) is None
    assert relabeller.add("b", obs[:2], actions[:2], rewards[:2], next_obs[:2], no_end) is None
    end = np.array([False, True])
    rows = relabeller.add("a", obs[2:], actions[2:], rewards[2:], next_obs[2:], end)
    assert rows is not None and len(rows[2]) == 8  # stream a's four steps, twice each
    # Stream b's two steps are dropped when a new episode starts without b's end marked.
    fresh = straight_episode(2)
    rows = relabeller.add("b", *fresh, np.array([False, True]))
    assert rows is not None and len(rows[2]) == 4


def test_goals_per_step_must_be_positive():
    with pytest.raises(ValueError, match="at least 1"):
        HindsightRelabeller(0, 1.0, 0.99, np.random.default_rng(0))
