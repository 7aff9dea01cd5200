"""Replay: a ring buffer of agent roll-outs and a keep-everything buffer of demos.

Batches are half agent, half demo as soon as both hold data, so the few demos
keep a steady share of every update however many roll-outs pile up::

    replay = DualReplay(obs_dim=4, action_dim=2, capacity=1_000_000, gamma=0.99)
    replay.add_agent(obs, action, reward, next_obs, terminated)
    replay.add_demo(trajectory)
    if replay.ready(batch_size=128):
        batch = replay.sample(128)

Every row carries the discount its bootstrap takes (``gamma``, or 0 after a
terminal step), so with ``n_step > 1`` the same rows hold n-step transitions
instead (``early/n_step.py``) and the learner's target is the same expression.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from early.hindsight import HindsightRelabeller
from early.n_step import NStepStreams, n_step_transitions
from early.sac import Batch
from early.trajectory import Trajectory

Transitions = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]
"""Observations, actions, rewards, next observations, terminated, discounts: ``n`` rows each."""


class TransitionBuffer:
    """Preallocated float32 rows, sampled by index; overwrites the oldest when full.

    One row holds a whole transition,
    ``[obs | action | reward | next_obs | terminated | discount]``, so drawing a batch is
    one index of one tensor (the fields are column views), and appending one roll-out
    step is one row copy::

        buf = TransitionBuffer(obs_dim=4, action_dim=2, capacity=1000)
        buf.add(obs, actions, rewards, next_obs, terminated, discounts)
        batch = buf.gather(torch.randint(len(buf), (128,)))
    """

    def __init__(self, obs_dim: int, action_dim: int, capacity: int):
        self.capacity = capacity
        self._widths = (obs_dim, action_dim, 1, obs_dim, 1, 1)
        self.rows = torch.zeros(capacity, sum(self._widths))
        (
            self.observations,
            self.actions,
            self.rewards,
            self.next_observations,
            self.terminated,
            self.discounts,
        ) = _fields(self.rows, self._widths)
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
        discounts: np.ndarray,
    ) -> None:
        """Append ``n`` transitions (arrays with a leading dimension ``n``)."""
        n = len(rewards)
        if n > self.capacity:
            raise ValueError(f"cannot add {n} transitions to a buffer of capacity {self.capacity}")
        columns = (observations, actions, rewards, next_observations, terminated, discounts)
        rows = np.empty((n, self.rows.shape[1]), dtype=np.float32)
        offset = 0
        for column, width in zip(columns, self._widths, strict=True):
            rows[:, offset : offset + width] = np.asarray(column, dtype=np.float32).reshape(
                n, width
            )
            offset += width
        rows_t = torch.from_numpy(rows)
        # At most two contiguous slices: up to the end of the ring, then from its start.
        first = min(n, self.capacity - self._next)
        self.rows[self._next : self._next + first] = rows_t[:first]
        self.rows[: n - first] = rows_t[first:]
        self._next = (self._next + n) % self.capacity
        self.size = min(self.size + n, self.capacity)

    def gather(self, index: torch.Tensor) -> Batch:
        return Batch(*_fields(self.rows[index], self._widths))


def _fields(rows: torch.Tensor, widths: tuple[int, ...]) -> list[torch.Tensor]:
    """The column views of packed transition rows, in :class:`Batch` order."""
    obs_w, act_w, _, next_w, _, _ = widths
    o = 0
    a = o + obs_w
    r = a + act_w
    n = r + 1
    t = n + next_w
    d = t + 1
    return [rows[:, o:a], rows[:, a:r], rows[:, r], rows[:, n:t], rows[:, t], rows[:, d]]


def trajectory_transitions(trajectory: Trajectory, gamma: float, n_step: int = 1) -> Transitions:
    """A trajectory as transition rows; with ``n_step > 1``, its n-step transitions."""
    if n_step > 1:
        return _n_step_columns(n_step_transitions(trajectory, n_step, gamma))
    terminated = np.zeros(trajectory.length, dtype=np.float32)
    terminated[-1] = float(trajectory.terminated)
    obs = trajectory.observations
    return (
        obs[:-1],
        trajectory.actions,
        trajectory.rewards,
        obs[1:],
        terminated,
        gamma * (1.0 - terminated),
    )


def _n_step_columns(rows: dict[str, np.ndarray]) -> Transitions:
    """n-step rows as buffer columns: the return is the reward, ``s_{t+m}`` the next state."""
    discounts = rows["n_discounts"]
    terminated = (discounts == 0).astype(np.float32)
    return (
        rows["observations"],
        rows["actions"],
        rows["n_returns"],
        rows["n_observations"],
        terminated,
        discounts,
    )


class DualReplay:
    """The agent buffer (a ring of ``capacity``) and the demo buffer (never drops).

    With ``n_step > 1`` steps wait in :class:`~early.n_step.NStepStreams`, one adder
    per ``stream`` (an actor's id), until their return is complete, so that
    interleaved batches from several actors are each chained with their own
    episode's steps. With a ``hindsight`` relabeller each finished roll-out also
    enters the agent buffer with other goals (:mod:`early.hindsight`).
    """

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        capacity: int = 1_000_000,
        gamma: float = 0.99,
        n_step: int = 1,
        hindsight: HindsightRelabeller | None = None,
    ):
        if n_step < 1:
            raise ValueError(f"n_step must be at least 1, got {n_step}")
        if hindsight is not None and n_step > 1:
            raise ValueError("hindsight relabelling takes 1-step transitions (n_step 1)")
        self.hindsight = hindsight
        self.agent = TransitionBuffer(obs_dim, action_dim, capacity)
        self._obs_dim, self._action_dim = obs_dim, action_dim
        self.gamma, self.n_step = gamma, n_step
        self._streams = NStepStreams(n_step, gamma)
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
        ended: np.ndarray | None = None,
        stream: str = "",
    ) -> None:
        """Roll-out steps of one ``stream``, in order; ``ended`` marks episode ends.

        n-step rows of an episode's last steps come out at its end; without ``ended``,
        at the next episode's first step (the adder sees the chain break there).
        """
        if self.n_step == 1:
            discounts = self.gamma * (1.0 - np.asarray(terminated, dtype=np.float32))
            self.agent.add(observations, actions, rewards, next_observations, terminated, discounts)
            if self.hindsight is not None and ended is not None:
                relabelled = self.hindsight.add(
                    stream, observations, actions, rewards, next_observations, ended
                )
                if relabelled is not None:
                    self.agent.add(*relabelled)
            return
        rows = self._streams.add(
            stream, observations, actions, rewards, next_observations, terminated, ended
        )
        if len(rows["rewards"]):
            self.agent.add(*_n_step_columns(rows))

    def add_demo(self, trajectory: Trajectory) -> None:
        rows = trajectory_transitions(trajectory, self.gamma, self.n_step)
        needed = len(self.demo) + len(rows[2])
        if needed > self.demo.capacity:
            self._grow_demo(needed)
        self.demo.add(*rows)
        self.demo_episodes += 1

    def _grow_demo(self, needed: int) -> None:
        capacity = self.demo.capacity
        while capacity < needed:
            capacity *= 2
        grown = TransitionBuffer(self._obs_dim, self._action_dim, capacity)
        grown.rows[: len(self.demo)] = self.demo.rows[: len(self.demo)]
        grown.size = grown._next = len(self.demo)
        self.demo = grown

    def state(self) -> dict[str, Any]:
        """The agent buffer's rows and the steps still waiting to become rows.

        The demo buffer is not in it: demos are in ``demos.sqlite``, and a resumed
        learner adds them again (:meth:`restore` expects an empty demo buffer)::

            saved = replay.state()
            fresh = DualReplay(OBS_DIM, ACTION_DIM, capacity, gamma, n_step, hindsight)
            fresh.restore(saved)
        """
        agent = self.agent
        return {
            "rows": agent.rows[: agent.size].clone(),
            "next": agent._next,
            "streams": self._streams,
            "hindsight": self.hindsight,
        }

    def restore(self, state: dict[str, Any]) -> None:
        rows = state["rows"]
        if len(rows) > self.agent.capacity:
            raise ValueError(f"{len(rows)} rows do not fit a buffer of {self.agent.capacity}")
        self.agent.rows[: len(rows)] = rows
        self.agent.size, self.agent._next = len(rows), int(state["next"])
        self._streams = state["streams"]
        self.hindsight = state["hindsight"]

    def ready(self, batch_size: int) -> bool:
        """Whether a batch can be drawn: the agent buffer holds at least one batch."""
        return len(self.agent) >= batch_size

    def demo_rows(self, batch_size: int) -> int:
        """How many of a :meth:`sample`'s rows come from the demo buffer (they come last)."""
        if len(self.agent) == 0:
            return batch_size
        return 0 if len(self.demo) == 0 else batch_size // 2

    def sample(self, batch_size: int, generator: torch.Generator | None = None) -> Batch:
        """Uniform over the agent buffer, or half agent and half demo once demos exist
        (all demo while the agent buffer is empty)."""
        if len(self.agent) == 0:
            return self.demo.gather(
                torch.randint(len(self.demo), (batch_size,), generator=generator)
            )
        if len(self.demo) == 0:
            return self.agent.gather(
                torch.randint(len(self.agent), (batch_size,), generator=generator)
            )
        from_demo = batch_size // 2
        agent = torch.randint(len(self.agent), (batch_size - from_demo,), generator=generator)
        demo = torch.randint(len(self.demo), (from_demo,), generator=generator)
        rows = torch.cat([self.agent.rows[agent], self.demo.rows[demo]])
        return Batch(*_fields(rows, self.agent._widths))
