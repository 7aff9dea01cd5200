"""SAC with a state-value network (Haarnoja et al. 2018, the first version), as the
paper's published code trains it.

Twin soft Q networks regress on ``r + discount * V_target(s')``; a value network V
regresses on ``min(Q1, Q2)(s, a~) - alpha * log pi(a~|s)`` for a fresh action
``a~``; the policy minimises ``alpha * log pi(a~|s) - min(Q1, Q2)(s, a~)``; only V
has a slow target. The temperature is fixed and rewards are learned on their raw
scale. The same interface as :class:`early.sac.SAC`, so the replay, the query
rule and the evaluation are shared::

    sac = ValueSAC(obs_dim=4, action_dim=2, config=ValueSACConfig())
    action = sac.act(obs)
    losses = sac.update(replay.sample(128))
    errors = sac.td_errors(trajectory)   # what EARLY's uncertainty averages

Written with autograd and ``torch.optim.Adam``, one optimiser per network, in the
reference's order: the Q step, then V towards the updated Qs, then the policy,
then V's target.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from early.config import ValueSACConfig
from early.sac import Batch, Losses, policy_actions
from early.trajectory import Trajectory

_LOG_PROB_EPS = 1e-6  # the reference's guard in log(1 - tanh(u)^2 + eps)


def _mlp(inputs: int, hidden: int, outputs: int, last_init: float) -> nn.Sequential:
    net = nn.Sequential(nn.Linear(inputs, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU())
    last = nn.Linear(hidden, outputs)
    nn.init.uniform_(last.weight, -last_init, last_init)
    nn.init.uniform_(last.bias, -last_init, last_init)
    net.append(last)
    return net


class ClampedGaussianActor(nn.Module):
    """``a = tanh(mean + std * eps)`` with the log-std head clamped to a range.

    ``forward`` gives the mean and log-std before tanh, as :class:`early.sac.Actor`
    does, so the baselines that read the policy's spread work with either.
    """

    def __init__(self, obs_dim: int, action_dim: int, config: ValueSACConfig):
        super().__init__()
        self.config = config
        self.body = nn.Sequential(
            nn.Linear(obs_dim, config.hidden),
            nn.ReLU(),
            nn.Linear(config.hidden, config.hidden),
            nn.ReLU(),
        )
        self.mean = nn.Linear(config.hidden, action_dim)
        self.log_std = nn.Linear(config.hidden, action_dim)
        for head in (self.mean, self.log_std):
            nn.init.uniform_(head.weight, -config.last_layer_init, config.last_layer_init)
            nn.init.uniform_(head.bias, -config.last_layer_init, config.last_layer_init)

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        h = self.body(obs)
        log_std = self.log_std(h).clamp(self.config.log_std_min, self.config.log_std_max)
        return self.mean(h), log_std

    def sample(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """A reparameterised action and its log-probability per dimension, ``(B, A)``."""
        mean, log_std = self(obs)
        std = log_std.exp()
        pre_tanh = mean + std * torch.randn_like(mean)
        action = torch.tanh(pre_tanh)
        log_prob = (
            -0.5 * ((pre_tanh - mean) / std).square()
            - log_std
            - 0.5 * np.log(2 * np.pi)
            - torch.log(1 - action.square() + _LOG_PROB_EPS)
        )
        return action, log_prob

    def draw(self, obs: torch.Tensor) -> torch.Tensor:
        mean, log_std = self(obs)
        return torch.tanh(mean + log_std.exp() * torch.randn_like(mean))

    def deterministic(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self(obs)[0])


class QNetwork(nn.Module):
    """One soft Q network on ``[obs | action]``."""

    def __init__(self, obs_dim: int, action_dim: int, config: ValueSACConfig):
        super().__init__()
        self.net = _mlp(obs_dim + action_dim, config.hidden, 1, config.last_layer_init)

    def forward(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([obs, action], dim=-1)).squeeze(-1)


class ValueSAC:
    """The learner: policy, twin Q networks, the value network and its target."""

    def __init__(self, obs_dim: int, action_dim: int, config: ValueSACConfig):
        self.config = config
        hidden, init = config.hidden, config.last_layer_init
        self.actor = ClampedGaussianActor(obs_dim, action_dim, config)
        self.q1 = QNetwork(obs_dim, action_dim, config)
        self.q2 = QNetwork(obs_dim, action_dim, config)
        self.value = _mlp(obs_dim, hidden, 1, init)
        self.value_target = _mlp(obs_dim, hidden, 1, init)
        self.value_target.load_state_dict(self.value.state_dict())
        self.value_target.requires_grad_(False)
        lr = config.learning_rate
        self.optimizers = {
            "q1": torch.optim.Adam(self.q1.parameters(), lr=lr),
            "q2": torch.optim.Adam(self.q2.parameters(), lr=lr),
            "value": torch.optim.Adam(self.value.parameters(), lr=lr),
            "actor": torch.optim.Adam(self.actor.parameters(), lr=lr),
        }
        self.updates = 0

    def min_q(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return torch.min(self.q1(obs, action), self.q2(obs, action))

    def update(self, batch: Batch) -> Losses:
        """One step of each network, in the reference's order."""
        alpha = self.config.alpha
        obs, actions = batch.observations, batch.actions
        with torch.no_grad():
            target = batch.rewards + batch.discount * self.value_target(
                batch.next_observations
            ).squeeze(-1)
        q_losses = []
        for name, q in (("q1", self.q1), ("q2", self.q2)):
            loss = F.mse_loss(q(obs, actions), target)
            self._step(name, loss)
            q_losses.append(loss.detach())

        new_action, log_prob = self.actor.sample(obs)
        mean_log_prob = log_prob.mean(dim=-1)
        new_q = self.min_q(obs, new_action)
        value_target = (new_q - alpha * mean_log_prob).detach()
        self._step("value", F.mse_loss(self.value(obs).squeeze(-1), value_target))

        actor_loss = (alpha * mean_log_prob - new_q).mean()
        self._step("actor", actor_loss)

        with torch.no_grad():
            for target_p, p in zip(
                self.value_target.parameters(), self.value.parameters(), strict=True
            ):
                target_p.lerp_(p, self.config.tau)
        self.updates += 1
        with torch.no_grad():
            mean_q = self.min_q(obs, actions).mean()
        return Losses(
            critic=float(q_losses[0] + q_losses[1]),
            actor=float(actor_loss.detach()),
            alpha=alpha,
            mean_q=float(mean_q),
        )

    def _step(self, name: str, loss: torch.Tensor) -> None:
        optimizer = self.optimizers[name]
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()

    def update_and_act(self, batch: Batch, obs: np.ndarray) -> tuple[Losses, np.ndarray]:
        return self.update(batch), self.act(obs)

    def act(self, obs: np.ndarray, deterministic: bool = False) -> np.ndarray:
        return policy_actions(self.actor, obs, deterministic)

    def can_update(self, agent_steps: int, demo_steps: int, batch_size: int) -> bool:
        """Whether to update on buffers of this many agent and demo transitions: as the
        paper's code, once both together hold more than a batch."""
        return agent_steps + demo_steps > batch_size

    @torch.no_grad()
    def td_errors(self, trajectory: Trajectory) -> np.ndarray:
        """``r_t + gamma (1 - terminated_t) V_target(s_{t+1}) - min Q(s_t, a_t)`` per step."""
        obs = torch.as_tensor(trajectory.observations, dtype=torch.float32)
        actions = torch.as_tensor(trajectory.actions, dtype=torch.float32)
        rewards = torch.as_tensor(trajectory.rewards, dtype=torch.float32)
        not_done = torch.ones_like(rewards)
        not_done[-1] = 0.0 if trajectory.terminated else 1.0
        next_value = self.value_target(obs[1:]).squeeze(-1)
        errors = rewards + self.config.gamma * not_done * next_value - self.min_q(obs[:-1], actions)
        return errors.numpy()

    def checkpoint(self) -> dict[str, Any]:
        """What ``policy.pt`` holds of the learner: its state and the config that shapes it."""
        return {"sac_value": self.state_dict(), "sac_value_config": dataclasses.asdict(self.config)}

    def state_dict(self) -> dict:
        return {
            "actor": self.actor.state_dict(),
            "q1": self.q1.state_dict(),
            "q2": self.q2.state_dict(),
            "value": self.value.state_dict(),
            "value_target": self.value_target.state_dict(),
            "optimizers": {name: o.state_dict() for name, o in self.optimizers.items()},
            "updates": self.updates,
        }

    def load_state_dict(self, state: dict) -> None:
        self.actor.load_state_dict(state["actor"])
        self.q1.load_state_dict(state["q1"])
        self.q2.load_state_dict(state["q2"])
        self.value.load_state_dict(state["value"])
        self.value_target.load_state_dict(state["value_target"])
        for name, optimizer in self.optimizers.items():
            optimizer.load_state_dict(state["optimizers"][name])
        self.updates = int(state["updates"])
