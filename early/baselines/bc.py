"""Behaviour cloning: regress the policy on the demos' actions, nothing else.

The policy is SAC's actor network (so BC and the RL methods share an architecture),
trained on the 60 up-front demos by mean squared error between its deterministic
action ``tanh(mean)`` and the demonstrated action. BC never learns from its own
roll-outs; it still steps the environment at one update per step so that its
learning curve shares the x-axis of every other method::

    agent = BCAgent.build(config, task)      # what `early train --method bc` uses
    agent.add_demo(demo)
    losses = agent.update(generator)         # one step on a batch of demo transitions
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
import torch
from torch.nn import functional as F

from early.agent import Agent
from early.config import BCConfig, TrainConfig
from early.envs import ACTION_DIM, OBS_DIM, NavEnv, Task
from early.replay import DualReplay
from early.sac import Actor, Losses
from early.trajectory import Trajectory


class BCAgent(Agent):
    """A deterministic policy fitted to the demo transitions."""

    stochastic = False

    def __init__(self, actor: Actor, config: BCConfig):
        self.actor = actor
        self.config = config
        self.optimizer = torch.optim.Adam(
            actor.parameters(), lr=config.learning_rate, weight_decay=config.weight_decay
        )
        # Only the demo half of the dual replay is used; the agent half stays minimal.
        self.replay = DualReplay(OBS_DIM, ACTION_DIM, capacity=1)
        self.updates = 0

    @classmethod
    def build(cls, config: TrainConfig, task: Task) -> BCAgent:
        obs_high = NavEnv(task).observation_space.high
        return cls(Actor(OBS_DIM, ACTION_DIM, config.sac.hidden, obs_high), config.bc)

    @torch.no_grad()
    def act(self, obs: np.ndarray, deterministic: bool = False) -> np.ndarray:
        # A cloned policy is deterministic: its roll-outs are the policy it would be scored as.
        obs_t = torch.as_tensor(np.asarray(obs, dtype=np.float32))
        action = self.actor.deterministic(obs_t.reshape(-1, OBS_DIM)).numpy()
        return action[0] if obs_t.ndim == 1 else action

    def add_transitions(self, *transitions: Any, **_: Any) -> None:
        """Roll-outs are not learned from."""

    def add_demo(self, trajectory: Trajectory) -> None:
        self.replay.add_demo(trajectory)

    def update(self, generator: torch.Generator) -> Losses | None:
        demo = self.replay.demo
        if len(demo) == 0:
            return None
        batch = demo.gather(
            torch.randint(len(demo), (self.config.batch_size,), generator=generator)
        )
        loss = F.mse_loss(self.actor.deterministic(batch.observations), batch.actions)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()
        self.updates += 1
        return Losses(critic=None, actor=loss.item(), alpha=None, mean_q=None)  # type: ignore[arg-type]

    def state(self) -> dict[str, Any]:
        """What a resumed run needs: the policy, its optimiser and the step count (the
        demos come back from ``demos.sqlite``)."""
        return {
            "actor": self.actor.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "updates": self.updates,
        }

    def restore(self, state: dict[str, Any]) -> None:
        self.actor.load_state_dict(state["actor"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.updates = state["updates"]

    def checkpoint(self) -> dict[str, Any]:
        return {
            "bc": self.actor.state_dict(),
            "bc_hidden": self.actor.mean.in_features,
            "bc_config": dataclasses.asdict(self.config),
        }

    @classmethod
    def from_checkpoint(cls, checkpoint: dict[str, Any], task: Task) -> BCAgent:
        """The agent a ``policy.pt`` of a BC run holds (for ``early eval``)."""
        obs_high = NavEnv(task).observation_space.high
        actor = Actor(OBS_DIM, ACTION_DIM, checkpoint["bc_hidden"], obs_high)
        actor.load_state_dict(checkpoint["bc"])
        return cls(actor, BCConfig(**checkpoint["bc_config"]))
