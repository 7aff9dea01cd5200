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
    action = agent.act(obs)                            # a roll-out's action
    action = agent.act_evaluated(obs, deterministic=True)  # the evaluated policy's
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Protocol

import numpy as np
import torch

from early.config import TrainConfig
from early.envs import ACTION_DIM, OBS_DIM, NavEnv, Task
from early.hindsight import HindsightRelabeller
from early.replay import DualReplay
from early.sac import SAC, Batch, Losses
from early.sac_value import ValueSAC
from early.trajectory import Trajectory


class Agent(Protocol):
    """The learning half of a run, whatever the method."""

    updates: int  # gradient steps taken so far
    # Whether the policy samples its actions (SAC). A protocol that scores the sampled
    # policy scores a deterministic one (BC, DDPG's actor without its noise) as it is.
    stochastic: bool

    def act(self, obs: np.ndarray, deterministic: bool = False) -> np.ndarray:
        """Actions for one observation ``(4,)`` or a batch ``(B, 4)``, float32 in [-1, 1]."""
        ...

    def act_evaluated(self, obs: np.ndarray, deterministic: bool = False) -> np.ndarray:
        """:meth:`act` with the policy the run evaluates and saves in ``policy.pt``; the
        same policy unless the agent keeps another for that (SAC's ``policy_average``)."""
        return self.act(obs, deterministic)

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


AgentFactory = Callable[[TrainConfig, Task], Agent]
"""Builds a method's agent from the run's config (``SACAgent.build``, ``BCAgent.build``...)."""


class SACAgent:
    """SAC on the dual replay (half agent, half demo): EARLY's learner and its SAC baselines.

    The learner is :class:`early.sac.SAC` or, with ``config.learner == "sac-value"``,
    the paper's :class:`early.sac_value.ValueSAC`, which starts updating as soon as
    both buffers together hold more than a batch (the other once the agent's does).
    """

    stochastic = True

    def __init__(self, sac: SAC | ValueSAC, replay: DualReplay, batch_size: int):
        self.sac = sac
        self.replay = replay
        self.batch_size = batch_size

    @classmethod
    def build(cls, config: TrainConfig, task: Task) -> SACAgent:
        gamma = getattr(config, config.sac_learner_section).gamma
        hindsight = None
        if config.hindsight_goals:
            rng = np.random.default_rng([config.seed, 0x4E5])
            hindsight = HindsightRelabeller(config.hindsight_goals, task.goal_radius, gamma, rng)
        if config.learner == "sac-value":
            settings = config.sac_value
            value_sac = ValueSAC(OBS_DIM, ACTION_DIM, settings)
            replay = DualReplay(
                OBS_DIM, ACTION_DIM, config.buffer_capacity, gamma, hindsight=hindsight
            )
            return cls(value_sac, replay, settings.batch_size)
        sac = SAC(OBS_DIM, ACTION_DIM, NavEnv(task).observation_space.high, config.sac)
        replay = DualReplay(
            OBS_DIM, ACTION_DIM, config.buffer_capacity, gamma, config.sac.n_step, hindsight
        )
        return cls(sac, replay, config.sac.batch_size)

    def td_errors(self, trajectory: Trajectory) -> np.ndarray:
        """Each step's TD error under the current networks (EARLY's uncertainty averages
        their magnitude): through the value target for ValueSAC, the twin critics for SAC."""
        return self.sac.td_errors(trajectory)

    @property
    def updates(self) -> int:
        return self.sac.updates

    def act(self, obs: np.ndarray, deterministic: bool = False) -> np.ndarray:
        return self.sac.act(obs, deterministic=deterministic)

    def act_evaluated(self, obs: np.ndarray, deterministic: bool = False) -> np.ndarray:
        if isinstance(self.sac, SAC):
            return self.sac.act_evaluated(obs, deterministic=deterministic)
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
        if not self.sac.can_update(len(self.replay.agent), len(self.replay.demo), self.batch_size):
            return None
        batch = self.replay.sample(self.batch_size, generator)
        if isinstance(self.sac, SAC) and self.sac.config.demo_bc > 0:
            from_demo = self.replay.demo_rows(self.batch_size)
            demo = torch.zeros(self.batch_size)
            demo[self.batch_size - from_demo :] = 1.0
            batch = batch._replace(demo=demo)
        return batch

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

    def state(self) -> dict[str, Any]:
        """What a resumed run needs of the agent: the learner's state and the agent buffer."""
        return {"checkpoint": self.checkpoint(), "replay": self.replay.state()}

    def restore(self, state: dict[str, Any]) -> None:
        """The inverse of :meth:`state` (the demo buffer is refilled by the learner)."""
        saved = state["checkpoint"]
        self.sac.load_state_dict(saved["sac_value" if "sac_value" in saved else "sac"])
        self.replay.restore(state["replay"])

    def checkpoint(self) -> dict[str, Any]:
        # The format `early eval` reads: the learner's state and the config that shapes it.
        return self.sac.checkpoint()
