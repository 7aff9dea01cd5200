"""What the learner trains: an agent that acts, takes in data, updates and checkpoints.

The :class:`early.learner.Learner` owns the run (environment-step count, demo
store, evaluation, run directory); an :class:`Agent` owns the learning. EARLY and
its SAC baselines use :class:`SACAgent`; the other baselines bring their own
(``early/baselines/``)::

    agent = SACAgent.build(config, task)
    agent.add_transitions(obs, actions, rewards, next_obs, terminated)
    agent.add_demo(trajectory)
    losses = agent.update(generator)         # None until a batch can be drawn
    losses, action = agent.update_and_act(generator, obs)  # an inline step: both at once
    action = agent.act(obs, deterministic=True)
"""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np
import torch

from early.envs import NavEnv, Task
from early.replay import DualReplay
from early.sac import SAC, Batch, Losses
from early.trajectory import Trajectory

if TYPE_CHECKING:
    from early.train import TrainConfig

OBS_DIM, ACTION_DIM = 4, 2


class Agent(Protocol):
    """The learning half of a run, whatever the method."""

    updates: int  # gradient steps taken so far

    def act(self, obs: np.ndarray, deterministic: bool = False) -> np.ndarray:
        """Actions for one observation ``(4,)`` or a batch ``(B, 4)``, float32 in [-1, 1]."""
        ...

    def add_transitions(
        self,
        observations: np.ndarray,
        actions: np.ndarray,
        rewards: np.ndarray,
        next_observations: np.ndarray,
        terminated: np.ndarray,
        ended: np.ndarray | None = None,
        stream: str = "",
    ) -> None:
        """Roll-out steps, in order; ``ended`` marks the last step of an episode (if known).

        ``stream`` names whose steps these are (an actor's id): steps of one stream are
        in order, streams may interleave.
        """
        ...

    def add_demo(self, trajectory: Trajectory) -> None: ...

    def update(self, generator: torch.Generator) -> Losses | None:
        """One gradient step, or ``None`` while there is not enough data."""
        ...

    def update_and_act(
        self, generator: torch.Generator, obs: np.ndarray
    ) -> tuple[Losses | None, np.ndarray]:
        """:meth:`update`, then the roll-out action at one observation ``(4,)``: an inline
        step. Agents that subclass :class:`Agent` get these two calls; SAC does both in
        one (:meth:`early.sac.SAC.update_and_act`)."""
        return self.update(generator), self.act(obs)

    def checkpoint(self) -> dict[str, Any]:
        """What ``policy.pt`` holds of the agent (merged with the task and env step)."""
        ...


class SACAgent:
    """SAC on the dual replay (half agent, half demo): EARLY's learner and its SAC baselines."""

    def __init__(self, sac: SAC, replay: DualReplay, batch_size: int):
        self.sac = sac
        self.replay = replay
        self.batch_size = batch_size

    @classmethod
    def build(cls, config: TrainConfig, task: Task) -> SACAgent:
        sac = SAC(OBS_DIM, ACTION_DIM, NavEnv(task).observation_space.high, config.sac)
        replay = DualReplay(
            OBS_DIM, ACTION_DIM, config.buffer_capacity, config.sac.gamma, config.sac.n_step
        )
        return cls(sac, replay, config.sac.batch_size)

    @property
    def updates(self) -> int:
        return self.sac.updates

    def act(self, obs: np.ndarray, deterministic: bool = False) -> np.ndarray:
        return self.sac.act(obs, deterministic=deterministic)

    def add_transitions(
        self,
        observations: np.ndarray,
        actions: np.ndarray,
        rewards: np.ndarray,
        next_observations: np.ndarray,
        terminated: np.ndarray,
        ended: np.ndarray | None = None,
        stream: str = "",
    ) -> None:
        self.replay.add_agent(
            observations, actions, rewards, next_observations, terminated, ended, stream
        )

    def add_demo(self, trajectory: Trajectory) -> None:
        self.replay.add_demo(trajectory)

    def next_batch(self, generator: torch.Generator) -> Batch | None:
        """The batch of the next update, or ``None`` while there is not enough data."""
        if not self.replay.ready(self.batch_size):
            return None
        return self.replay.sample(self.batch_size, generator)

    def update(self, generator: torch.Generator) -> Losses | None:
        batch = self.next_batch(generator)
        return None if batch is None else self.sac.update(batch)

    def update_and_act(
        self, generator: torch.Generator, obs: np.ndarray
    ) -> tuple[Losses | None, np.ndarray]:
        batch = self.next_batch(generator)
        if batch is None:
            return None, self.act(obs)
        return self.sac.update_and_act(batch, obs)

    def checkpoint(self) -> dict[str, Any]:
        # The format `early eval` reads: the SAC state and the config that shapes it.
        return {"sac": self.sac.state_dict(), "sac_config": dataclasses.asdict(self.sac.config)}
