"""Replay: a ring buffer of agent roll-outs and a keep-everything buffer of demos.

Batches are half agent, half demo as soon as both hold data, so the few demos
keep a steady share of every update however many roll-outs pile up::

    replay = DualReplay(obs_dim=4, action_dim=2, capacity=1_000_000)
    replay.add_agent(obs, action, reward, next_obs, terminated)
    replay.add_demo(trajectory)
    if replay.ready(batch_size=128):
        batch = replay.sample(128)
"""

from __future__ import annotations

import numpy as np
import torch

from early.sac import Batch
from early.trajectory import Trajectory


class TransitionBuffer:
    """Preallocated float32 tensors, sampled by index; overwrites the oldest when full."""

    def __init__(self, obs_dim: int, action_dim: int, capacity: int):
        self.capacity = capacity
        self.observations = torch.zeros(capacity, obs_dim)
        self.actions = torch.zeros(capacity, action_dim)
        self.rewards = torch.zeros(capacity)
        self.next_observations = torch.zeros(capacity, obs_dim)
        self.terminated = torch.zeros(capacity)
        self.size = 0
        self._next = 0

    def __len__(self) -> int:
        return self.size

    def add(
        self,
        observations: np.ndarray,
        actions: np.ndarray,
        rewards: np.ndarray,
        next_observations: np.ndarray,
        terminated: np.ndarray,
    ) -> None:
        """Append ``n`` transitions (arrays with a leading dimension ``n``)."""
        n = len(rewards)
        if n > self.capacity:
            raise ValueError(f"cannot add {n} transitions to a buffer of capacity {self.capacity}")
        index = (self._next + torch.arange(n)) % self.capacity
        self.observations[index] = torch.as_tensor(observations, dtype=torch.float32)
        self.actions[index] = torch.as_tensor(actions, dtype=torch.float32)
        self.rewards[index] = torch.as_tensor(rewards, dtype=torch.float32)
        self.next_observations[index] = torch.as_tensor(next_observations, dtype=torch.float32)
        self.terminated[index] = torch.as_tensor(terminated, dtype=torch.float32)
        self._next = (self._next + n) % self.capacity
        self.size = min(self.size + n, self.capacity)

    def gather(self, index: torch.Tensor) -> Batch:
        return Batch(
            self.observations[index],
            self.actions[index],
            self.rewards[index],
            self.next_observations[index],
            self.terminated[index],
        )


def trajectory_transitions(
    trajectory: Trajectory,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A trajectory as transition arrays; only its last step can be terminal."""
    terminated = np.zeros(trajectory.length, dtype=np.float32)
    terminated[-1] = float(trajectory.terminated)
    obs = trajectory.observations
    return obs[:-1], trajectory.actions, trajectory.rewards, obs[1:], terminated


class DualReplay:
    """The agent buffer (a ring of ``capacity``) and the demo buffer (never drops)."""

    def __init__(self, obs_dim: int, action_dim: int, capacity: int = 1_000_000):
        self.agent = TransitionBuffer(obs_dim, action_dim, capacity)
        self._obs_dim, self._action_dim = obs_dim, action_dim
        # Demos are scarce (tens of episodes), so a buffer that grows by doubling suffices.
        self.demo = TransitionBuffer(obs_dim, action_dim, 1024)
        self.demo_episodes = 0

    def add_agent(
        self,
        observations: np.ndarray,
        actions: np.ndarray,
        rewards: np.ndarray,
        next_observations: np.ndarray,
        terminated: np.ndarray,
    ) -> None:
        self.agent.add(observations, actions, rewards, next_observations, terminated)

    def add_demo(self, trajectory: Trajectory) -> None:
        needed = len(self.demo) + trajectory.length
        if needed > self.demo.capacity:
            self._grow_demo(needed)
        self.demo.add(*trajectory_transitions(trajectory))
        self.demo_episodes += 1

    def _grow_demo(self, needed: int) -> None:
        capacity = self.demo.capacity
        while capacity < needed:
            capacity *= 2
        grown = TransitionBuffer(self._obs_dim, self._action_dim, capacity)
        if len(self.demo):
            grown.add(*(t.numpy() for t in self.demo.gather(torch.arange(len(self.demo)))))
        self.demo = grown

    def ready(self, batch_size: int) -> bool:
        """Whether a batch can be drawn: the agent buffer holds at least one batch."""
        return len(self.agent) >= batch_size

    def sample(self, batch_size: int, generator: torch.Generator | None = None) -> Batch:
        """Uniform over the agent buffer, or half agent and half demo once demos exist."""
        if len(self.demo) == 0:
            return self.agent.gather(
                torch.randint(len(self.agent), (batch_size,), generator=generator)
            )
        from_demo = batch_size // 2
        agent = self.agent.gather(
            torch.randint(len(self.agent), (batch_size - from_demo,), generator=generator)
        )
        demo = self.demo.gather(torch.randint(len(self.demo), (from_demo,), generator=generator))
        return Batch(*(torch.cat(pair) for pair in zip(agent, demo, strict=True)))
