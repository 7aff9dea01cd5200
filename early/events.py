"""TensorBoard event files in the run directory, beside ``metrics.csv``.

The learner writes one event file per run, so ``tensorboard --logdir runs``
shows every run's curves against env steps: each evaluation's success (under
every protocol), return and length, the losses, SAC's temperature and the demos
used; and each roll-out's return, uncertainty and the query threshold it met::

    events = EventLog(run_dir)
    events.episode(env_step, episode_return=-3.2, uncertainty=0.8, threshold=0.5)
    events.evaluation(env_step, {"eval/success_rate": 0.9, "loss/critic": 0.01})
    events.close()
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

# Seconds between two writes of buffered events to disk: a live TensorBoard lags at most this.
FLUSH_SECONDS = 10


class EventLog:
    """A :class:`torch.utils.tensorboard.SummaryWriter` on the run directory."""

    def __init__(self, run_dir: Path):
        from torch.utils.tensorboard import SummaryWriter

        self.writer = SummaryWriter(log_dir=str(run_dir), flush_secs=FLUSH_SECONDS)

    def scalars(self, env_step: int, values: dict[str, Any]) -> None:
        """Each value that is a number under its tag at ``env_step``; ``None`` is skipped."""
        for tag, value in values.items():
            if value is not None:
                self.writer.add_scalar(tag, float(value), env_step)

    def evaluation(self, env_step: int, values: dict[str, Any]) -> None:
        """One evaluation's figures, flushed at once: evaluations are what people watch."""
        self.scalars(env_step, values)
        self.writer.flush()

    def episode(
        self,
        env_step: int,
        episode_return: float,
        uncertainty: float | None = None,
        threshold: float | None = None,
    ) -> None:
        """One finished roll-out: its return and, where a query rule saw it, its uncertainty
        and the threshold it was held against."""
        self.scalars(
            env_step,
            {
                "episode/return": episode_return,
                "episode/uncertainty": uncertainty,
                "query/threshold": threshold,
            },
        )

    def close(self) -> None:
        self.writer.close()
