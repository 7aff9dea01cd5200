"""Torch's thread count chosen while a learner runs, from the learner's own update times.

No fixed count is right on a small machine: on two cores of its own a second
thread made SAC's update about 1.5-2.7x faster, and beside another busy process it
made it 3-10x slower (docs/performance.md), and a machine's load changes while a
run goes on. So the learner times its updates at each candidate count in turn,
keeps the fastest and looks again now and then::

    tuner = ThreadTuner(candidates=(1, 2))
    for _ in range(steps):
        started = time.perf_counter()
        learner.update()
        tuner.record(time.perf_counter() - started)
    tuner.threads   # the count in use now

A look (a *probe*) times ``probe_updates`` updates at each candidate, after
``settle_updates`` that let the switch's new threads wake. The fastest mean (not
the median: beside a busy process a second thread's updates are mostly quick, with
a few that wait many times as long, and throughput is the mean) is kept for
``hold_seconds``, a hold that doubles each time a probe keeps the same count (to
``max_hold_seconds``), so that once the machine is steady probing costs little; a
probe starts at once when the kept count's updates slow to ``slowdown`` times their
probed mean (another process has started) and it is not the fewest. A candidate is
given up at its first update slower than ``give_up`` times the fastest mean of the
probe so far, so a probe beside a busy process costs about one slow update.

It changes nothing but speed: SAC's update gives the same numbers bit for bit at
any thread count on the CPU (tests/test_thread_tuner.py checks a run's metrics).
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable, Sequence

import torch


def candidate_threads(cores: int) -> tuple[int, ...]:
    """The counts to try on ``cores`` usable cores: powers of two below it, and it.

    >>> candidate_threads(2), candidate_threads(6), candidate_threads(1)
    ((1, 2), (1, 2, 4, 6), (1,))
    """
    counts = {cores}
    count = 1
    while count < cores:
        counts.add(count)
        count *= 2
    return tuple(sorted(counts))


class ThreadTuner:
    """Keeps torch at whichever of ``candidates`` thread counts ran updates fastest."""

    def __init__(
        self,
        candidates: Sequence[int],
        probe_updates: int = 24,
        settle_updates: int = 2,
        hold_seconds: float = 15.0,
        max_hold_seconds: float = 300.0,
        slowdown: float = 1.5,
        give_up: float = 2.0,
        clock: Callable[[], float] = time.monotonic,
        set_threads: Callable[[int], None] = torch.set_num_threads,
    ):
        if not candidates or min(candidates) < 1:
            raise ValueError(f"candidates must be thread counts of at least 1, got {candidates}")
        if probe_updates < 1 or settle_updates < 0:
            raise ValueError("probe_updates must be at least 1 and settle_updates at least 0")
        self.candidates = tuple(candidates)
        self.probe_updates = probe_updates
        self.settle_updates = settle_updates
        self.initial_hold = hold_seconds
        self.max_hold = max_hold_seconds
        self.slowdown = slowdown
        self.give_up = give_up
        self.clock = clock
        self.set_threads = set_threads
        self.hold = hold_seconds
        self.probes = 0  # probes finished
        self.switches = 0  # times a probe's choice differed from the count held before it
        self.kept: int | None = None  # the count a finished probe chose
        self.means: dict[int, float] = {}  # this or the last probe's mean seconds per count
        self._times: list[float] = []
        self._skip = 0
        self._probing: list[int] = []
        self._held_since = 0.0
        self._start_probe()

    @property
    def threads(self) -> int:
        """The thread count in use."""
        return self._probing[0] if self._probing else self._kept()

    def record(self, seconds: float) -> None:
        """One update's wall time at the thread count in use."""
        if self._probing and self.means and seconds > self.give_up * min(self.means.values()):
            # Hopeless: beside a busy process one 2-thread update took up to 60 times a
            # 1-thread one, so a count this slow is not timed any further.
            self._end_candidate(seconds)
            return
        if self._skip:
            self._skip -= 1
            return
        self._times.append(seconds)
        if len(self._times) < self.probe_updates:
            return
        mean = statistics.fmean(self._times)
        self._times.clear()
        if self._probing:
            self._end_candidate(mean)
        else:
            # Slower at the fewest threads means more load, which more threads only worsen.
            kept = self._kept()
            slowed = mean > self.slowdown * self.means[kept] and kept > self.candidates[0]
            if slowed:
                self.hold = self.initial_hold  # the machine changed: look again soon after
            if slowed or self._hold_over():
                self._start_probe()

    def state(self) -> dict[str, object]:
        """What it chose and how often it looked, for a run's summary."""
        return {
            "tuned": True,
            "candidates": list(self.candidates),
            "threads": self.threads,
            "probes": self.probes,
            "switches": self.switches,
            "mean_update_ms": {str(n): round(s * 1000, 3) for n, s in self.means.items()},
        }

    def _start_probe(self) -> None:
        self._probing = list(self.candidates)
        self.means = {}
        self._use(self._probing[0])

    def _end_candidate(self, mean: float) -> None:
        self.means[self._probing.pop(0)] = mean
        if self._probing:
            self._use(self._probing[0])
        else:
            self._finish_probe()

    def _finish_probe(self) -> None:
        best = min(self.means, key=self.means.__getitem__)
        if best == self.kept:
            self.hold = min(2 * self.hold, self.max_hold)
        else:
            self.switches += self.kept is not None
            self.hold = self.initial_hold
        self.kept = best
        self.probes += 1
        self._use(best)
        self._held_since = self.clock()

    def _use(self, threads: int) -> None:
        self.set_threads(threads)
        self._skip = self.settle_updates
        self._times.clear()

    def _hold_over(self) -> bool:
        return self.clock() - self._held_since >= self.hold

    def _kept(self) -> int:
        assert self.kept is not None
        return self.kept
