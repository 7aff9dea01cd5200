"""One finished roll-out on the bus: a :class:`TransitionBatch` and its :class:`EpisodeSummary`.

An actor sends each episode as one batch, numbered by ``seq`` (the episode
index, so the learner sees lost batches as gaps); the learner and tests turn a
batch back into the :class:`~early.trajectory.Trajectory` it came from::

    batch = episode_batch("a1", seq=3, policy_version=7, trajectory=rollout, env_steps=412)
    assert batch_trajectory(batch).length == rollout.length
    u = episode_uncertainty(rollout, actor, critic, config.sac, seed=seed, episode=3)
"""

from __future__ import annotations

import zlib

import numpy as np
import torch

from early.replay import trajectory_transitions
from early.sac import Actor, SACConfig, TwinQ
from early.trajectory import Trajectory
from early.uncertainty import trajectory_uncertainty
from services.messages import EpisodeSummary, TransitionBatch


def episode_batch(
    actor_id: str, seq: int, policy_version: int, trajectory: Trajectory, env_steps: int
) -> TransitionBatch:
    """The whole episode as transitions; only the last one can be terminal."""
    obs, actions, rewards, next_obs, terminated = trajectory_transitions(trajectory)
    return TransitionBatch(
        actor_id=actor_id,
        seq=seq,
        policy_version=policy_version,
        obs=obs,
        actions=actions,
        rewards=rewards,
        next_obs=next_obs,
        terminated=terminated,
        env_steps=env_steps,
    )


def batch_trajectory(batch: TransitionBatch) -> Trajectory:
    """The episode of a batch sent by :func:`episode_batch`.

    A batch does not say whether an episode that did not terminate was truncated:
    every batch is a whole episode, so one that did not terminate was.
    """
    terminated = bool(batch.terminated[-1] > 0.5)
    return Trajectory(
        observations=np.concatenate([batch.obs, batch.next_obs[-1:]]).astype(np.float32),
        actions=batch.actions,
        rewards=batch.rewards,
        terminated=terminated,
        truncated=not terminated,
    )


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
) -> EpisodeSummary:
    """What the query broker needs: ``phi = s0``, the uncertainty and how the episode went."""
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
    )
