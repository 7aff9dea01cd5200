"""How unsure the agent is about a whole roll-out: the mean absolute TD error along it.

For a trajectory of ``T`` steps with ``Q = min(Q1, Q2)``::

    delta_t = r_t + gamma * (1 - terminated_t) * Q(s_{t+1}, a_{t+1}) - Q(s_t, a_t)
    u       = mean_t |delta_t|

``a_{t+1}`` is the action the roll-out took next; after the last step there is
none, so a terminal step uses its reward alone and a truncated one bootstraps
with an action drawn from the policy at the final state.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np
import torch

from early.trajectory import Trajectory


class Critic(Protocol):
    """What the TD error needs of the critics (:class:`early.sac.TwinQ`)."""

    def min_q(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor: ...


class Policy(Protocol):
    """What the TD error needs of the policy (:class:`early.sac.Actor`)."""

    def draw(self, obs: torch.Tensor) -> torch.Tensor: ...


@torch.no_grad()
def td_errors(
    trajectory: Trajectory, critic: Critic, actor: Policy, gamma: float, reward_scale: float = 1.0
) -> np.ndarray:
    """The TD error ``delta_t`` of every step of ``trajectory``, shape ``(T,)``.

    ``reward_scale`` is the learner's: the critic predicts scaled returns, so the
    rewards are scaled the same way here.
    """
    device = trajectory_device(critic)
    obs = torch.as_tensor(trajectory.observations, dtype=torch.float32, device=device)
    actions = torch.as_tensor(trajectory.actions, dtype=torch.float32, device=device)
    rewards = reward_scale * torch.as_tensor(trajectory.rewards, dtype=torch.float32, device=device)
    final_action = actor.draw(obs[-1:])
    # a_{t+1} for t = 0..T-1: the next action taken, then the policy's at the final state.
    next_actions = torch.cat([actions[1:], final_action])
    q_now = critic.min_q(obs[:-1], actions)
    q_next = critic.min_q(obs[1:], next_actions)
    not_done = torch.ones_like(rewards)
    not_done[-1] = 0.0 if trajectory.terminated else 1.0
    return (rewards + gamma * not_done * q_next - q_now).cpu().numpy()


def trajectory_device(critic: Critic) -> torch.device:
    """Where ``critic`` computes: its parameters' device, the CPU for one without any."""
    parameters = getattr(critic, "parameters", None)
    first = next(iter(parameters()), None) if callable(parameters) else None
    return torch.device("cpu") if first is None else first.device


def trajectory_uncertainty(
    trajectory: Trajectory, critic: Critic, actor: Policy, gamma: float, reward_scale: float = 1.0
) -> float:
    """``u = mean_t |delta_t|`` of the roll-out (see the module docstring)."""
    return float(np.mean(np.abs(td_errors(trajectory, critic, actor, gamma, reward_scale))))
