"""Torch threading for a small CPU machine, set once per process, and the device of SAC."""

from __future__ import annotations

import contextlib
import os

import torch

from early.config import DEVICES


def resolve_device(name: str) -> torch.device:
    """The torch device for ``--device``: ``auto`` is cuda when there is one, else cpu.

    >>> resolve_device("cpu")
    device(type='cpu')

    ``ValueError`` for ``cuda`` where torch sees no CUDA device, and for other names.
    """
    if name not in DEVICES:
        raise ValueError(f"unknown device {name!r}; choose one of {', '.join(DEVICES)}")
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cuda" and not torch.cuda.is_available():
        raise ValueError("torch sees no CUDA device here; use cpu or auto")
    return torch.device(name)


_configured = False
THREADS_ENV = "EARLY_TORCH_THREADS"  # torch threads for every process of the project


def configure_torch(threads: int | None = None) -> int:
    """Use every core (or ``threads``, or ``$EARLY_TORCH_THREADS``) for torch's intra-op pool.

    Returns the thread count in use. Inter-op threads are kept at one: SAC's ops
    are a serial chain, so a second pool only competes for the same two cores.

    Give a process fewer threads when other busy processes share the cores (the
    embedded system's services, parallel runs): torch's OpenMP threads meet at a
    barrier after every op, and a thread waiting for a core stalls the others. On
    this 2-core machine, loaded with other runs, 2 threads made SAC updates 10-25x
    slower than 1 (docs/performance.md)::

        configure_torch()      # every core this process may use
        configure_torch(1)     # one of several busy processes

    It also flushes denormal floats to zero. DDPG-LfD's weights and gradients drift
    into the denormal range, where the CPU's float units slow down many times: a
    3000-step DDPG-LfD run was 1.7x slower with them kept,
    and the gap grew as they piled up (docs/performance.md). SAC's runs never got
    there, and give the same losses either way.
    """
    global _configured
    wanted = threads or threads_from_environment() or usable_cores()
    torch.set_num_threads(wanted)
    torch.set_flush_denormal(True)
    if not _configured:
        # Raises if already set, or once work has run in this process: keep what is there.
        with contextlib.suppress(RuntimeError):
            torch.set_num_interop_threads(1)
        _configured = True
    return torch.get_num_threads()


def torch_threads(role: str) -> int:
    """Torch threads for a process of ``role`` to start with: ``$EARLY_TORCH_THREADS`` if
    set, else half the cores for a learner (inline or the service) and one for anything
    else. A learner then chooses its count while it runs unless the variable is set
    (:func:`tunes_threads`).

    The learner's update is the one piece of torch work big enough to split, and even
    it gains little from a second core's thread on a small machine: on two cores one
    thread ran inline runs 1.1-2.6x as fast as two sleeping threads alone and 0.95-1.4x
    beside a busy process (docs/performance.md). An actor's single-row actions never split;
    with more threads it would keep OpenMP threads waking after each of those short
    loops, on the cores the learner trains on. On two cores, two threads for every
    service made the embedded run 1.6-1.7x slower than two for the learner alone::

        torch_threads("learner")   # 4 on an 8-core machine, 1 on 2 cores
        torch_threads("actor")     # 1
    """
    chosen = threads_from_environment()
    return default_threads(role) if chosen is None else chosen


def tunes_threads(role: str, compiled: bool = False) -> bool:
    """Whether a process of ``role`` chooses its thread count while it runs
    (:mod:`early.thread_tuner`): a learner, unless ``$EARLY_TORCH_THREADS`` fixes the count,
    its update is compiled (inductor fixes the count in the code it generates) or it has
    one core."""
    fixed = threads_from_environment() is not None or compiled
    return role == "learner" and not fixed and usable_cores() > 1


def default_threads(role: str) -> int:
    """:func:`torch_threads` when ``$EARLY_TORCH_THREADS`` is not set."""
    return max(1, usable_cores() // 2) if role == "learner" else 1


def threads_from_environment() -> int | None:
    """``$EARLY_TORCH_THREADS`` as a thread count; ``None`` when it is unset, empty or 0
    (every core). ``ValueError`` naming it when it is not a whole number >= 0."""
    value = os.environ.get(THREADS_ENV, "").strip()
    try:
        threads = int(value or "0")
    except ValueError:
        threads = -1
    if threads < 0:
        raise ValueError(f"${THREADS_ENV} must be a whole number of threads, got {value!r}")
    return threads or None


def usable_cores() -> int:
    """The cores this process may run on (a taskset or container may allow fewer than exist)."""
    try:
        return len(os.sched_getaffinity(0)) or 1
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1
