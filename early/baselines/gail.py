"""GAIL (Ho & Ermon 2016): learn a reward that tells the demos from the agent, and RL on it.

A discriminator ``D(s, a)`` is trained to output 1 on demo transitions and 0 on the
agent's; the policy is rewarded ``-log(1 - D(s, a))`` (as the ``imitation`` library's
GAIL does) and never sees the environment's reward. The policy optimiser here is our
SAC on the agent's own replay (the paper's GAIL used TRPO, ``imitation`` uses PPO):
an off-policy generator, as in Kostrikov et al.'s DAC, so GAIL gets the same learner,
networks and update-to-data ratio as every other method. The environment's
termination is kept (a collision or the goal still ends the episode)::

    agent = GAILAgent.build(config, task)    # what `early train --method gail` uses
    agent.add_demo(demo)                     # expert data, for the discriminator only
    agent.add_transitions(obs, actions, rewards, next_obs, terminated)  # rewards unused
    losses = agent.update(generator)         # a discriminator step, then a SAC step
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
import torch
from torch.nn import functional as F

from early.agent import SACAgent
from early.baselines.networks import ScaledMLP
from early.config import GAILConfig, TrainConfig
from early.envs import ACTION_DIM, OBS_DIM, NavEnv, Task
from early.replay import DualReplay
from early.sac import SAC, Batch


class GAILAgent(SACAgent):
    """SAC on discriminator rewards; the demo buffer holds the expert data."""

    def __init__(
        self,
        sac: SAC,
        replay: DualReplay,
        batch_size: int,
        obs_high: np.ndarray,
        config: GAILConfig,
    ):
        super().__init__(sac, replay, batch_size)
        self.config = config
        scale = np.concatenate([1.0 / np.asarray(obs_high, dtype=np.float64), np.ones(ACTION_DIM)])
        self.discriminator = ScaledMLP(scale, 1, config.hidden)
        self.discriminator_optimizer = torch.optim.Adam(
            self.discriminator.parameters(), lr=config.learning_rate
        )
        self.discriminator_loss: float | None = None

    @classmethod
    def build(cls, config: TrainConfig, task: Task) -> GAILAgent:
        obs_high = NavEnv(task).observation_space.high
        sac = SAC(OBS_DIM, ACTION_DIM, obs_high, config.sac)
        replay = DualReplay(OBS_DIM, ACTION_DIM, config.buffer_capacity, config.sac.gamma)
        return cls(sac, replay, config.sac.batch_size, obs_high, config.gail)

    def logits(self, observations: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """``log D - log(1 - D)`` per transition, shape ``(B,)``; high means "demo-like"."""
        return self.discriminator(observations, actions).squeeze(-1)

    @torch.no_grad()
    def reward(self, observations: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """``-log(1 - D(s, a))`` = ``softplus(logit)``: positive, larger where demo-like."""
        return F.softplus(self.logits(observations, actions))

    def next_batch(self, generator: torch.Generator) -> Batch | None:
        """Agent transitions relabelled with the discriminator's reward, after its step."""
        agent, demo = self.replay.agent, self.replay.demo
        if len(agent) < self.batch_size or len(demo) == 0:
            return None
        batch = agent.gather(torch.randint(len(agent), (self.batch_size,), generator=generator))
        if self.sac.updates % self.config.discriminator_every == 0:
            expert = demo.gather(torch.randint(len(demo), (self.batch_size,), generator=generator))
            self._train_discriminator(batch, expert)
        return batch._replace(rewards=self.reward(batch.observations, batch.actions))

    def _train_discriminator(self, agent: Batch, expert: Batch) -> None:
        agent_logits = self.logits(agent.observations, agent.actions)
        expert_logits = self.logits(expert.observations, expert.actions)
        loss = F.binary_cross_entropy_with_logits(
            expert_logits, torch.ones_like(expert_logits)
        ) + F.binary_cross_entropy_with_logits(agent_logits, torch.zeros_like(agent_logits))
        self.discriminator_optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.discriminator_optimizer.step()
        self.discriminator_loss = loss.item()

    def state(self) -> dict[str, Any]:
        """SAC's resume state, and the discriminator's optimiser beside its weights."""
        optimizer = self.discriminator_optimizer.state_dict()
        return {**super().state(), "discriminator_optimizer": optimizer}

    def restore(self, state: dict[str, Any]) -> None:
        super().restore(state)
        self.discriminator.load_state_dict(state["checkpoint"]["discriminator"])
        self.discriminator_optimizer.load_state_dict(state["discriminator_optimizer"])

    def checkpoint(self) -> dict[str, Any]:
        # Keeps SACAgent's keys, so `early eval` re-evaluates a GAIL policy as it does SAC's.
        return {
            **super().checkpoint(),
            "discriminator": self.discriminator.state_dict(),
            "gail_config": dataclasses.asdict(self.config),
        }
