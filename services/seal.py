"""The run's seal: only holders of the run's key are heard, and nothing is heard twice.

In a run with a key every message is sealed by its sender and checked by each of
its receivers, whatever its kind: every kind can harm a run when forged (a status
ends it, transitions and demos poison what the learner trains on, a summary steers
the broker's queries, credit lets an actor run ahead, a return or a form is taken
as a person's), and one rule for all needs no judging which kinds matter::

    seal = Seal(b"the run's key")
    attachment = seal.of(payload, "early/run/status", publisher_id, 7, time.time())
    opened = seal.opened(payload, "early/run/status", attachment)  # None: not this key's
    guard = ReplayGuard()
    guard.problem(opened, now=time.time())        # None, then "replayed" for the same copy

The HMAC covers the key expression the copy was put on, and the attachment carries
who put it (a publisher's random id), its count on that publisher and when it was put,
all under the HMAC: a copy captured off the bus and put on another key (a request
meant for one demonstrator, put to another) opens for no receiver, and put again on
its own key is refused by a receiver that took it already, and by any receiver once
it is older than :data:`MAX_AGE_SECONDS`.
"""

from __future__ import annotations

import hashlib
import hmac
import os
import struct
from dataclasses import dataclass

# The run's secret key: the launcher makes one per launch; in a run of hand-started
# services each one is given the same (none: nothing is sealed).
RUN_KEY_ENV = "EARLY_RUN_KEY"
# Where an embedded run keeps its key while it runs (owner-only), so that `early status`
# checks what it shows.
RUN_KEY_FILE = "run_key"

# A sealed copy older than this is refused, so a captured one is of use to nobody for
# long, even to a receiver started after it was sent; hosts' clocks must agree this well.
MAX_AGE_SECONDS = 300.0
# How far behind its publisher's newest count a copy may arrive and still be taken once:
# zenoh keeps a publisher's order, so this is room to spare.
REPLAY_WINDOW = 1024

_HEADER = struct.Struct(">8sQd")  # the publisher's id, its count, the wall-clock time of put
_DIGEST_BYTES = hashlib.sha256().digest_size
SENDER_ID_BYTES = 8


def run_key_from_environment() -> str | None:
    """The run's key in ``$EARLY_RUN_KEY`` (None: not given)."""
    return os.environ.get(RUN_KEY_ENV) or None


def new_sender_id() -> bytes:
    """A publisher's id for its seals: random, so a restarted process never reuses one."""
    return os.urandom(SENDER_ID_BYTES)


@dataclass(frozen=True)
class Opened:
    """What a valid seal says of its copy: who put it, its count there, and when."""

    sender: bytes
    count: int
    sent_at: float


class Seal:
    """An HMAC of each payload and its header under the run's key, as the sample's attachment.

    Sealing and checking an actor's 16-step ``TransitionBatch``, replay check
    included, takes about 10 us, under a fifth of encoding it (docs/performance.md).
    """

    def __init__(self, key: bytes):
        if not key:
            raise ValueError("a seal needs a non-empty key")
        self._key = key

    def of(
        self,
        payload: bytes | bytearray | memoryview,
        key: str,
        sender: bytes,
        count: int,
        sent_at: float,
    ) -> bytes:
        """The attachment of ``payload`` put on key expression ``key``."""
        header = _HEADER.pack(sender, count, sent_at)
        where = key.encode()
        mac = hmac.new(self._key, header, hashlib.sha256)
        mac.update(len(where).to_bytes(4, "big") + where)
        mac.update(payload)
        return header + mac.digest()

    def opened(self, payload: bytes, key: str, attachment: bytes | None) -> Opened | None:
        """The header of a copy sealed with this run's key for key expression ``key``;
        ``None`` for any other copy."""
        if attachment is None or len(attachment) != _HEADER.size + _DIGEST_BYTES:
            return None
        sender, count, sent_at = _HEADER.unpack_from(attachment)
        if not hmac.compare_digest(self.of(payload, key, sender, count, sent_at), attachment):
            return None
        return Opened(sender, count, sent_at)


class ReplayGuard:
    """One receiver's memory of the sealed copies it took: each is taken once.

    Per publisher it keeps the newest count and a bit for each of the
    :data:`REPLAY_WINDOW` counts below it; a copy whose bit is set, or that is
    further behind, or older than ``max_age`` seconds, is refused. Not thread-safe:
    a zenoh subscriber delivers one sample at a time.
    """

    def __init__(self, max_age: float = MAX_AGE_SECONDS, window: int = REPLAY_WINDOW):
        self.max_age = max_age
        self.window = window
        self._newest: dict[bytes, int] = {}
        self._seen: dict[bytes, int] = {}  # bit k: count newest - k was taken

    def problem(self, opened: Opened, now: float) -> str | None:
        """Why the copy is refused (``"stale"`` or ``"replayed"``); ``None``: take it,
        and it is remembered as taken."""
        if now - opened.sent_at > self.max_age:
            return "stale"
        newest = self._newest.get(opened.sender)
        if newest is None or opened.count > newest:
            shift = self.window if newest is None else opened.count - newest
            seen = self._seen.get(opened.sender, 0)
            self._seen[opened.sender] = ((seen << shift) | 1) & ((1 << self.window) - 1)
            self._newest[opened.sender] = opened.count
            return None
        age = newest - opened.count
        bit = 1 << age
        if age >= self.window or self._seen[opened.sender] & bit:
            return "replayed"
        self._seen[opened.sender] |= bit
        return None
