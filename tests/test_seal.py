"""The run's seal: a copy is opened only with the run's key, and taken once."""

from __future__ import annotations

from services.seal import Opened, ReplayGuard, Seal, new_sender_id

KEY = Seal(b"the run's key")
NOW = 1_000_000.0


WHERE = "early/run/episodes"


def sealed(count: int, sender: bytes, sent_at: float = NOW, payload: bytes = b"msg") -> Opened:
    opened = KEY.opened(payload, WHERE, KEY.of(payload, WHERE, sender, count, sent_at))
    assert opened is not None
    return opened


def test_only_the_runs_key_opens_a_copy_and_any_change_breaks_it():
    sender = new_sender_id()
    attachment = KEY.of(b"payload", WHERE, sender, 3, NOW)
    opened = KEY.opened(b"payload", WHERE, attachment)
    assert opened is not None and (opened.sender, opened.count, opened.sent_at) == (sender, 3, NOW)
    assert Seal(b"another run's key").opened(b"payload", WHERE, attachment) is None
    assert KEY.opened(b"payloae", WHERE, attachment) is None
    assert KEY.opened(b"payload", WHERE, None) is None
    assert KEY.opened(b"payload", WHERE, attachment[:-1]) is None
    later = KEY.of(b"payload", WHERE, sender, 4, NOW)  # a header moved onto another digest
    assert KEY.opened(b"payload", WHERE, later[:24] + attachment[24:]) is None


def test_a_copy_put_on_another_key_does_not_open():
    attachment = KEY.of(b"request", "early/run/demo/request/rrt-0", new_sender_id(), 0, NOW)
    assert KEY.opened(b"request", "early/run/demo/request/rrt-0", attachment) is not None
    assert KEY.opened(b"request", "early/run/demo/request/human-t", attachment) is None


def test_each_copy_is_taken_once_even_out_of_order():
    guard, sender = ReplayGuard(window=8), new_sender_id()
    assert [guard.problem(sealed(n, sender), NOW) for n in (0, 1, 5, 3, 2)] == [None] * 5
    assert [guard.problem(sealed(n, sender), NOW) for n in (5, 3, 0)] == ["replayed"] * 3
    assert guard.problem(sealed(4, sender), NOW) is None
    assert guard.problem(sealed(20, sender), NOW) is None
    # Further behind the newest than the window remembers: refused, taken or not.
    assert guard.problem(sealed(12, sender), NOW) == "replayed"
    assert guard.problem(sealed(13, sender), NOW) is None


def test_publishers_are_counted_apart():
    guard, first, second = ReplayGuard(), new_sender_id(), new_sender_id()
    assert guard.problem(sealed(0, first), NOW) is None
    assert guard.problem(sealed(0, second), NOW) is None
    assert guard.problem(sealed(0, first), NOW) == "replayed"


def test_an_old_copy_is_stale_even_to_a_receiver_that_never_saw_it():
    guard, sender = ReplayGuard(max_age=300.0), new_sender_id()
    assert guard.problem(sealed(0, sender, sent_at=NOW - 301.0), NOW) == "stale"
    assert guard.problem(sealed(1, sender, sent_at=NOW - 299.0), NOW) is None
    # A sender's clock a little ahead of the receiver's is no reason to refuse.
    assert guard.problem(sealed(2, sender, sent_at=NOW + 5.0), NOW) is None
