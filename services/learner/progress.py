"""The learner's progress on the bus: a :class:`LearnerStatus` a few times a second.

The launcher's progress bar, ``early status``, the broker and the teaching stations
read it; it also says when demos are owed and no demonstrator is alive to make them::

    progress = ProgressReport(learner, status_out, intake)
    progress.publish_if_due()            # between chunks of updates
    progress.publish(done=True)          # once, when the run's summary is written
"""

from __future__ import annotations

import logging
import time

from early.learner import Learner
from early.methods import METHODS, UPFRONT_METHODS
from services.bus import Publisher
from services.learner.demonstrators import NO_DEMONSTRATOR_AFTER
from services.learner.intake import Intake
from services.messages import LearnerStatus

log = logging.getLogger(__name__)

STATUS_EVERY = 0.25  # seconds between status messages


class ProgressReport:
    """Publishes the learner's status, and logs once per gap that no demo can come."""

    def __init__(self, learner: Learner, status_out: Publisher, intake: Intake):
        self.learner = learner
        self.config = learner.config
        self.status_out = status_out
        self.intake = intake
        self._next_status = 0.0
        self._absence_said = False
        self._wants_demos = METHODS[self.config.method].rule is not None or (
            self.config.method in UPFRONT_METHODS
        )

    def demonstrators_absent(self, now: float) -> float:
        """Seconds without a demonstrator while demos are owed (0 if one is alive or none
        is owed)."""
        if not self._wants_demos or self.learner.demos_used >= self.config.demo_budget:
            return 0.0
        return self.intake.demonstrators_absent(now)

    def publish_if_due(self) -> None:
        if time.monotonic() >= self._next_status:
            self.publish()

    def publish(self, done: bool = False) -> None:
        now = time.monotonic()
        self._next_status = now + STATUS_EVERY
        learner = self.learner
        absent = self.demonstrators_absent(now)
        if absent >= NO_DEMONSTRATOR_AFTER and not self._absence_said:
            log.warning(
                "no demonstrator alive for %.0f s: %d of %d demos cannot come until one is",
                absent,
                self.config.demo_budget - learner.demos_used,
                self.config.demo_budget,
            )
        self._absence_said = absent >= NO_DEMONSTRATOR_AFTER
        rate = learner.last_success_rate
        elapsed = time.perf_counter() - learner.started
        self.status_out.send(
            LearnerStatus(
                env_step=learner.env_steps,
                total_steps=self.config.steps,
                updates=learner.sac.updates,
                success_rate=-1.0 if rate is None else rate,
                demos_used=learner.demos_used,
                demo_budget=self.config.demo_budget,
                steps_per_second=learner.env_steps / max(elapsed, 1e-9),
                done=done,
                demonstrators=self.intake.demonstrators_alive(),
                no_demonstrator=absent,
            )
        )
