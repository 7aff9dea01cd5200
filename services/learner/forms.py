"""People's NASA-TLX forms, and the teaching sessions still open that may send one.

A teaching station holds an ``alive/teacher/<id>`` token while its session is open; at
the session's end the person rates it and the station sends a :class:`TaskLoad`, which
:class:`TaskLoadForms` writes to ``task_load.csv`` once (by its id) and acks every copy
of, like a demo. A completed run waits for the forms of sessions still open, so a person
can rate the session once training is over::

    forms = TaskLoadForms(learner, acks=task_load_acks)
    forms.subscribe(runtime)                           # forms and teacher tokens
    ...                                                # training; zenoh calls on_task_load
    forms.wait(seconds=120.0, stopping=runtime.stopping, tick=progress.publish_if_due)
    forms.close()
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from typing import Any

from early.learner import Learner
from services.bus import Publisher, watch_alive
from services.messages import TLX_SCALES, DemoAck, TaskLoad
from services.roles import TEACHER
from services.service import ServiceRuntime

log = logging.getLogger(__name__)

WAIT_TICK = 0.1  # seconds between two looks at the open sessions while waiting for forms


class TaskLoadForms:
    """The forms stored, and the stations whose session is open (no form from them yet)."""

    def __init__(self, learner: Learner, acks: Publisher):
        self.learner = learner
        self.acks = acks
        self._lock = threading.Lock()  # the two sets and task_load.csv
        self.teachers: set[str] = set()
        self.forms: set[str] = set()  # ids of the forms stored
        self.subscriptions: list[Any] = []

    def subscribe(self, runtime: ServiceRuntime) -> None:
        """Declare the forms' subscription and the watch on teachers' tokens."""
        assert runtime.session is not None
        self.subscriptions = [
            runtime.subscribe(runtime.keys.task_load, TaskLoad, self.on_task_load),
            watch_alive(runtime.session, runtime.keys, self.on_teacher, role=TEACHER),
        ]

    def close(self) -> None:
        for subscription in self.subscriptions:
            subscription.undeclare()

    # ------------------------------------------------------------------ zenoh's threads

    def on_teacher(self, role: str, ident: str, alive: bool) -> None:
        with self._lock:
            if alive:
                self.teachers.add(ident)
            else:
                self.teachers.discard(ident)

    def on_task_load(self, form: TaskLoad) -> None:
        """Write the form once (by its id), then ack every copy."""
        with self._lock:
            if form.query_id not in self.forms:
                self.forms.add(form.query_id)
                row = {"station_id": form.station_id, "session_seconds": form.session_seconds}
                row["demos"] = form.demos
                for scale in TLX_SCALES:
                    row[scale] = getattr(form, scale)
                self.learner.add_task_load(row)
                log.info("NASA-TLX form %s from %s stored", form.query_id, form.station_id)
            self.teachers.discard(form.station_id)
        self.acks.send(DemoAck(query_id=form.query_id, stored=True, duplicate=False))

    # ------------------------------------------------------------------ the end of a run

    def open_sessions(self) -> list[str]:
        with self._lock:
            return sorted(self.teachers)

    def wait(self, seconds: float, stopping: threading.Event, tick: Callable[[], None]) -> None:
        """Wait up to ``seconds`` while teaching sessions are still open, calling ``tick``
        between looks (the service's status: stations show the form once steps are done)."""
        deadline = time.monotonic() + seconds
        logged = False
        while time.monotonic() < deadline and not stopping.is_set():
            open_sessions = self.open_sessions()
            if not open_sessions:
                return
            if not logged:
                log.info(
                    "training done; waiting up to %.0f s for the NASA-TLX forms of %s",
                    seconds,
                    ", ".join(open_sessions),
                )
                logged = True
            tick()
            time.sleep(WAIT_TICK)
