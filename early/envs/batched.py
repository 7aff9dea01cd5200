"""B nav episodes stepped at once in numpy, with the single env's exact dynamics."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from early.envs import dynamics
from early.envs.task import Task, load_task


class BatchedNavEnv:
    """B independent episodes of one task, for evaluation and fast roll-outs.

    Episodes that end stay ended (their state frozen, ``done`` set) until
    :meth:`reset` restarts them, so a caller can run a fixed set of starts to the
    end::

        env = BatchedNavEnv("nav-1", num_envs=1000, seed=0)
        obs = env.reset(initial_states=test_starts)
        while not env.done.all():
            obs, reward, terminated, truncated = env.step(policy(obs))
    """

    def __init__(self, task: Task | str | Path, num_envs: int, seed: int | None = None):
        self.task = load_task(task)
        self.num_envs = num_envs
        self.rng = np.random.default_rng(seed)
        self._walls = self.task.wall_array
        self.states = np.zeros((num_envs, 4), dtype=np.float32)
        self.steps = np.zeros(num_envs, dtype=np.int64)
        self.done = np.ones(num_envs, dtype=bool)

    def reset(
        self, initial_states: np.ndarray | None = None, mask: np.ndarray | None = None
    ) -> np.ndarray:
        """Restart the episodes in ``mask`` (all by default) from given or sampled states."""
        mask = np.ones(self.num_envs, dtype=bool) if mask is None else np.asarray(mask, bool)
        count = int(mask.sum())
        if initial_states is None:
            initial_states = self.task.sample_initial_states(self.rng, count)
        initial_states = np.asarray(initial_states, dtype=np.float32).reshape(count, 4)
        if not dynamics.valid_starts(self.task, initial_states).all():
            # Slow path only to name the offending start.
            for state in initial_states:
                reason = dynamics.invalid_start_reason(self.task, state)
                if reason is not None:
                    raise ValueError(f"invalid initial state: {reason}")
        self.states[mask] = initial_states
        self.steps[mask] = 0
        self.done[mask] = False
        return self.states.copy()

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Step the running episodes; ended ones get reward 0 and keep their state."""
        next_states, rewards, terminated, truncated = dynamics.step(
            self.task, self._walls, self.states, actions, self.steps
        )
        running = ~self.done
        self.states = np.where(running[:, None], next_states, self.states)
        rewards = np.where(running, rewards, 0.0)
        terminated &= running
        truncated &= running
        self.steps += running
        self.done |= terminated | truncated
        return self.states.copy(), rewards, terminated, truncated
