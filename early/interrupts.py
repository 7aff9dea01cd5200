"""A SIGTERM that stops a run the way Ctrl-C does.

Python's default SIGTERM ends the process at once: no ``finally`` runs, so an
``early train`` killed by ``kill``, a batch scheduler's cancel or its time limit
would leave its services running and its summary unwritten. Inside this block a
SIGTERM raises :class:`KeyboardInterrupt` instead, so it takes Ctrl-C's path (the
services stopped, an "interrupted" summary written)::

    with sigterm_as_interrupt():
        summary = run_training(config, run_dir)
"""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Iterator
from types import FrameType


def _raise_interrupt(signum: int, frame: FrameType | None) -> None:
    raise KeyboardInterrupt


@contextlib.contextmanager
def sigterm_as_interrupt() -> Iterator[None]:
    """SIGTERM raises ``KeyboardInterrupt`` within the block; the handler before it comes
    back after. Off the main thread, where Python cannot set handlers, it changes nothing."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGTERM, _raise_interrupt)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)
