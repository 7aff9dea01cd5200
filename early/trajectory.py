"""One whole episode: what a roll-out produces and what a demonstrator answers."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from early.envs import dynamics
from early.envs.task import Task


@dataclass
class Trajectory:
    """An episode of ``T`` steps from ``observations[0]``.

    ``observations`` is float32 ``(T + 1, 4)``, ``actions`` float32 ``(T, 2)``,
    ``rewards`` ``(T,)``; ``terminated`` and ``truncated`` describe the last step.
    """

    observations: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    terminated: bool
    truncated: bool

    @property
    def initial_state(self) -> np.ndarray:
        return self.observations[0]

    @property
    def length(self) -> int:
        return len(self.actions)

    @property
    def success(self) -> bool:
        return bool(self.terminated) and float(self.rewards[-1]) == dynamics.GOAL_REWARD

    @property
    def total_reward(self) -> float:
        return float(np.sum(self.rewards))


def replay(task: Task, initial_state: np.ndarray, actions: np.ndarray) -> Trajectory:
    """Roll ``actions`` through the exact dynamics from ``initial_state``.

    Stops early when the episode ends, so the result is always a valid episode of
    the task, whatever produced the actions (a planner, a person, a test).
    """
    walls = task.wall_array
    state = np.asarray(initial_state, dtype=np.float32).reshape(1, dynamics.OBS_DIM).copy()
    observations, taken, rewards = [state[0].copy()], [], []
    terminated = truncated = False
    for t, action in enumerate(np.asarray(actions, dtype=np.float32).reshape(-1, 2)):
        state, reward, term, trunc = dynamics.step(task, walls, state, action[None], np.array([t]))
        observations.append(state[0].copy())
        taken.append(np.clip(action, -1.0, 1.0))
        rewards.append(float(reward[0]))
        terminated, truncated = bool(term[0]), bool(trunc[0])
        if terminated or truncated:
            break
    return Trajectory(
        observations=np.asarray(observations, dtype=np.float32),
        actions=np.asarray(taken, dtype=np.float32).reshape(-1, 2),
        rewards=np.asarray(rewards, dtype=np.float32),
        terminated=terminated,
        truncated=truncated,
    )


class EpisodeRecorder:
    """Collects one roll-out step by step into a :class:`Trajectory`."""

    def __init__(self, first_observation: np.ndarray):
        self.observations = [first_observation]
        self.actions: list[np.ndarray] = []
        self.rewards: list[float] = []

    def record(self, action: np.ndarray, reward: float, next_observation: np.ndarray) -> None:
        self.actions.append(action)
        self.rewards.append(reward)
        self.observations.append(next_observation)

    def finish(self, terminated: bool, truncated: bool) -> Trajectory:
        return Trajectory(
            observations=np.asarray(self.observations, dtype=np.float32),
            actions=np.asarray(self.actions, dtype=np.float32),
            rewards=np.asarray(self.rewards, dtype=np.float32),
            terminated=terminated,
            truncated=truncated,
        )
