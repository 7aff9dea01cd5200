"""Flow control between actors and the learner, in the spirit of Reverb's rate limiters.

The learner gives each actor a cumulative allowance of env steps,
``Credit.grant``, counted as the actor counts its own steps. The learner's side
of it is this bookkeeping, with no bus and no clock of its own::

    flow = FlowControl(total_steps=100_000, window=16)
    flow.join("a1")
    flow.grants(backlog=0)                           # {"a1": 16}
    count = flow.arrived("a1", seq=0, env_steps=16, steps=16)   # a batch came in
    flow.consumed("a1", count)                       # ... and was trained on
    flow.grants(backlog=0)                           # {"a1": 32}

Three rules bound a grant:

1. lag: an actor may be at most ``window`` steps past its last batch the learner
   has consumed (received and trained on at the update-to-data ratio);
2. backpressure: no credit at all while the learner's backlog (steps received,
   not yet trained on) exceeds ``window``;
3. budget: the credit outstanding over all live actors never exceeds the steps
   the run still needs.

An actor sends what it has played before it waits for credit (see
:mod:`services.actor.service`), so no step is ever stranded in an actor waiting
for credit that only its own steps would bring: any window of one step or more
is free of deadlock, and batches need not be whole episodes.

Counting in the actor's own steps makes lost batches harmless: the next batch's
``env_steps`` covers them. A batch lost while its actor waits for credit would
leave nothing to cover it; the actor resends its last batch while it waits
(:meth:`arrived` drops the copies), and its (reliable) episode summaries stand
in for an episode's last batch that has not come ``loss_timeout`` seconds after
its summary. An actor that leaves (its liveliness token goes) takes its
outstanding credit off the books.
"""

from __future__ import annotations

from dataclasses import dataclass

# How far an actor's policy may lag the learner's. Inline, the policy acting is the one
# just trained; here an actor acts on weights up to ``publish_every`` updates old and may
# run ``window`` steps past what the learner trained on. Every such lag showed in the
# learning: wider windows and sparser weights made distributed runs stall or converge
# later than inline, even a window of 2 (docs/results.md). So the actor runs in lockstep
# with the learner and gets the policy after every update.
#
# Training ahead moves the lag from the policy to the data: while an actor takes the step
# it was just granted, the learner runs the update owed for it on the buffer without that
# one step, so the actor still acts on weights with every update inline would have done.
# That hides lockstep's round trip behind the update without a policy lag (one actor:
# 0.90x inline's steps/s against lockstep's 0.56x, docs/performance.md).
DEFAULT_PUBLISH_EVERY = 1
DEFAULT_WINDOW = 1
# Updates the learner may run for steps an actor has been granted and not yet sent.
DEFAULT_TRAIN_AHEAD = 1


@dataclass
class Account:
    """What the learner knows of one actor, in the actor's count of env steps."""

    grant: int = 0  # cumulative steps the actor may take
    known: int = 0  # the actor's count at its last batch that arrived
    consumed: int = 0  # the actor's count at its last batch the learner trained on
    last_seq: int = -1
    pending: int = 0  # batches arrived and not yet trained on
    reported: int = 0  # env steps of its latest episode summary
    reported_seq: int = -1
    reported_at: float = 0.0

    @property
    def outstanding(self) -> int:
        return max(0, self.grant - self.known)


class FlowControl:
    """Per-actor credit from what the learner has received and consumed; see the module doc."""

    def __init__(self, total_steps: int, window: int, loss_timeout: float = 5.0):
        if window < 1:
            raise ValueError(f"window must be at least one env step, got {window}")
        self.total_steps = total_steps
        self.window = window
        self.loss_timeout = loss_timeout
        self.accounts: dict[str, Account] = {}
        self.gone: set[str] = set()
        self.received = 0  # steps arrived, from every actor, live or not
        self.lost_batches = 0
        self.duplicates = 0

    # ------------------------------------------------------------------ what happens

    def join(self, actor_id: str) -> bool:
        """A live actor (seen by liveliness or a first batch); ``True`` if it is new."""
        self.gone.discard(actor_id)
        if actor_id in self.accounts:
            return False
        self.accounts[actor_id] = Account()
        return True

    def leave(self, actor_id: str) -> None:
        """The actor is gone: its credit no longer holds back the budget."""
        self.accounts.pop(actor_id, None)
        self.gone.add(actor_id)

    def arrived(self, actor_id: str, seq: int, env_steps: int, steps: int) -> int | None:
        """A batch of ``steps`` came in; the actor's count at it (for :meth:`consumed`).

        ``None`` for a copy of a batch already here (an actor resends its last batch
        while it waits for credit): drop it.
        """
        account = self.accounts.get(actor_id)
        if account is not None and seq <= account.last_seq:
            self.duplicates += 1
            return None
        self.received += steps
        if account is None and actor_id not in self.gone:
            self.join(actor_id)  # discovered by its first batch
            account = self.accounts[actor_id]
        if account is None:  # a straggler from an actor that has left
            return env_steps
        if seq > account.last_seq + 1 and account.last_seq >= 0:
            self.lost_batches += seq - account.last_seq - 1
        account.last_seq = seq
        # env_steps 0: a sender that does not count; then count what arrived.
        count = env_steps if env_steps > 0 else account.known + steps
        account.known = max(account.known, count)
        account.pending += 1
        return count

    def consumed(self, actor_id: str, count: int) -> None:
        """The learner has trained on the batch :meth:`arrived` returned ``count`` for."""
        account = self.accounts.get(actor_id)
        if account is not None:
            account.consumed = max(account.consumed, count)
            account.pending = max(0, account.pending - 1)

    def reported(self, actor_id: str, last_batch: int, env_steps: int, now: float) -> None:
        """An episode summary: the actor had taken ``env_steps`` when the episode whose last
        batch is ``last_batch`` ended."""
        account = self.accounts.get(actor_id)
        if account is not None and env_steps > account.reported:
            account.reported, account.reported_seq, account.reported_at = (
                env_steps,
                last_batch,
                now,
            )

    # ------------------------------------------------------------------ the rules

    def grants(self, backlog: int, now: float = 0.0, hold: bool = False) -> dict[str, int]:
        """Every live actor's grant after applying the rules; grants never shrink.

        ``backlog`` is the learner's steps received and not yet trained on; ``hold``
        grants nothing new (e.g. while demo-then-train waits for its demos).
        """
        self._write_off_lost_batches(now)
        if not hold and backlog <= self.window and self.received < self.total_steps:
            free = self.total_steps - self.received - self.outstanding
            # The actor with the least credit in hand is served first.
            for account in sorted(self.accounts.values(), key=lambda a: a.outstanding):
                lag_limit = account.consumed + self.window
                grant = account.grant + max(0, min(lag_limit - account.grant, free))
                free -= grant - account.grant
                account.grant = grant
        return {actor_id: account.grant for actor_id, account in self.accounts.items()}

    @property
    def outstanding(self) -> int:
        """Steps granted to live actors that have not arrived (taken or not)."""
        return sum(account.outstanding for account in self.accounts.values())

    def _write_off_lost_batches(self, now: float) -> None:
        for account in self.accounts.values():
            overdue = now - account.reported_at >= self.loss_timeout
            if account.reported > account.known and overdue:
                if account.reported_seq > account.last_seq:
                    self.lost_batches += account.reported_seq - account.last_seq
                    account.last_seq = account.reported_seq
                account.known = account.reported
                if account.pending == 0:  # nothing else of it waits to be trained on
                    account.consumed = max(account.consumed, account.reported)
