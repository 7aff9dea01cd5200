"""Hindsight goal relabelling (Andrychowicz et al. 2017, the "future" strategy).

A finished roll-out is stored once more with other goals: for each step, ``k``
positions the agent reached at that step or later stand in for the goal, and the
rewards are recomputed as the task would have given them. A roll-out that never
reached the task's goal still teaches how to reach the places it did reach, which
is most of what a goal-conditioned critic must know::

    relabeller = HindsightRelabeller(goals_per_step=4, goal_radius=1.0, gamma=0.99, rng=rng)
    relabeller.add("actor-0", obs, actions, rewards, next_obs, terminated, ended)
    rows = relabeller.add(...)   # at an episode's last step: its relabelled transitions

Observations are ``(x, y, x_goal, y_goal)``. A step that crashed stays a crash
(the walls do not move with the goal); a step whose next position lies within
``goal_radius`` of its new goal ends there with the goal reward; every other step
costs the step reward and bootstraps.
"""

from __future__ import annotations

import numpy as np

from early.envs.dynamics import COLLISION_REWARD, GOAL_REWARD, STEP_REWARD

Columns = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]
"""Observations, actions, rewards, next observations, terminated, discounts."""


def relabel_episode(
    observations: np.ndarray,
    actions: np.ndarray,
    rewards: np.ndarray,
    next_observations: np.ndarray,
    goals_per_step: int,
    goal_radius: float,
    gamma: float,
    rng: np.random.Generator,
) -> Columns:
    """``goals_per_step`` relabelled copies of each of an episode's ``T`` steps, in step order.

    Step ``t``'s goals are the next positions of steps drawn uniformly from ``t..T-1``.
    """
    steps = len(rewards)
    t = np.repeat(np.arange(steps), goals_per_step)
    future = t + (rng.random(len(t)) * (steps - t)).astype(np.int64)
    goals = next_observations[future, :2]
    obs = observations[t].copy()
    next_obs = next_observations[t].copy()
    obs[:, 2:] = goals
    next_obs[:, 2:] = goals
    crashed = rewards[t] == COLLISION_REWARD
    distance = np.linalg.norm(next_obs[:, :2].astype(np.float64) - goals, axis=1)
    reached = ~crashed & (distance <= goal_radius)
    new_rewards = np.where(crashed, COLLISION_REWARD, np.where(reached, GOAL_REWARD, STEP_REWARD))
    terminated = (crashed | reached).astype(np.float32)
    return (
        obs,
        actions[t],
        new_rewards.astype(np.float32),
        next_obs,
        terminated,
        (gamma * (1.0 - terminated)).astype(np.float32),
    )


class HindsightRelabeller:
    """Holds each stream's running episode and relabels it when it ends.

    ``stream`` names whose steps they are (an actor's id), so that interleaved
    batches of several actors are each kept with their own episode. Steps of a
    stream whose end is never marked are dropped when the stream's next episode
    begins (its first observation is not the last next observation).
    """

    def __init__(
        self, goals_per_step: int, goal_radius: float, gamma: float, rng: np.random.Generator
    ):
        if goals_per_step < 1:
            raise ValueError(f"goals_per_step must be at least 1, got {goals_per_step}")
        self.goals_per_step = goals_per_step
        self.goal_radius = goal_radius
        self.gamma = gamma
        self.rng = rng
        self._episodes: dict[str, list[list[np.ndarray]]] = {}

    def add(
        self,
        stream: str,
        observations: np.ndarray,
        actions: np.ndarray,
        rewards: np.ndarray,
        next_observations: np.ndarray,
        ended: np.ndarray,
    ) -> Columns | None:
        """Record steps in order; return the relabelled transitions of every episode
        that ended among them (``None`` if none did)."""
        episode = self._episodes.setdefault(stream, [[], [], [], []])
        out: list[Columns] = []
        for i in range(len(rewards)):
            if episode[0] and not np.array_equal(episode[3][-1], observations[i]):
                episode = self._episodes[stream] = [[], [], [], []]  # the chain broke
            for column, value in zip(
                episode,
                (observations[i], actions[i], rewards[i], next_observations[i]),
                strict=True,
            ):
                column.append(value)
            if ended[i]:
                o, a, r, n = (np.asarray(c, dtype=np.float32) for c in episode)
                out.append(
                    relabel_episode(
                        o, a, r, n, self.goals_per_step, self.goal_radius, self.gamma, self.rng
                    )
                )
                episode = self._episodes[stream] = [[], [], [], []]
        if not out:
            return None
        return tuple(np.concatenate(parts) for parts in zip(*out, strict=True))  # type: ignore[return-value]
