"""DDPG from demonstrations (Vecerik et al. 2017, "DDPGfD"), on the nav tasks.

DDPG (a deterministic actor, one critic, slow targets) with four additions, all
for learning from a few demos kept in the buffer from the start:

1. The demos are in the replay before the first step and are never dropped.
2. The critic regresses on the 1-step target and on an n-step return
   ``G = r_t + gamma r_{t+1} + ... + gamma^{m-1} r_{t+m-1} + gamma^m Q'(s_{t+m}, pi'(s_{t+m}))``
   with ``m = min(n, steps left in the episode)`` (no bootstrap after a terminal step),
   so the sparse goal reward reaches the start of a demo in a few updates.
3. L2 regularisation of actor and critic weights.
4. Prioritised replay (Schaul et al.): transition ``i`` is drawn with probability
   ``p_i^alpha / sum_j p_j^alpha``, ``p_i = delta_i^2 + lambda_3 |grad_a Q(s_i, a_i)|^2 +
   epsilon + epsilon_D [i is a demo]``, and its loss is weighted by the importance weight
   ``(N P(i))^-beta`` (normalised by the batch's largest). ``epsilon_D`` is the demo bonus.

::

    agent = DDPGLfD.build(config, task)      # what `early train --method ddpg-lfd` uses
    agent.add_demo(demo)
    agent.add_transitions(obs, actions, rewards, next_obs, terminated, ended)
    losses = agent.update(generator)
"""

from __future__ import annotations

import copy
import dataclasses
from typing import Any

import numpy as np
import torch

from early.agent import Agent
from early.baselines.networks import ScaledMLP
from early.config import DDPGLfDConfig, TrainConfig
from early.envs import ACTION_DIM, OBS_DIM, NavEnv, Task
from early.n_step import NStepStreams, n_step_transitions
from early.sac import Losses
from early.trajectory import Trajectory

# --------------------------------------------------------------------------- n-step returns

FIELDS = {  # name -> width of one n-step transition's fields
    "observations": OBS_DIM,
    "actions": ACTION_DIM,
    "rewards": 0,
    "next_observations": OBS_DIM,
    "terminated": 0,
    "n_returns": 0,  # sum_{k<m} gamma^k r_{t+k}
    "n_observations": OBS_DIM,  # s_{t+m}
    "n_discounts": 0,  # gamma^m, or 0 when step t+m-1 was terminal
}


# --------------------------------------------------------------------------- prioritised replay


class _Table:
    """Columns of n-step transitions and their priorities: a ring, or a table that grows."""

    def __init__(self, capacity: int, ring: bool):
        self.ring = ring
        self.columns = {
            name: torch.zeros((capacity, width) if width else (capacity,))
            for name, width in FIELDS.items()
        }
        self.priorities = torch.zeros(capacity)
        self.size = 0
        self._next = 0

    @property
    def capacity(self) -> int:
        return len(self.priorities)

    def add(self, rows: dict[str, np.ndarray], priority: float) -> None:
        n = len(rows["rewards"])
        if not self.ring and self.size + n > self.capacity:
            self._grow(self.size + n)
        index = (self._next + torch.arange(n)) % self.capacity
        for name, column in self.columns.items():
            column[index] = torch.as_tensor(rows[name])
        self.priorities[index] = priority
        self._next = (self._next + n) % self.capacity if self.ring else self._next + n
        self.size = min(self.size + n, self.capacity)

    def state(self) -> dict[str, Any]:
        return {
            "columns": {name: column[: self.size].clone() for name, column in self.columns.items()},
            "priorities": self.priorities[: self.size].clone(),
            "next": self._next,
        }

    def restore(self, state: dict[str, Any]) -> None:
        size = len(state["priorities"])
        if size > self.capacity:
            if self.ring:
                raise ValueError(f"{size} rows do not fit a buffer of {self.capacity}")
            self._grow(size)
        for name, column in self.columns.items():
            column[:size] = state["columns"][name]
        self.priorities.zero_()
        self.priorities[:size] = state["priorities"]
        self.size, self._next = size, int(state["next"])

    def _grow(self, needed: int) -> None:
        capacity = max(2 * self.capacity, needed)
        for name, column in self.columns.items():
            grown = torch.zeros((capacity, *column.shape[1:]))
            grown[: self.size] = column[: self.size]
            self.columns[name] = grown
        grown = torch.zeros(capacity)
        grown[: self.size] = self.priorities[: self.size]
        self.priorities = grown


class PrioritisedReplay:
    """The demos (kept for good) and the agent's ring buffer, sampled together by priority.

    New transitions enter at the largest priority seen so far, so each is replayed at
    least once soon; demos always keep ``demo_bonus`` on top of their TD priority::

        replay = PrioritisedReplay(capacity=1_000_000, alpha=0.3, epsilon=1e-3, demo_bonus=1.0)
        replay.add(n_step_transitions(demo, 10, 0.99), demo=True)
        index, weights, batch = replay.sample(128, beta=1.0)
        replay.update_priorities(index, td_errors**2)
    """

    def __init__(self, capacity: int, alpha: float, epsilon: float, demo_bonus: float):
        self.demo = _Table(1024, ring=False)
        self.agent = _Table(capacity, ring=True)
        self.alpha = alpha
        self.epsilon = epsilon
        self.demo_bonus = demo_bonus
        self.max_priority = 1.0

    def __len__(self) -> int:
        return self.demo.size + self.agent.size

    def add(self, rows: dict[str, np.ndarray], demo: bool) -> None:
        if len(rows["rewards"]) == 0:
            return
        bonus = self.demo_bonus if demo else 0.0
        (self.demo if demo else self.agent).add(rows, self.max_priority + bonus)

    def state(self) -> dict[str, Any]:
        """Both tables with their priorities, demos included: their priorities moved as
        they were replayed, so the demos a resumed learner adds again are replaced."""
        return {
            "demo": self.demo.state(),
            "agent": self.agent.state(),
            "max_priority": self.max_priority,
        }

    def restore(self, state: dict[str, Any]) -> None:
        self.demo.restore(state["demo"])
        self.agent.restore(state["agent"])
        self.max_priority = state["max_priority"]

    def probabilities(self) -> torch.Tensor:
        """``P(i)`` over the demos, then the agent's transitions, shape ``(len(self),)``."""
        priorities = torch.cat(
            [self.demo.priorities[: self.demo.size], self.agent.priorities[: self.agent.size]]
        )
        scaled = priorities.pow(self.alpha)
        return scaled / scaled.sum()

    def sample(
        self, batch_size: int, beta: float, generator: torch.Generator | None = None
    ) -> tuple[torch.Tensor, torch.Tensor, dict[str, torch.Tensor]]:
        """Indices (demos first), normalised importance weights and the batch's columns."""
        probabilities = self.probabilities()
        index = torch.multinomial(probabilities, batch_size, replacement=True, generator=generator)
        weights = (len(probabilities) * probabilities[index]).pow(-beta)
        weights = weights / weights.max()
        from_demo = index < self.demo.size
        agent_index = (index - self.demo.size).clamp(min=0)
        demo_index = index.clamp(max=max(self.demo.size - 1, 0))
        batch = {
            name: torch.where(
                from_demo.view(-1, *([1] * (column.dim() - 1))),
                self.demo.columns[name][demo_index],
                column[agent_index],
            )
            for name, column in self.agent.columns.items()
        }
        batch["is_demo"] = from_demo.float()
        return index, weights, batch

    def update_priorities(self, index: torch.Tensor, td_priorities: torch.Tensor) -> None:
        """Set ``p_i = td_priority_i + epsilon (+ demo_bonus for demos)`` for the sampled ``i``."""
        from_demo = index < self.demo.size
        priorities = td_priorities.detach() + self.epsilon
        self.max_priority = max(self.max_priority, float(priorities.max()))
        demo_index = index[from_demo]
        self.demo.priorities[demo_index] = priorities[from_demo] + self.demo_bonus
        self.agent.priorities[index[~from_demo] - self.demo.size] = priorities[~from_demo]


# --------------------------------------------------------------------------- the agent


class DDPGLfD(Agent):
    """DDPG with demos, n-step returns, L2 regularisation and prioritised replay."""

    stochastic = False

    def __init__(self, obs_high: np.ndarray, config: DDPGLfDConfig, capacity: int, seed: int):
        self.config = config
        obs_scale = 1.0 / np.asarray(obs_high, dtype=np.float64)
        critic_scale = np.concatenate([obs_scale, np.ones(ACTION_DIM)])
        self.actor = ScaledMLP(obs_scale, ACTION_DIM, config.hidden)
        self.critic = ScaledMLP(critic_scale, 1, config.hidden)
        self.actor_target = ScaledMLP(obs_scale, ACTION_DIM, config.hidden)
        self.critic_target = ScaledMLP(critic_scale, 1, config.hidden)
        for online, target in ((self.actor, self.actor_target), (self.critic, self.critic_target)):
            target.load_state_dict(online.state_dict())
            target.requires_grad_(False)
        # Adam's weight decay adds l2 * theta to the gradient: the L2 term of the DDPGfD loss.
        self.actor_optimizer = torch.optim.Adam(
            self.actor.parameters(), lr=config.actor_learning_rate, weight_decay=config.l2
        )
        self.critic_optimizer = torch.optim.Adam(
            self.critic.parameters(), lr=config.critic_learning_rate, weight_decay=config.l2
        )
        self.replay = PrioritisedReplay(
            capacity, config.priority_alpha, config.priority_epsilon, config.demo_bonus
        )
        self.n_step = NStepStreams(config.n_step, config.gamma)
        self.noise = np.random.default_rng([seed, 0xDD])
        self.updates = 0

    @classmethod
    def build(cls, config: TrainConfig, task: Task) -> DDPGLfD:
        obs_high = NavEnv(task).observation_space.high
        return cls(obs_high, config.ddpg_lfd, config.buffer_capacity, config.seed)

    def policy(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.actor(obs))

    def q(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return self.critic(obs, action).squeeze(-1)

    def target_q(self, obs: torch.Tensor) -> torch.Tensor:
        """``Q'(s, pi'(s))``: the slow targets' value of their own action."""
        return self.critic_target(obs, torch.tanh(self.actor_target(obs))).squeeze(-1)

    @torch.no_grad()
    def act(self, obs: np.ndarray, deterministic: bool = False) -> np.ndarray:
        obs_t = torch.as_tensor(np.asarray(obs, dtype=np.float32))
        action = self.policy(obs_t.reshape(-1, OBS_DIM)).numpy()
        if not deterministic:
            action = action + self.noise.normal(0.0, self.config.exploration_std, action.shape)
            action = np.clip(action, -1.0, 1.0).astype(np.float32)
        return action[0] if obs_t.ndim == 1 else action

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
        """Steps in order; without ``ended``, a batch's last step is taken as its episode's end."""
        n = len(rewards)
        if ended is None:
            ended = np.arange(n) == n - 1
        rows = self.n_step.add(
            stream, observations, actions, rewards, next_observations, terminated, ended
        )
        if len(rows["rewards"]):
            self.replay.add(rows, demo=False)

    def add_demo(self, trajectory: Trajectory) -> None:
        self.replay.add(n_step_transitions(trajectory, self.config.n_step, self.config.gamma), True)

    def update(self, generator: torch.Generator) -> Losses | None:
        config = self.config
        if len(self.replay) < config.batch_size:
            return None
        index, weights, b = self.replay.sample(config.batch_size, config.priority_beta, generator)
        scale = config.reward_scale

        with torch.no_grad():
            next_q = self.target_q(b["next_observations"])
            one_step = scale * b["rewards"] + config.gamma * (1.0 - b["terminated"]) * next_q
            n_step = scale * b["n_returns"] + b["n_discounts"] * self.target_q(b["n_observations"])

        actions = b["actions"].clone().requires_grad_(True)
        q = self.q(b["observations"], actions)
        td = one_step - q
        critic_loss = (weights * (td.pow(2) + config.n_step_weight * (n_step - q).pow(2))).mean()
        # |grad_a Q(s_i, a_i)|^2 enters the priority (the actor's learning signal there).
        (action_gradient,) = torch.autograd.grad(q.sum(), actions, retain_graph=True)
        self.critic_optimizer.zero_grad(set_to_none=True)
        critic_loss.backward()
        self.critic_optimizer.step()

        self.critic.requires_grad_(False)
        actor_loss = -self.q(b["observations"], self.policy(b["observations"])).mean()
        self.actor_optimizer.zero_grad(set_to_none=True)
        actor_loss.backward()
        self.actor_optimizer.step()
        self.critic.requires_grad_(True)

        gradient_norm = action_gradient.pow(2).sum(-1)
        priorities = td.detach().pow(2) + config.action_gradient_weight * gradient_norm
        self.replay.update_priorities(index, priorities)
        with torch.no_grad():
            for online, target in (
                (self.actor, self.actor_target),
                (self.critic, self.critic_target),
            ):
                torch._foreach_lerp_(
                    list(target.parameters()), list(online.parameters()), config.tau
                )
        self.updates += 1
        return Losses(
            critic=critic_loss.item(),
            actor=actor_loss.item(),
            alpha=None,  # type: ignore[arg-type]
            mean_q=q.detach().mean().item(),
        )

    def state(self) -> dict[str, Any]:
        """What a resumed run needs: networks, optimisers, the whole replay with its
        priorities, the n-step returns still open, the exploration noise and the count."""
        return {
            "checkpoint": self.checkpoint(),
            "actor_optimizer": self.actor_optimizer.state_dict(),
            "critic_optimizer": self.critic_optimizer.state_dict(),
            "replay": self.replay.state(),
            "n_step": copy.deepcopy(self.n_step),
            "noise": self.noise.bit_generator.state,
            "updates": self.updates,
        }

    def restore(self, state: dict[str, Any]) -> None:
        networks = state["checkpoint"]["ddpg_lfd"]
        for name in ("actor", "critic", "actor_target", "critic_target"):
            getattr(self, name).load_state_dict(networks[name])
        self.actor_optimizer.load_state_dict(state["actor_optimizer"])
        self.critic_optimizer.load_state_dict(state["critic_optimizer"])
        self.replay.restore(state["replay"])
        self.n_step = state["n_step"]
        self.noise.bit_generator.state = state["noise"]
        self.updates = state["updates"]

    def checkpoint(self) -> dict[str, Any]:
        return {
            "ddpg_lfd": {
                "actor": self.actor.state_dict(),
                "critic": self.critic.state_dict(),
                "actor_target": self.actor_target.state_dict(),
                "critic_target": self.critic_target.state_dict(),
            },
            "ddpg_lfd_config": dataclasses.asdict(self.config),
        }

    @classmethod
    def from_checkpoint(cls, checkpoint: dict[str, Any], task: Task) -> DDPGLfD:
        """The agent a ``policy.pt`` of a DDPG-LfD run holds (for ``early eval``)."""
        config = DDPGLfDConfig(**checkpoint["ddpg_lfd_config"])
        agent = cls(NavEnv(task).observation_space.high, config, capacity=1, seed=0)
        for name, network in (("actor", agent.actor), ("critic", agent.critic)):
            network.load_state_dict(checkpoint["ddpg_lfd"][name])
        return agent
