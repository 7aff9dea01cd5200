"""The gymnasium environment of a nav task (one episode at a time)."""

from __future__ import annotations

from pathlib import Path
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np

from early.envs import dynamics
from early.envs.dynamics import ACTION_DIM, OBS_DIM
from early.envs.render import render_frame
from early.envs.task import Task, load_task


def random_action(rng: np.random.Generator) -> np.ndarray:
    """An action drawn uniformly from the action box: the exploration of the first
    ``random_steps``, one function so inline runs and actors draw it alike."""
    return rng.uniform(-1.0, 1.0, size=ACTION_DIM).astype(np.float32)


class NavEnv(gym.Env):
    """A point agent on a walled map; see ``SPEC`` section 1 for the dynamics.

    ``reset(options={"initial_state": [x, y, x_goal, y_goal]})`` starts from a
    given state, which is how a demonstrator answers a query::

        env = gymnasium.make("early/Nav1-v0")
        obs, info = env.reset(seed=0)
        obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, task: Task | str | Path = "nav-1", render_mode: str | None = None):
        self.task = load_task(task)
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be one of {self.metadata['render_modes']}")
        self.render_mode = render_mode
        width, height = self.task.size
        self.observation_space = gym.spaces.Box(
            low=np.zeros(OBS_DIM, dtype=np.float32),
            high=np.array([width, height, width, height], dtype=np.float32),
            dtype=np.float32,
        )
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(ACTION_DIM,), dtype=np.float32)
        self._walls = self.task.wall_array
        self._state = np.zeros((1, OBS_DIM), dtype=np.float32)
        self._steps = np.zeros(1, dtype=np.int64)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        initial = (options or {}).get("initial_state")
        if initial is None:
            self._state = self.task.sample_initial_states(self.np_random, 1)
        else:
            # validate the float32 state the env keeps: a float64 start just inside the map
            # or just off a wall can round onto the border or the wall
            initial = np.asarray(initial, dtype=np.float32)
            reason = dynamics.invalid_start_reason(self.task, initial)
            if reason is not None:
                raise ValueError(f"invalid initial_state: {reason}")
            self._state = initial.reshape(1, OBS_DIM).copy()
        self._steps[:] = 0
        return self._state[0].copy(), {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        action = np.asarray(action, dtype=np.float32).reshape(1, 2)
        state, reward, terminated, truncated = dynamics.step(
            self.task, self._walls, self._state, action, self._steps
        )
        self._state = state
        self._steps += 1
        success = bool(terminated[0]) and bool(reward[0] == dynamics.GOAL_REWARD)
        info = {"is_success": success}
        return state[0].copy(), float(reward[0]), bool(terminated[0]), bool(truncated[0]), info

    def render(self) -> np.ndarray | None:
        if self.render_mode == "rgb_array":
            return render_frame(self.task, self._state[0])
        return None
