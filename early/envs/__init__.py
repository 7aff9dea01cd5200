"""Nav tasks (maps as data), their gymnasium environment and a batched numpy version.

Importing :mod:`early` registers ``early/Nav1-v0``, ``early/Nav2-v0``,
``early/Nav3-v0`` and ``early/Nav-v0`` (which takes ``task=`` a name, path or Task).
"""

import gymnasium as gym

from early.envs.batched import BatchedNavEnv
from early.envs.dynamics import ACTION_DIM, OBS_DIM
from early.envs.nav import NavEnv, random_action
from early.envs.task import BUILTIN_TASKS, Task, TaskError, load_task, parse_task

__all__ = [
    "ACTION_DIM",
    "BUILTIN_TASKS",
    "OBS_DIM",
    "BatchedNavEnv",
    "NavEnv",
    "Task",
    "TaskError",
    "load_task",
    "parse_task",
    "random_action",
]


def _register() -> None:
    entries = {"early/Nav1-v0": "nav-1", "early/Nav2-v0": "nav-2", "early/Nav3-v0": "nav-3"}
    for env_id, task in entries.items():
        if env_id not in gym.registry:
            gym.register(env_id, entry_point="early.envs.nav:NavEnv", kwargs={"task": task})
    if "early/Nav-v0" not in gym.registry:
        gym.register("early/Nav-v0", entry_point="early.envs.nav:NavEnv")


_register()
