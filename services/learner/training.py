"""The learner service's training: batches into the replay, and the updates they are owed.

It trains exactly as the inline loop does, one SAC update per env step (times ``utd``)
once the agent buffer holds a batch. With ``train_ahead`` it may run the update of a step
an actor was granted before that step arrives, on the buffer without it, so the actor's
next action still comes from weights that count every update inline would have done::

    trainer = Trainer(learner, versions, metrics, utd=1.0, publish_every=1, train_ahead=1)
    trainer.learn_from(batch)                  # its steps count, its updates become owed
    while trainer.owed() > 0:
        trainer.train(seconds=0.05)            # the policy goes out every publish_every
    trainer.train(0.05, ahead=outstanding)     # only while no batch waits (see owed_ahead)
    if trainer.schedule.due(learner.env_steps):
        trainer.save_checkpoint()
"""

from __future__ import annotations

import logging
import math
import time

import numpy as np

from early.checkpoint import CheckpointSchedule
from early.learner import Learner
from early.trajectory import Trajectory
from services.actor.episodes import batch_trajectory
from services.learner.flow import DEFAULT_TRAIN_AHEAD
from services.learner.metrics import LearnerMetrics
from services.learner.versions import WeightVersions
from services.messages import TransitionBatch

log = logging.getLogger(__name__)


class Trainer:
    """The learner's data and updates: what the main loop does to SAC and its buffers."""

    def __init__(
        self,
        learner: Learner,
        versions: WeightVersions,
        metrics: LearnerMetrics,
        utd: float,
        publish_every: int,
        train_ahead: int = DEFAULT_TRAIN_AHEAD,
    ):
        self.learner = learner
        self.config = learner.config
        self.versions = versions
        self.metrics = metrics
        self.utd = utd
        self.publish_every = publish_every
        self.train_ahead = train_ahead
        self.skipped = 0  # updates owed that could not run (no batch in the buffer)
        if learner.resumed is not None:
            self.skipped = learner.resumed["skipped"]
        self.episode_returns: dict[str, float] = {}  # each actor's episode so far, for TensorBoard
        self.schedule = CheckpointSchedule(self.config.checkpoint_every, learner.env_steps)
        self.checkpointed: tuple[int, int] | None = None  # (env step, updates) of the last

    # ------------------------------------------------------------------ data

    def learn_from(self, batch: TransitionBatch) -> None:
        """The batch into the agent buffer: its steps count, its updates become owed."""
        ended = np.zeros(len(batch.rewards), dtype=bool)
        ended[-1] = batch.episode_end
        self.learner.add_transitions(
            batch.obs,
            batch.actions,
            batch.rewards,
            batch.next_obs,
            batch.terminated,
            ended,
            stream=batch.actor_id,  # n-step returns chain each actor's steps apart
        )
        so_far = self.episode_returns.get(batch.actor_id, 0.0) + float(np.sum(batch.rewards))
        self.episode_returns[batch.actor_id] = so_far
        if batch.episode_end:
            self.learner.end_episode(batch_trajectory(batch).success)
            self.learner.record_episode(self.episode_returns.pop(batch.actor_id))
        self.metrics.env_steps.inc(len(batch.rewards))

    def learn_demo(self, trajectory: Trajectory) -> None:
        """A demo, stored and acked already, into the demo buffer."""
        self.learner.learn_demo(trajectory)
        self.metrics.demos.inc()

    # ------------------------------------------------------------------ updates

    def target_updates(self, env_steps: int) -> int:
        """The updates the inline loop would have done after ``env_steps`` steps, times ``utd``.

        Inline: one per step from the step at which the buffer first holds a batch.
        """
        eligible = max(0, env_steps - self.config.sac.batch_size + 1)
        return math.floor(self.utd * eligible + 1e-9)

    def updates_done(self) -> int:
        """Updates run, and those owed that could not run (skipped)."""
        return self.learner.sac.updates + self.skipped

    def owed(self) -> int:
        """Updates owed for the steps received."""
        return self.target_updates(self.learner.env_steps) - self.updates_done()

    def owed_ahead(self, outstanding: int) -> int:
        """Updates the learner may run before their steps arrive (``train_ahead``).

        Only for steps an actor has been granted and not yet sent (``outstanding``), so
        every update ahead is one the run will owe; and only once the buffer holds a
        batch, so none is skipped that inline would have done. The caller asks only
        while no batch waits to be learned from.
        """
        if self.train_ahead == 0:
            return 0
        if not self.learner.replay.ready(self.config.sac.batch_size):
            return 0
        ahead = min(self.train_ahead, outstanding)
        steps = min(self.learner.env_steps + ahead, self.config.steps)
        return self.target_updates(steps) - self.updates_done()

    def train(self, seconds: float, ahead: int | None = None) -> None:
        """Updates owed for the steps received (or, given ``ahead``, those of
        :meth:`owed_ahead`), for at most ``seconds``; the policy goes out on every
        ``publish_every``."""
        deadline = time.perf_counter() + seconds
        before = self.learner.sac.updates
        while (self.owed() if ahead is None else self.owed_ahead(ahead)) > 0:
            if self.learner.update() is None:
                self.skipped += 1  # a buffer smaller than a batch: owed, but impossible
            if self.versions.updates_since() >= self.publish_every:
                self.versions.publish(("actor",))  # the critics go out at episode ends
            if time.perf_counter() > deadline:
                break
        self.metrics.updates.inc(self.learner.sac.updates - before)

    # ------------------------------------------------------------------ checkpoints

    def save_checkpoint(self) -> None:
        """The learner's state into ``checkpoint.pt``: between updates, so it is whole
        (batches queued and not yet learned are not in it; their actors' steps are lost)."""
        seconds = self.learner.save_checkpoint({"skipped": self.skipped})
        self.schedule.taken(self.learner.env_steps)
        self.checkpointed = (self.learner.env_steps, self.learner.sac.updates)
        log.info("checkpoint at env step %d in %.3f s", self.learner.env_steps, seconds)

    def checkpoint_is_current(self) -> bool:
        """Whether the last checkpoint holds every step and update so far."""
        return self.checkpointed == (self.learner.env_steps, self.learner.sac.updates)
