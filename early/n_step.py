"""n-step returns: a stream of environment steps turned into n-step transitions.

A step's return over the next ``m = min(n, steps left in its episode)`` rewards,
``r_t + gamma r_{t+1} + ... + gamma^{m-1} r_{t+m-1}``, is bootstrapped from
``s_{t+m}`` with the discount ``gamma^m``, or not at all when the episode
terminated within those steps. A time limit is not a termination: a truncated
episode's last steps bootstrap after the fewer steps they have. Used by DDPG-LfD
(always) and by SAC when ``SACConfig.n_step > 1``::

    adder = NStepAdder(n=10, gamma=0.99)
    rows = adder.add(obs, action, reward, next_obs, terminated, ended)  # the completed ones
    streams = NStepStreams(n=10, gamma=0.99)                           # one adder per actor
    batch = streams.add("actor-0", obs, actions, rewards, next_obs, terminated, ended)
    demo_rows = n_step_transitions(trajectory, n=10, gamma=0.99)       # a whole episode
"""

from __future__ import annotations

from collections import deque
from typing import Any

import numpy as np

from early.trajectory import Trajectory

KEYS = (
    "observations",
    "actions",
    "rewards",  # the 1-step reward r_t
    "next_observations",  # s_{t+1}
    "terminated",  # whether step t ended the episode in a terminal state
    "n_returns",  # sum_{k<m} gamma^k r_{t+k}
    "n_observations",  # s_{t+m}
    "n_discounts",  # gamma^m, or 0 when the episode terminated within the m steps
)
"""The fields of one transition as the adder hands it out."""


class NStepAdder:
    """Turns a stream of steps into 1-step-plus-n-step transitions.

    A step's n-step return is complete ``n - 1`` steps later, or when its episode
    ends; so transitions come out delayed by up to ``n - 1`` steps, in order::

        adder = NStepAdder(n=10, gamma=0.99)
        ready = adder.add(obs, action, reward, next_obs, terminated, ended)  # dict of arrays

    A step whose ``obs`` is not the previous step's ``next_obs`` breaks the chain:
    a new episode whose predecessor's end was never marked, a lost batch, an actor
    restarted under the same id, or a teacher who drove in between. What waited is
    handed out then, bootstrapped where the chain broke, as a time limit would be;
    a return is never summed across two stretches of driving.
    """

    def __init__(self, n: int, gamma: float):
        if n < 1:
            raise ValueError(f"n must be at least 1, got {n}")
        self.n = n
        self.gamma = gamma
        self.pending: deque[tuple[np.ndarray, np.ndarray, float, np.ndarray, bool]] = deque()

    def add(
        self,
        obs: np.ndarray,
        action: np.ndarray,
        reward: float,
        next_obs: np.ndarray,
        terminated: bool,
        ended: bool,
    ) -> list[dict[str, Any]]:
        """One step; returns the transitions whose n-step return is now complete."""
        ready = []
        if self.pending and not np.array_equal(self.pending[-1][3], obs):
            ready += self.flush()
        self.pending.append((obs, action, float(reward), next_obs, bool(terminated)))
        if len(self.pending) == self.n:
            ready.append(self._emit())
        if ended or terminated:
            ready += self.flush()  # the episode is over: the rest get shorter returns
        return ready

    def add_steps(
        self,
        observations: np.ndarray,
        actions: np.ndarray,
        rewards: np.ndarray,
        next_observations: np.ndarray,
        terminated: np.ndarray,
        ended: np.ndarray | None,
    ) -> list[dict[str, Any]]:
        """:meth:`add` for ``n`` steps in order (arrays with a leading ``n``; no ``ended``:
        no step is marked as an episode's last)."""
        ready = []
        for t in range(len(rewards)):
            ready += self.add(
                observations[t],
                actions[t],
                float(rewards[t]),
                next_observations[t],
                bool(terminated[t]),
                ended is not None and bool(ended[t]),
            )
        return ready

    def flush(self) -> list[dict[str, Any]]:
        """Every waiting step, each with the return of the steps after it that are here."""
        return [self._emit() for _ in range(len(self.pending))]

    def _emit(self) -> dict[str, Any]:
        obs, action, reward, next_obs, terminated = self.pending[0]
        n_return, discount = 0.0, 1.0
        last_next, last_terminated = next_obs, terminated
        for _, _, r, nxt, term in self.pending:  # at most n steps, the window's
            n_return += discount * r
            discount *= self.gamma
            last_next, last_terminated = nxt, term
        self.pending.popleft()
        return {
            "observations": obs,
            "actions": action,
            "rewards": reward,
            "next_observations": next_obs,
            "terminated": float(terminated),
            "n_returns": n_return,
            "n_observations": last_next,
            "n_discounts": 0.0 if last_terminated else discount,
        }


class NStepStreams:
    """One :class:`NStepAdder` per stream of steps (an actor's id), made on first use.

    Batches of several actors may interleave; each is chained with its own
    episode's steps only::

        streams = NStepStreams(n=5, gamma=0.99)
        rows = streams.add("a0", obs, actions, rewards, next_obs, terminated, ended)
        if len(rows["rewards"]):  # the rows whose return is complete, stacked
            ...
    """

    def __init__(self, n: int, gamma: float):
        NStepAdder(n, gamma)  # a bad n fails here, not at the first step
        self.n, self.gamma = n, gamma
        self._adders: dict[str, NStepAdder] = {}

    def add(
        self,
        stream: str,
        observations: np.ndarray,
        actions: np.ndarray,
        rewards: np.ndarray,
        next_observations: np.ndarray,
        terminated: np.ndarray,
        ended: np.ndarray | None,
    ) -> dict[str, np.ndarray]:
        """``stream``'s next steps; the transitions now complete, stacked (maybe none)."""
        if stream not in self._adders:
            self._adders[stream] = NStepAdder(self.n, self.gamma)
        rows = self._adders[stream].add_steps(
            observations, actions, rewards, next_observations, terminated, ended
        )
        return stack(rows)


def n_step_transitions(trajectory: Trajectory, n: int, gamma: float) -> dict[str, np.ndarray]:
    """A whole episode's transitions with their n-step returns, as stacked arrays."""
    obs = trajectory.observations
    last = np.arange(trajectory.length) == trajectory.length - 1
    rows = NStepAdder(n, gamma).add_steps(
        obs[:-1],
        trajectory.actions,
        trajectory.rewards,
        obs[1:],
        last & trajectory.terminated,
        last,
    )
    return stack(rows)


def stack(rows: list[dict[str, Any]]) -> dict[str, np.ndarray]:
    """Rows of :data:`KEYS` as one float32 array per field (empty arrays for no rows)."""
    return {name: np.asarray([row[name] for row in rows], dtype=np.float32) for name in KEYS}
