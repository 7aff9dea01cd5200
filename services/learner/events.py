"""What the learner service's parts hand one another: one small type per kind of event.

zenoh's callbacks (:class:`~services.learner.intake.Intake`) run on zenoh's threads and
only queue the first four; the main loop alone touches the replay buffer and SAC, and
tells the events apart by their type::

    events.put(BatchArrived(batch))            # on an actor's TransitionBatch
    match events.get():
        case BatchArrived(batch): ...

:class:`EpisodeTrained` goes from the main loop's flow control
(:class:`~services.learner.arrivals.Arrivals`) to the service, which then sends the
episode's actor the critics to score it with.
"""

from __future__ import annotations

from dataclasses import dataclass

from early.trajectory import Trajectory
from services.messages import EpisodeSummary, TransitionBatch


@dataclass(frozen=True)
class BatchArrived:
    """An actor's steps, checked, to be counted by flow control and learned from."""

    batch: TransitionBatch


@dataclass(frozen=True)
class EpisodeReported:
    """An actor's summary of a finished episode: which batch ended it, and when it came."""

    summary: EpisodeSummary
    at: float  # time.monotonic() on arrival


@dataclass(frozen=True)
class ActorLiveness:
    """An actor's liveliness token appeared (``alive``) or went."""

    actor_id: str
    alive: bool


@dataclass(frozen=True)
class DemoStored:
    """A new demo, stored durably and acked already, to be learned from."""

    trajectory: Trajectory


LearnerEvent = BatchArrived | EpisodeReported | ActorLiveness | DemoStored


@dataclass(frozen=True)
class EpisodeTrained:
    """The batch just trained on ended an episode of ``actor_id``'s."""

    actor_id: str
