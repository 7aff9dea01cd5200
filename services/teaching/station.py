"""The teaching station: a person in a browser as one of the run's demonstrators.

It joins the bus like the RRT* worker (requests on ``keys.demo_request(station_id)``,
demos on ``keys.demo_answer`` resent until acked), but a person is there only while the
page is open, so its ``alive/demonstrator/<station_id>`` token is declared only then::

    station = TeachingStation(runtime, TrainConfig(task="nav-1"), "human-0", token="s3cret")
    app = create_app(station)          # services.teaching.app: the page and its websocket
    uvicorn.run(app, port=8765)        # run_station does all of this, and prints the URL

Everything the station knows lives on the web server's event loop: zenoh's threads only
hand their messages over with ``call_soon_threadsafe``, and a blocking send (a demo
waiting for its ack) runs on a worker thread.

A page that goes away (tab closed, network gone) gives its request back with a
:class:`~services.messages.DemoReturn` and the broker re-sends it, same query id; the
token stays up for ``grace`` seconds (a reload comes back to the same station) and is
then withdrawn. A demo already accepted is delivered whatever the page does.

Bus, besides requests and demos: the learner's acks (a query answered by someone else is
taken off the page), its status (the run's progress; a finished run asks for the form),
the broker's :class:`~services.messages.BrokerStatus` (the history the page draws) and
the NASA-TLX form out as a :class:`~services.messages.TaskLoad`. While a session is
open the station also shows ``alive/teacher/<station_id>``, so a finished learner waits
for its form.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Any, Protocol

import numpy as np
from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram

from early.config import TrainConfig
from early.envs import load_task
from early.methods import UPFRONT_METHODS
from services.bus import DeliveryFailed, ReliableSender, declare_alive, declare_demonstrator
from services.messages import (
    TLX_SCALES,
    BrokerStatus,
    Demo,
    DemoAck,
    DemoRequest,
    DemoReturn,
    LearnerStatus,
    TaskLoad,
)
from services.roles import PERSON, TEACHER
from services.service import ServiceRuntime
from services.teaching.protocol import BadClientMessage, parse_client_message
from services.teaching.session import Phase, TeachingSession

log = logging.getLogger(__name__)

SECONDS_BUCKETS = (2, 5, 10, 20, 30, 45, 60, 90, 120, 180, 300, 600, 1200)


class Page(Protocol):
    """What the station needs of a connected page (a FastAPI ``WebSocket`` has it)."""

    async def send_json(self, data: Any, mode: str = "text") -> None: ...

    async def close(self, code: int = 1000, reason: str | None = None) -> None: ...


class TeachingMetrics:
    """The station's Prometheus metrics, on the service's own registry."""

    def __init__(self, registry: CollectorRegistry):
        self.requests = Counter(
            "early_teaching_requests", "Demo requests received (copies too)", registry=registry
        )
        self.demos = Counter(
            "early_teaching_demos", "Demos a person gave that the learner stored", registry=registry
        )
        self.retries = Counter(
            "early_teaching_retries",
            "Episodes that collided or ran out of steps, by outcome",
            ["outcome"],
            registry=registry,
        )
        self.returns = Counter(
            "early_teaching_returns",
            "Requests given back to the broker unanswered, by why",
            ["reason"],
            registry=registry,
        )
        self.seconds = Histogram(
            "early_teaching_demo_seconds",
            "Seconds from a request appearing to its demo being accepted",
            buckets=SECONDS_BUCKETS,
            registry=registry,
        )
        self.pages = Gauge("early_teaching_pages", "Pages connected (0 or 1)", registry=registry)
        self.forbidden = Counter(
            "early_teaching_forbidden",
            "Page and websocket requests refused for a wrong or missing token",
            ["what"],
            registry=registry,
        )
        self.forms = Counter(
            "early_teaching_task_load_forms", "NASA-TLX forms stored", registry=registry
        )
        self.tick_lag = Histogram(
            "early_teaching_tick_lag_seconds",
            "How late each env step ran against the station's steady rate",
            buckets=(0.001, 0.005, 0.01, 0.02, 0.05, 0.1, 0.25, 0.5),
            registry=registry,
        )
        for outcome in ("collided", "timeout"):
            self.retries.labels(outcome)
        for reason in ("page_closed", "no_teacher", "session_ended"):
            self.returns.labels(reason)


class TeachingStation:
    """One station: the bus side, the :class:`TeachingSession` and the page connected to it."""

    def __init__(
        self,
        runtime: ServiceRuntime,
        config: TrainConfig,
        station_id: str,
        token: str,
        *,
        guided: bool | None = None,
        rate: float = 10.0,
        grace: float = 5.0,
        ack_timeout: float = 2.0,
        clock: Callable[[], float] = time.monotonic,
    ):
        if rate <= 0:
            raise ValueError(f"rate must be positive, got {rate}")
        self.runtime = runtime
        self.config = config
        self.station_id = station_id
        self.token = token
        self.task = load_task(config.task)
        self.guided = config.method not in UPFRONT_METHODS if guided is None else guided
        self.rate = rate
        self.grace = grace
        self.ack_timeout = ack_timeout
        self.clock = clock
        self.metrics = TeachingMetrics(runtime.registry)
        self.session = TeachingSession(self.task, self.guided, clock)
        self.inbox: deque[DemoRequest] = deque()
        self.page: Page | None = None
        self.delivering = False
        self.demos_given = 0
        self.human_seconds = 0.0  # on requests answered or given back, this session
        self.session_started: float | None = None
        self.session_over = False
        self.training_done = False
        self.forms_sent = 0
        self.run_status: dict[str, Any] = {}
        self.history: dict[str, Any] = {}
        self.loop: asyncio.AbstractEventLoop | None = None
        self._left_at: float | None = None  # when the last page went
        self._demonstrator: Any = None  # liveliness tokens, None when not declared
        self._teacher: Any = None
        self._subscriptions: list[Any] = []
        self._tasks: set[asyncio.Task[Any]] = set()
        self._senders: list[ReliableSender] = []
        self._returns: Any = None
        self._demo_sender: ReliableSender | None = None
        self._form_sender: ReliableSender | None = None
        self._stopping = threading.Event()

    # ----------------------------------------------------------------- lifecycle

    def start(self, loop: asyncio.AbstractEventLoop) -> None:
        """Subscribe and start the steady tick, on ``loop`` (the web server's)."""
        self.loop = loop
        keys = self.runtime.keys

        def handover(handler: Callable[[Any], None]) -> Callable[[Any], None]:
            def on_message(msg: Any) -> None:
                if not loop.is_closed():
                    loop.call_soon_threadsafe(handler, msg)

            return on_message

        runtime = self.runtime
        self._demo_sender = runtime.reliable_sender(
            keys.demo_answer, keys.demo_ack, self.ack_timeout, attempts=None
        )
        self._form_sender = runtime.reliable_sender(
            keys.task_load, keys.task_load_ack, self.ack_timeout, attempts=None
        )
        self._senders = [self._demo_sender, self._form_sender]
        self._returns = runtime.publisher(keys.demo_return, reliable=True)
        self._subscriptions = [
            runtime.subscribe(
                keys.demo_request(self.station_id), DemoRequest, handover(self._on_request)
            ),
            runtime.subscribe(keys.demo_ack, DemoAck, handover(self._on_ack)),
            runtime.subscribe(keys.status, LearnerStatus, handover(self._on_status)),
            runtime.subscribe(keys.broker_status, BrokerStatus, handover(self._on_history)),
        ]
        self._spawn(self._ticks())

    async def stop(self) -> None:
        """Give back what is held, withdraw the tokens, wake blocked sends, close the bus side."""
        self._stopping.set()
        self._give_back_all("no_teacher")
        self._set_demonstrator(False)
        self._set_teacher(False)
        for sender in self._senders:
            sender.cancel()
        for task in list(self._tasks):
            task.cancel()
        await asyncio.gather(*self._tasks, return_exceptions=True)
        for sub in self._subscriptions:
            sub.undeclare()
        for sender in self._senders:
            sender.close()
        if self._returns is not None:
            self._returns.close()

    def _spawn(self, coro: Any) -> None:
        task = asyncio.ensure_future(coro)
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    # ----------------------------------------------------------------- the bus (on the loop)

    def _on_request(self, request: DemoRequest) -> None:
        self.metrics.requests.inc()
        current = self.session.request
        if current is not None and current.query_id == request.query_id:
            return  # a resend of what the person is answering: the answer settles it
        if any(r.query_id == request.query_id for r in self.inbox):
            return
        if self.session_over or self.training_done:
            self._give_back(request.query_id, request.attempt, "session_ended")
            return
        if self.page is None and not self._within_grace():
            self._give_back(request.query_id, request.attempt, "no_teacher")
            return
        self.inbox.append(request)
        log.info("%s: request %s (attempt %d)", self.station_id, request.query_id, request.attempt)
        self._next_request()

    def _on_ack(self, ack: DemoAck) -> None:
        """A query answered by someone else (a planner in a mixed run) leaves the page."""
        if not ack.stored:
            return
        self.inbox = deque(r for r in self.inbox if r.query_id != ack.query_id)
        current = self.session.request
        if current is not None and current.query_id == ack.query_id and not self.sending:
            log.info("%s: %s was answered elsewhere", self.station_id, ack.query_id)
            self._account_time()
            self.session.drop()
            self._notice(f"{ack.query_id} was answered by another demonstrator")
            self._next_request()

    def _on_status(self, status: LearnerStatus) -> None:
        self.run_status = {
            "env_step": status.env_step,
            "total_steps": status.total_steps,
            "demos_used": status.demos_used,
            "budget": status.demo_budget,
            "success_rate": None if status.success_rate < 0 else status.success_rate,
            "training_done": status.done or status.env_step >= status.total_steps,
        }
        if self.run_status["training_done"] and not self.training_done:
            # The learner stores no more demos: nothing left to ask a person for.
            self.training_done = True
            log.info("%s: training is over; taking no more requests", self.station_id)
            self._give_back_all("session_ended")
            self._set_demonstrator(False)
        self._send({"type": "run", **self.run_status})

    def _on_history(self, status: BrokerStatus) -> None:
        self.history = {
            "starts": np.round(status.history[:, :2], 3).tolist(),
            "uncertainties": np.round(status.uncertainties, 4).tolist(),
            "threshold": None if status.threshold < 0 else status.threshold,
            "answered": status.answered,
            "pending": status.pending,
            "budget": status.budget,
        }
        self._send({"type": "history", **self.history})

    def _give_back(self, query_id: str, attempt: int, reason: str) -> None:
        assert self._returns is not None
        self.metrics.returns.labels(reason).inc()
        log.info("%s: giving %s back (%s)", self.station_id, query_id, reason)
        try:
            self._returns.send(
                DemoReturn(
                    query_id=query_id, worker_id=self.station_id, attempt=attempt, reason=reason
                )
            )
        except Exception:  # the broker's timeout still re-sends it
            log.exception("could not give %s back", query_id)

    def _give_back_all(self, reason: str) -> None:
        """Every request held and not accepted goes back to the broker."""
        if self.session.request is not None and not self.sending:
            self._account_time()
            request = self.session.drop()
            assert request is not None
            self._give_back(request.query_id, request.attempt, reason)
        while self.inbox:
            request = self.inbox.popleft()
            self._give_back(request.query_id, request.attempt, reason)

    def _set_demonstrator(self, up: bool) -> None:
        if up and self._demonstrator is None:
            assert self.runtime.session is not None
            self._demonstrator = declare_demonstrator(
                self.runtime.session, self.runtime.keys, PERSON, self.station_id
            )
            log.info("%s: a person is here; taking requests", self.station_id)
        elif not up and self._demonstrator is not None:
            self._demonstrator.undeclare()
            self._demonstrator = None
            log.info("%s: nobody here; not taking requests", self.station_id)

    def _set_teacher(self, up: bool) -> None:
        if up and self._teacher is None:
            assert self.runtime.session is not None
            self._teacher = declare_alive(
                self.runtime.session, self.runtime.keys, TEACHER, self.station_id
            )
        elif not up and self._teacher is not None:
            self._teacher.undeclare()
            self._teacher = None

    # ----------------------------------------------------------------- the page

    async def attach(self, page: Page) -> None:
        """A page with the right token connected: it takes over from any earlier one."""
        old, self.page = self.page, page
        self._left_at = None
        self.metrics.pages.set(1)
        if old is not None:
            with contextlib.suppress(Exception):  # it may be half closed already
                await old.close(code=4000, reason="the station was opened in another tab")
            self.session.restart()  # the old tab's held keys must not drive the new one
        if self.session_started is None and not self.session_over:
            self.session_started = self.clock()
        if not self.session_over:
            self._set_teacher(True)
            if not self.training_done:
                self._set_demonstrator(True)
        await page.send_json(self.hello())
        self._next_request()
        self._push_state()

    def detach(self, page: Page) -> None:
        """The page went (closed, reloaded, network gone): give its request back."""
        if page is not self.page:
            return  # an old page taken over by a newer one
        self.page = None
        self._left_at = self.clock()
        self.metrics.pages.set(0)
        self._give_back_all("page_closed")
        if self.grace <= 0:
            self._set_demonstrator(False)

    @property
    def sending(self) -> bool:
        """An accepted demo is on its way (or about to be): it is delivered, never returned."""
        return self.delivering or self.session.phase == Phase.ACCEPTED

    def _within_grace(self) -> bool:
        return self._left_at is not None and self.clock() - self._left_at < self.grace

    def hello(self) -> dict[str, Any]:
        """The first message to a page: the map, the mode and the counters."""
        task = self.task
        return {
            "type": "hello",
            "station_id": self.station_id,
            "guided": self.guided,
            "rate": self.rate,
            "task": {
                "name": task.name,
                "size": list(task.size),
                "walls": [[list(a), list(b)] for a, b in task.walls],
                "goal_radius": task.goal_radius,
                "max_steps": task.max_steps,
                "start": {
                    "x": [task.start.x.lo, task.start.x.hi],
                    "y": [task.start.y.lo, task.start.y.hi],
                },
                "goal": {
                    "x": [task.goal.x.lo, task.goal.x.hi],
                    "y": [task.goal.y.lo, task.goal.y.hi],
                },
            },
            "budget": self.config.demo_budget,
            "run": self.run_status,
            "history": self.history,
            "session_over": self.session_over,
        }

    async def on_client_text(self, page: Page, text: str | bytes) -> None:
        """One message from the page: checked, acted on, or refused with an error reply."""
        try:
            message = parse_client_message(text)
        except BadClientMessage as err:
            self.runtime.rejected.reject("websocket", err.reason, err.detail, "page")
            await page.send_json({"type": "error", "error": str(err)})
            return
        if page is not self.page:
            return
        kind = message["type"]
        if kind == "input":
            self.session.set_input(message["x"], message["y"])
        elif kind == "retry":
            if not self.session.retry():
                await page.send_json({"type": "error", "error": "nothing to retry"})
        elif kind == "start":
            reason = self.session.choose_start(message["x"], message["y"])
            if reason is not None:
                await page.send_json({"type": "error", "error": reason})
        elif kind == "tlx":
            await self._end_session(page, message)
        elif kind == "new_session":
            self._new_session()
        elif kind == "ping":
            await page.send_json({"type": "pong"})
        self._push_state()

    def _notice(self, text: str) -> None:
        self._send({"type": "notice", "text": text})

    def _send(self, data: dict[str, Any]) -> None:
        if self.page is not None and self.loop is not None:
            self._spawn(self._send_now(self.page, data))

    async def _send_now(self, page: Page, data: dict[str, Any]) -> None:
        with contextlib.suppress(Exception):  # a page closing under us: detach() does the rest
            await page.send_json(data)

    def counters(self) -> dict[str, Any]:
        current = self.session.seconds()  # joins human_seconds when the request is settled
        started = self.session_started
        return {
            "demos_given": self.demos_given,
            "budget": self.config.demo_budget,
            "human_seconds": self.human_seconds + current,
            "session_seconds": 0.0 if started is None else self.clock() - started,
            "queued": len(self.inbox),
            "delivering": self.delivering,
            "session_over": self.session_over,
        }

    def _push_state(self) -> None:
        self._send({"type": "state", **self.session.view(), **self.counters()})

    # ----------------------------------------------------------------- stepping

    async def _ticks(self) -> None:
        period = 1.0 / self.rate
        next_at = time.monotonic()
        while not self._stopping.is_set():
            next_at += period
            delay = next_at - time.monotonic()
            if delay > 0:
                await asyncio.sleep(delay)
            else:
                self.metrics.tick_lag.observe(-delay)
                if -delay > period:  # far behind (a stalled machine): do not catch up in a burst
                    next_at = time.monotonic()
            try:
                self._tick()
            except Exception:  # one bad step must not stop the station
                log.exception("%s: tick failed", self.station_id)

    def _tick(self) -> None:
        driving = self.session.phase == Phase.DRIVING
        outcome = self.session.tick()
        if outcome in ("collided", "timeout"):
            self.metrics.retries.labels(outcome).inc()
        elif outcome == "reached":
            self._spawn(self._deliver())
        if self.page is None and self._left_at is not None and not self._within_grace():
            self._left_at = None
            self._set_demonstrator(False)
            self._give_back_all("no_teacher")
        if driving or outcome is not None or self.page is not None:
            self._push_state()

    async def _deliver(self) -> None:
        """Send the accepted demo until the learner acks it; then the next request."""
        trajectory, meta = self.session.demo()
        request = self.session.request
        assert request is not None and self._demo_sender is not None
        self.delivering = True
        demo = Demo.from_trajectory(request.query_id, self.station_id, trajectory, meta)
        seconds = float(meta["human_seconds"])
        try:
            delivery = await asyncio.to_thread(self._demo_sender.send, demo)
        except DeliveryFailed:
            return  # stopping
        finally:
            self.delivering = False
        if delivery.ack.stored:
            self.demos_given += 1
            self.human_seconds += seconds
            self.metrics.demos.inc()
            self.metrics.seconds.observe(seconds)
            log.info(
                "%s: %s delivered (%d steps, %.1f s, %s retries)",
                self.station_id,
                request.query_id,
                trajectory.length,
                seconds,
                meta["human_retries"],
            )
            self._notice(f"Demo {request.query_id} stored: {seconds:.1f} s")
        else:
            log.warning("%s: the learner refused %s", self.station_id, request.query_id)
        if self.session.request is not None and self.session.request.query_id == request.query_id:
            self.session.drop()
        self._next_request()
        self._push_state()

    def _next_request(self) -> None:
        if self.session.request is not None or self.delivering or self.session_over:
            return
        if self.page is None or not self.inbox:
            return
        request = self.inbox.popleft()
        self.session.offer(request.query_id, request.feature, request.attempt)
        self._push_state()

    def _account_time(self) -> None:
        """The current request's time joins the session's human time (it was spent)."""
        self.human_seconds += self.session.seconds()

    # ----------------------------------------------------------------- the session's end

    async def _end_session(self, page: Page, scales: dict[str, Any]) -> None:
        if self.session_over:
            await page.send_json({"type": "error", "error": "this session's form was sent"})
            return
        assert self._form_sender is not None
        self._give_back_all("session_ended")
        self._set_demonstrator(False)
        self.session_over = True
        started = self.session_started if self.session_started is not None else self.clock()
        self.forms_sent += 1
        form = TaskLoad(
            query_id=f"tlx-{self.station_id}-{self.forms_sent}",
            station_id=self.station_id,
            session_seconds=self.clock() - started,
            demos=self.demos_given,
            **{scale: int(scales[scale]) for scale in TLX_SCALES},
        )
        self._spawn(self._send_form(form))

    async def _send_form(self, form: TaskLoad) -> None:
        assert self._form_sender is not None
        try:
            await asyncio.to_thread(self._form_sender.send, form)
        except DeliveryFailed:
            return
        self.metrics.forms.inc()
        log.info("%s: NASA-TLX form %s stored", self.station_id, form.query_id)
        self._set_teacher(False)
        self._send({"type": "thanks", "session_seconds": form.session_seconds})

    def _new_session(self) -> None:
        if not self.session_over:
            return
        self.session_over = False
        self.demos_given, self.human_seconds = 0, 0.0
        self.session_started = self.clock()
        self._set_teacher(True)
        if not self.training_done:
            self._set_demonstrator(True)
