"""One roll-out on the bus: its :class:`TransitionBatch` es and its :class:`EpisodeSummary`.

An actor cuts the episode it plays into batches of at most ``batch_steps`` steps,
numbered by ``seq`` across its episodes (so the learner sees lost batches as
gaps); the learner and tests join batches back into the episodes they came from::

    cutter = BatchCutter("a1", batch_steps=16)
    cutter.start(obs)
    cutter.record(action, reward, next_obs)      # after every step
    if cutter.full:
        batch = cutter.cut(policy_version=7, env_steps=412)
    ...
    last = cutter.cut(policy_version=7, env_steps=430, terminated=True, episode_end=True)
    rollout = cutter.finish(terminated=True, truncated=False)   # the whole episode
    episodes = join_batches(batches)             # back to whole Trajectory objects
    u = episode_uncertainty(rollout, actor, critic, config.sac, seed=seed, episode=3)
"""

from __future__ import annotations

import zlib
from collections.abc import Iterable

import numpy as np
import torch

from early.envs import OBS_DIM
from early.sac import Actor, SACConfig, TwinQ
from early.trajectory import EpisodeRecorder, Trajectory
from early.uncertainty import trajectory_uncertainty
from services.messages import EpisodeSummary, TransitionBatch

# Steps per transition batch. Small, so the learner trains on an episode while it is
# still being played (inline, each step is trained on before the next is taken); a
# batch of 16 nav steps is about 1 KiB on the wire.
DEFAULT_BATCH_STEPS = 16


class BatchCutter:
    """The episode an actor is playing: recorded whole, and cut into transition batches
    as it goes (:meth:`finish` gives the whole episode back for its summary)."""

    def __init__(self, actor_id: str, batch_steps: int = DEFAULT_BATCH_STEPS):
        if batch_steps < 1:
            raise ValueError(f"batch_steps must be at least 1, got {batch_steps}")
        self.actor_id = actor_id
        self.batch_steps = batch_steps
        self.seq = 0  # the next batch's number, counted over all episodes
        self._episode = EpisodeRecorder(np.zeros(OBS_DIM, dtype=np.float32))  # until start()
        self._sent = 0  # steps of this episode already cut into batches

    def start(self, observation: np.ndarray) -> None:
        """A new episode from ``observation`` (whatever of the last one was not cut is dropped)."""
        self._episode = EpisodeRecorder(observation)
        self._sent = 0

    def record(self, action: np.ndarray, reward: float, next_observation: np.ndarray) -> None:
        self._episode.record(action, reward, next_observation)

    @property
    def pending(self) -> int:
        """Steps recorded and not yet cut into a batch."""
        return len(self._episode.actions) - self._sent

    @property
    def full(self) -> bool:
        return self.pending >= self.batch_steps

    def cut(
        self,
        policy_version: int,
        env_steps: int,
        terminated: bool = False,
        episode_end: bool = False,
    ) -> TransitionBatch:
        """The pending steps as the next batch; only an episode's last step can be terminal."""
        if not self.pending:
            raise ValueError("no steps to cut")
        episode, start = self._episode, self._sent
        obs = np.asarray(episode.observations[start:], dtype=np.float32)
        done = np.zeros(self.pending, dtype=np.float32)
        done[-1] = float(terminated)
        batch = TransitionBatch(
            actor_id=self.actor_id,
            seq=self.seq,
            policy_version=policy_version,
            obs=obs[:-1],
            actions=np.asarray(episode.actions[start:], dtype=np.float32),
            rewards=np.asarray(episode.rewards[start:], dtype=np.float32),
            next_obs=obs[1:],
            terminated=done,
            env_steps=env_steps,
            episode_end=episode_end,
        )
        self.seq += 1
        self._sent = len(episode.actions)
        return batch

    def finish(self, terminated: bool, truncated: bool) -> Trajectory:
        """The whole episode played since :meth:`start`."""
        return self._episode.finish(terminated, truncated)


def batch_trajectory(batch: TransitionBatch) -> Trajectory:
    """The steps of one batch as a :class:`Trajectory` (a whole episode if it was sent whole).

    A batch does not say whether an episode that ended without terminating was
    truncated: one that ends an episode and did not terminate was.
    """
    terminated = bool(batch.terminated[-1] > 0.5)
    return Trajectory(
        observations=np.concatenate([batch.obs, batch.next_obs[-1:]]).astype(np.float32),
        actions=batch.actions,
        rewards=batch.rewards,
        terminated=terminated,
        truncated=batch.episode_end and not terminated,
    )


def join_batches(batches: Iterable[TransitionBatch]) -> list[Trajectory]:
    """The whole episodes in one actor's batches, in order (an unfinished last one is left out)."""
    episodes: list[Trajectory] = []
    part: list[TransitionBatch] = []
    for batch in batches:
        part.append(batch)
        if batch.episode_end:
            terminated = bool(batch.terminated[-1] > 0.5)
            observations = np.concatenate([*(b.obs for b in part), batch.next_obs[-1:]])
            episodes.append(
                Trajectory(
                    observations=observations.astype(np.float32),
                    actions=np.concatenate([b.actions for b in part]),
                    rewards=np.concatenate([b.rewards for b in part]),
                    terminated=terminated,
                    truncated=not terminated,
                )
            )
            part = []
    return episodes


def actor_id(index: int) -> str:
    """The id of a run's ``index``-th actor, whether a local process or a Ray actor."""
    return f"a{index}"


def actor_seed(run_seed: int, actor_id: str) -> int:
    """The seed of actor ``actor_id`` of a run seeded ``run_seed``: its own, the same every
    time and however it is launched, since it seeds the actor's whole exploration (its
    env's starts, its random-phase actions and its policy's noise)."""
    return zlib.crc32(f"{run_seed}/{actor_id}".encode())


def uncertainty_seed(seed: int, episode: int) -> int:
    """The torch seed episode ``episode`` is scored under (see :func:`episode_uncertainty`)."""
    return zlib.crc32(f"{seed}/{episode}/uncertainty".encode())


def episode_uncertainty(
    trajectory: Trajectory,
    actor: Actor,
    critic: TwinQ,
    config: SACConfig,
    seed: int,
    episode: int,
) -> float:
    """The roll-out's TD uncertainty under ``critic``, reproducibly.

    A truncated episode bootstraps with an action sampled from the policy; drawing
    it from its own seeded generator keeps the figure reproducible (a test can
    recompute it) and leaves the roll-outs' random stream untouched.
    """
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(uncertainty_seed(seed, episode))
        return trajectory_uncertainty(trajectory, critic, actor, config.gamma, config.reward_scale)


def episode_summary(
    actor_id: str,
    episode: int,
    policy_version: int,
    trajectory: Trajectory,
    uncertainty: float,
    env_steps: int,
    last_batch: int = -1,
) -> EpisodeSummary:
    """What the query broker needs: ``phi = s0``, the uncertainty and how the episode went.

    ``last_batch`` is the seq of the episode's last transition batch (for the learner's
    bookkeeping of lost batches).
    """
    return EpisodeSummary(
        actor_id=actor_id,
        episode=episode,
        policy_version=policy_version,
        phi=trajectory.initial_state,
        uncertainty=uncertainty,
        episode_return=trajectory.total_reward,
        length=trajectory.length,
        success=trajectory.success,
        env_steps=env_steps,
        last_batch=last_batch,
    )
