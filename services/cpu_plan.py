"""Where the embedded run's threads may run: the learner's training thread on a core of its own.

On a small machine the embedded run's services share few cores: the learner's
training thread wants one whole core, and the actor, the hub, the broker, the
oracle and every service's zenoh threads together want about half of another.
Left to the kernel, they land on the training thread's core now and then and
preempt it (150 times a second on 2 cores), and each update comes back to a cold
cache. A plan keeps the training thread on one core and everything else off it::

    plan = CpuPlan.for_cores(os.sched_getaffinity(0), training_threads=1)  # None: no split
    env = plan.to_env(os.environ)                        # the services read it back
    ...
    plan = CpuPlan.from_env()          # in the learner, once its threads are up
    plan.pin_training_thread()         # this thread: plan.training; every other: plan.others

Two runs that each kept a core for training would share it, so one run at a
time holds the plan: :func:`claim` takes a machine-wide lock for the run's
lifetime (the kernel drops it when the launcher exits, however it exits), and a
second run started meanwhile runs without one. Grids of parallel runs set
``EARLY_CPU_PLAN=none`` for all of theirs.

Linux only (``os.sched_setaffinity`` on thread ids); elsewhere there is no plan.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import IO

ENV_VAR = "EARLY_CPU_PLAN"
LOCK_PATH = Path(tempfile.gettempdir()) / "early-cpu-plan.lock"


@dataclass(frozen=True)
class CpuPlan:
    """The learner's training thread on ``training``; every other thread on ``others``."""

    training: frozenset[int]
    others: frozenset[int]

    @classmethod
    def for_cores(cls, cores: Iterable[int], training_threads: int) -> CpuPlan | None:
        """The last core for training, the rest for everything else.

        None below 2 cores, and when the learner trains on more than one torch
        thread: its OpenMP workers are threads of their own, which the plan would
        put off the training core with the rest.
        """
        ordered = sorted(cores)
        if len(ordered) < 2 or training_threads != 1 or not hasattr(os, "sched_setaffinity"):
            return None
        return cls(frozenset(ordered[-1:]), frozenset(ordered[:-1]))

    @classmethod
    def parse(cls, text: str) -> CpuPlan:
        """``"1/0"``: training on core 1, the rest on core 0 (``"3/0,1,2"`` on four)."""
        try:
            training, others = text.split("/")
            plan = cls(_cores(training), _cores(others))
        except ValueError as error:
            raise ValueError(f"{ENV_VAR} must look like 1/0 or 3/0,1,2, got {text!r}") from error
        if not plan.training or not plan.others or plan.training & plan.others:
            raise ValueError(f"{ENV_VAR} needs two disjoint, non-empty core sets, got {text!r}")
        return plan

    @classmethod
    def from_env(cls, environ: Mapping[str, str] = os.environ) -> CpuPlan | None:
        """The plan in ``$EARLY_CPU_PLAN``; None when unset or ``none``."""
        text = environ.get(ENV_VAR, "").strip()
        return cls.parse(text) if text and text != "none" else None

    def __str__(self) -> str:
        return f"{_text(self.training)}/{_text(self.others)}"

    def describe(self) -> str:
        return f"training thread on core {_text(self.training)}, the rest on {_text(self.others)}"

    def to_env(self, environ: Mapping[str, str]) -> dict[str, str]:
        return {**environ, ENV_VAR: str(self)}

    @staticmethod
    def allow(cores: Iterable[int]) -> None:
        """Every thread of this process on ``cores`` again (undoes a plan in this process)."""
        for thread in _threads():
            _set(thread, frozenset(cores))

    def keep_off_training(self) -> None:
        """Every thread of this process on ``others`` (a service that does not train)."""
        for thread in _threads():
            _set(thread, self.others)

    def pin_training_thread(self) -> None:
        """This thread alone on ``training``; every other thread of the process on ``others``.

        Threads started later inherit their starter's cores: start the training
        thread's helpers (zenoh's, the metrics server's) before calling this.
        """
        me = _this_thread()
        for thread in _threads():
            _set(thread, self.training if thread == me else self.others)


def claim(path: Path = LOCK_PATH) -> IO[bytes] | None:
    """The machine's plan lock, held while the returned file stays open; None if taken.

    Another user's lock file (not ours to open) counts as taken.
    """
    import fcntl  # Linux, as the plan itself

    try:
        lock = path.open("ab")
    except OSError:
        return None
    try:
        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        lock.close()
        return None
    return lock


def _cores(text: str) -> frozenset[int]:
    return frozenset(int(core) for core in text.split(",") if core.strip())


def _text(cores: frozenset[int]) -> str:
    return ",".join(str(core) for core in sorted(cores))


def _this_thread() -> int:
    return os.gettid() if hasattr(os, "gettid") else os.getpid()


def _threads() -> list[int]:
    return [int(entry.name) for entry in Path("/proc/self/task").iterdir()]


def _set(thread: int, cores: frozenset[int]) -> None:
    with contextlib.suppress(ProcessLookupError):  # the thread ended while we walked the list
        os.sched_setaffinity(thread, cores)
