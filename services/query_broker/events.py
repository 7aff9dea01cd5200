"""What zenoh's callbacks hand the broker's loop: one small frozen type per kind of event.

The callbacks run on zenoh's threads and only queue these; the broker's one loop
applies them in order and tells them apart by their type::

    events.put(EpisodeArrived(summary))            # on an actor's EpisodeSummary
    match events.get():
        case EpisodeArrived(summary): ...

``LABEL`` is the kind a failure to handle the event is counted under in the
rejected-messages counter: its message's ``KIND``, or ``"alive"`` for a token.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

from services.messages import Demo, DemoAck, DemoReturn, EpisodeSummary, LearnerStatus
from services.roles import DemonstratorKind


@dataclass(frozen=True)
class EpisodeArrived:
    """An actor's summary of a finished episode, for the query rule."""

    LABEL: ClassVar[str] = EpisodeSummary.KIND
    summary: EpisodeSummary


@dataclass(frozen=True)
class DemoSeen:
    """A demo on the bus: only its length and maker matter here, for ``queries.csv``."""

    LABEL: ClassVar[str] = Demo.KIND
    demo: Demo


@dataclass(frozen=True)
class AckArrived:
    """The learner's ack of a demo: a stored one answers its query."""

    LABEL: ClassVar[str] = DemoAck.KIND
    ack: DemoAck


@dataclass(frozen=True)
class LearnerProgress:
    """The learner's status: its env step dates the queries made from now on."""

    LABEL: ClassVar[str] = LearnerStatus.KIND
    status: LearnerStatus


@dataclass(frozen=True)
class RequestReturned:
    """A demonstrator gave a request back unanswered: it is re-sent at once."""

    LABEL: ClassVar[str] = DemoReturn.KIND
    returned: DemoReturn


@dataclass(frozen=True)
class DemonstratorLiveness:
    """A demonstrator's liveliness token, which names its kind, appeared (``alive``) or went."""

    LABEL: ClassVar[str] = "alive"
    worker_id: str
    kind: DemonstratorKind
    alive: bool


BrokerEvent = (
    EpisodeArrived
    | DemoSeen
    | AckArrived
    | LearnerProgress
    | RequestReturned
    | DemonstratorLiveness
)
