"""The main loop's side of flow control: batches waiting to be learned from, and credit out.

:class:`Arrivals` keeps :class:`~services.learner.flow.FlowControl`'s books from the
events the intake queued, holds the batches that have arrived in order, and sends each
actor its :class:`~services.messages.Credit` when it changes (and all of them now and
then: they are cumulative, so a lost one costs nothing)::

    arrivals = Arrivals(FlowControl(total_steps=100_000, window=1), metrics, open_credit)
    arrivals.arrived(batch)                        # a BatchArrived's batch
    batch = arrivals.next()                        # into the replay; its updates become owed
    trained = arrivals.finish()                    # trained on: EpisodeTrained if it ended one
    if trained is not None:
        arrivals.score_with(trained.actor_id, critics_version)
    arrivals.send_credit(env_step=1234, now=time.monotonic())
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

from services.bus import Publisher
from services.learner.events import EpisodeTrained
from services.learner.flow import FlowControl
from services.learner.metrics import LearnerMetrics
from services.messages import Credit, EpisodeSummary, TransitionBatch

CREDIT_EVERY = 0.5  # seconds between re-sends of every grant (they are cumulative)


@dataclass
class Arrival:
    """A batch that has arrived and waits to be learned from."""

    batch: TransitionBatch
    count: int  # the actor's env steps at it, as flow control counts them


class Arrivals:
    """The batches received and not yet trained on, and each live actor's credit.

    ``open_credit(actor_id)`` makes the publisher of an actor's credit, on first use.
    """

    def __init__(
        self,
        flow: FlowControl,
        metrics: LearnerMetrics,
        open_credit: Callable[[str], Publisher],
    ):
        self.flow = flow
        self.metrics = metrics
        self.open_credit = open_credit
        self.queue: deque[Arrival] = deque()
        self.current: Arrival | None = None  # the batch being trained on
        self.sent_grants: dict[str, tuple[int, int, int]] = {}  # the last Credit's numbers
        # Per actor, the version of the critics sent for its last episode trained on.
        self.scoring_critics: dict[str, int] = {}
        self.credit_out: dict[str, Publisher] = {}
        self._next_credit = 0.0

    # ------------------------------------------------------------------ what the intake saw

    def arrived(self, batch: TransitionBatch) -> None:
        lost = self.flow.lost_batches
        count = self.flow.arrived(batch.actor_id, batch.seq, batch.env_steps, len(batch.rewards))
        self.metrics.lost.inc(self.flow.lost_batches - lost)
        if count is not None:  # None: a copy resent by a waiting actor
            self.queue.append(Arrival(batch, count))

    def reported(self, summary: EpisodeSummary, at: float) -> None:
        lost = self.flow.lost_batches
        # Senders that do not say which batch ended the episode sent it as one.
        last = summary.last_batch if summary.last_batch >= 0 else summary.episode
        self.flow.reported(summary.actor_id, last, summary.env_steps, at)
        self.metrics.lost.inc(self.flow.lost_batches - lost)

    def join(self, actor_id: str) -> bool:
        """A live actor; ``True`` if it is new (then it needs weights)."""
        return self.flow.join(actor_id)

    def leave(self, actor_id: str) -> None:
        """The actor is gone: its credit, and the publisher of it, go too."""
        self.flow.leave(actor_id)
        self.sent_grants.pop(actor_id, None)
        self.scoring_critics.pop(actor_id, None)
        publisher = self.credit_out.pop(actor_id, None)
        if publisher is not None:
            publisher.close()

    # ------------------------------------------------------------------ the batch trained on

    def next(self) -> TransitionBatch:
        """The oldest batch waiting, which becomes the one being trained on."""
        self.current = self.queue.popleft()
        return self.current.batch

    def finish(self) -> EpisodeTrained | None:
        """The current batch's updates are done: it counts as consumed. If it ended an
        episode, that actor should get the critics that trained on all of it
        (:meth:`score_with`) before the credit that says so."""
        arrival, self.current = self.current, None
        if arrival is None:
            return None
        self.flow.consumed(arrival.batch.actor_id, arrival.count)
        return EpisodeTrained(arrival.batch.actor_id) if arrival.batch.episode_end else None

    def score_with(self, actor_id: str, critics: int) -> None:
        """The version of the critics ``actor_id`` scores its last episode trained on with."""
        self.scoring_critics[actor_id] = critics

    @property
    def idle(self) -> bool:
        """No batch waits and none is being trained on."""
        return not self.queue and self.current is None

    def queued_steps(self) -> int:
        return sum(len(a.batch.rewards) for a in self.queue)

    def current_steps(self) -> int:
        return len(self.current.batch.rewards) if self.current is not None else 0

    def backlog_steps(self) -> int:
        """Env steps received and not yet trained on (queued, or in the current batch)."""
        return self.queued_steps() + self.current_steps()

    def waiting_for_weights(self) -> bool:
        """Whether an actor has sent nothing yet: it may have missed every weights message."""
        return any(a.last_seq < 0 for a in self.flow.accounts.values())

    # ------------------------------------------------------------------ credit

    def send_credit(self, env_step: int, now: float, hold: bool = False) -> None:
        """Each grant that changed, or every grant when a re-send is due; ``hold`` grants
        nothing new. ``env_step`` is the learner's count, for the actors' metrics."""
        grants = self.flow.grants(self.backlog_steps(), now, hold=hold)
        resend = now >= self._next_credit
        if resend:
            self._next_credit = now + CREDIT_EVERY
        for actor_id, grant in grants.items():
            consumed = self.flow.accounts[actor_id].consumed
            critics = self.scoring_critics.get(actor_id, -1)
            if resend or self.sent_grants.get(actor_id) != (grant, consumed, critics):
                self.sent_grants[actor_id] = (grant, consumed, critics)
                self.credit(actor_id).send(
                    Credit(
                        actor_id=actor_id,
                        grant=grant,
                        env_step=env_step,
                        consumed=consumed,
                        critics=critics,
                    )
                )

    def credit(self, actor_id: str) -> Publisher:
        if actor_id not in self.credit_out:
            self.credit_out[actor_id] = self.open_credit(actor_id)
        return self.credit_out[actor_id]
