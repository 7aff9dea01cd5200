"""Helpers that several test modules share: an inbox, a /metrics scraper and a poller.

pytest's default ("prepend") import mode puts ``tests/`` on ``sys.path`` for the test
modules here (there is no ``tests/__init__.py``), so they import this as ``support``::

    from support import Inbox, child_env, metric, scrape, wait_for
"""

from __future__ import annotations

import math
import os
import subprocess
import threading
import time
import urllib.request
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, TypeVar

from prometheus_client.parser import text_string_to_metric_families

from services.messages import LearnerStatus

T = TypeVar("T")


def learner_done(env_step: int) -> LearnerStatus:
    """The status a learner sends when its run is over at ``env_step``: actors stop on it."""
    nothing = {name: 0 for name in ("updates", "demos_used", "demo_budget")}
    nothing |= {"success_rate": 0.0, "steps_per_second": 0.0}
    return LearnerStatus(env_step=env_step, total_steps=env_step, done=True, **nothing)


def child_env(tmp_path: Path) -> dict[str, str]:
    """The environment for a process a test starts (an ``early`` command, a service, a
    benchmark): this one's, with its own cache under ``tmp_path`` and one torch thread."""
    return {**os.environ, "XDG_CACHE_HOME": str(tmp_path / "cache"), "EARLY_TORCH_THREADS": "1"}


Samples = dict[tuple[str, tuple[tuple[str, str], ...]], float]
"""A scraped /metrics page: each sample's value, keyed by its name and sorted labels."""


class Inbox:
    """Collects what a subscriber thread hands it, for the test thread to wait on.

    It is the subscriber's callback; the test then waits for a count or a match::

        inbox = Inbox()
        subscribe(session, keys.status, LearnerStatus, inbox, rejected)
        assert inbox.wait(1, timeout=5.0)  # the first one came (the test words the failure)
        done = inbox.wait_for(lambda s: s.done, timeout=60.0)  # the first that matches
        seen = inbox.snapshot()  # a copy to look through while more arrive

    ``items`` is the list itself, for a test to read once nothing more is coming.
    """

    def __init__(self) -> None:
        self.items: list[Any] = []
        self._cond = threading.Condition()

    def __call__(self, item: Any) -> None:
        with self._cond:
            self.items.append(item)
            self._cond.notify_all()

    def snapshot(self) -> list[Any]:
        """The items so far, copied under the lock: the subscriber may append meanwhile."""
        with self._cond:
            return list(self.items)

    def wait(self, n: int, timeout: float) -> bool:
        """Whether the first ``n`` items came within ``timeout`` seconds."""
        with self._cond:
            return self._cond.wait_for(lambda: len(self.items) >= n, timeout)

    def wait_for(self, pred: Callable[[Any], bool], timeout: float) -> Any:
        """The first item ``pred`` accepts; AssertionError if none comes within ``timeout``."""
        with self._cond:
            found: list[Any] = []

            def seen() -> bool:
                found[:] = [m for m in self.items if pred(m)][:1]
                return bool(found)

            assert self._cond.wait_for(seen, timeout), "no such message in time"
            return found[0]


def scrape(port: int) -> Samples:
    """Every sample of the /metrics page on ``port``, keyed by name and sorted labels."""
    with urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=5) as page:
        text = page.read().decode()
    return {
        (s.name, tuple(sorted(s.labels.items()))): s.value
        for family in text_string_to_metric_families(text)
        for s in family.samples
    }


def sample(samples: Samples, name: str, **labels: str) -> float:
    """The value of the sample with exactly these labels (none: the unlabelled one).

    NaN when there is no such sample, so any comparison a test asserts on it fails.
    """
    return samples.get((name, tuple(sorted(labels.items()))), math.nan)


def metric(port: int, name: str, **labels: str) -> float:
    """One sample read from a fresh scrape; see :func:`sample`."""
    return sample(scrape(port), name, **labels)


def wait_for(
    what: str,
    check: Callable[[], T],
    timeout: float,
    *,
    every: float = 0.1,
    alive: Mapping[str, subprocess.Popen[Any]] | None = None,
    log: Path | Callable[[], str] | None = None,
) -> T:
    """The first truthy value of ``check()``, tried every ``every`` seconds.

    It is tried once more after ``timeout`` has passed, so a sleep that overruns on a
    loaded machine cannot turn a met condition into a failure. A timeout raises an
    AssertionError naming ``what``; a process in ``alive`` (by name) that exits fails it
    at once, since waiting out the timeout for a dead service only hides what happened.
    Either message ends with ``log``, the last of a log file or a function's text (say,
    the tails of several logs), so that the failure says why.
    """
    deadline = time.monotonic() + timeout
    while not (value := check()):
        for name, process in (alive or {}).items():
            if process.poll() is not None:
                raise AssertionError(f"{name} exited with {process.returncode}{_logs(log)}")
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what}{_logs(log)}")
        time.sleep(every)
    return value


def _logs(log: Path | Callable[[], str] | None) -> str:
    """What ``log`` gives, on lines of its own after a failure message."""
    if log is None:
        text = ""
    elif isinstance(log, Path):
        text = log.read_text(errors="replace")[-3000:] if log.is_file() else ""
    else:
        text = log()
    return f"\n{text}" if text else ""
