"""The RRT* demonstrator worker: answers the broker's demo requests with planned episodes.

One process per worker (OMPL's seed and log level are process-wide). It listens on
``keys.demo_request(worker_id)``, plans one request at a time on its own thread (further
requests wait in line), and sends each demo with a :class:`~services.bus.ReliableSender`
until the learner acks it::

    run_rrt_worker(ServiceOptions(run="run-42", connect=["tcp/127.0.0.1:7447"]),
                   TrainConfig(task="nav-1", seed=0), worker_id="rrt-0")   # until SIGTERM

Its liveliness token ``alive/demonstrator/<worker_id>`` is declared only once the
request subscriber exists: the broker sends as soon as it sees the token, and a request
put before the subscriber would reach no one (the process's own ``alive/oracle/<id>``
token, from :class:`~services.service.ServiceRuntime`, comes up earlier).

A request for a query it has answered already (a broker resend that crossed the ack) is
answered again from a small cache; the learner stores by query id, so that is harmless.
A query it cannot plan is counted and logged, never acked: the broker's timeout sends it
elsewhere.
"""

from __future__ import annotations

import dataclasses
import logging
import threading
import time
from collections import OrderedDict, deque

from prometheus_client import CollectorRegistry, Counter, Histogram

from early.config import TrainConfig
from early.envs import load_task
from early.oracle import OracleError, RRTStarOracle
from services.bus import DeliveryFailed, declare_demonstrator
from services.messages import Demo, DemoRequest
from services.roles import PLANNER
from services.service import ServiceOptions, ServiceRuntime

log = logging.getLogger(__name__)

PLANNING_BUCKETS = (0.005, 0.01, 0.02, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 5, 10, 30)


class RequestInbox:
    """Requests waiting for the worker thread, at most one per query id.

    A copy of a request that is queued or being answered is dropped: the answer in
    progress settles it (its sender resends until acked).
    """

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._queue: deque[DemoRequest] = deque()
        self._open: set[str] = set()  # queued or in progress

    def put(self, request: DemoRequest) -> bool:
        with self._cond:
            if request.query_id in self._open:
                return False
            self._open.add(request.query_id)
            self._queue.append(request)
            self._cond.notify()
            return True

    def get(self, timeout: float) -> DemoRequest | None:
        with self._cond:
            if not self._cond.wait_for(lambda: bool(self._queue), timeout):
                return None
            return self._queue.popleft()

    def done(self, query_id: str) -> None:
        with self._cond:
            self._open.discard(query_id)

    def __len__(self) -> int:
        with self._cond:
            return len(self._queue)


class AnswerCache:
    """The last ``size`` demos sent, by query id."""

    def __init__(self, size: int = 32):
        self.size = size
        self._demos: OrderedDict[str, Demo] = OrderedDict()

    def get(self, query_id: str) -> Demo | None:
        demo = self._demos.get(query_id)
        if demo is not None:
            self._demos.move_to_end(query_id)
        return demo

    def put(self, demo: Demo) -> None:
        self._demos[demo.query_id] = demo
        self._demos.move_to_end(demo.query_id)
        while len(self._demos) > self.size:
            self._demos.popitem(last=False)


class OracleMetrics:
    """The worker's Prometheus metrics, on the service's own registry."""

    def __init__(self, registry: CollectorRegistry):
        self.requests = Counter(
            "early_oracle_requests", "Valid demo requests received (copies too)", registry=registry
        )
        self.demos_sent = Counter(
            "early_oracle_demos_sent",
            "Demos sent and acknowledged by the learner",
            registry=registry,
        )
        self.planning = Histogram(
            "early_oracle_planning_seconds",
            "Seconds to plan one demo",
            buckets=PLANNING_BUCKETS,
            registry=registry,
        )
        self.failures = Counter(
            "early_oracle_failures", "Requests the planner could not answer", registry=registry
        )
        self.cached = Counter(
            "early_oracle_cached_answers",
            "Requests answered again from the cache (resends that crossed an ack)",
            registry=registry,
        )
        self.resent = Counter(
            "early_oracle_demo_resends",
            "Demo copies sent again for want of an ack",
            registry=registry,
        )
        self.refused = Counter(
            "early_oracle_demos_refused",
            "Demos the learner acked with stored=False",
            registry=registry,
        )


class RRTWorker:
    """Plans and delivers demos; :meth:`serve` is its thread, :meth:`on_request` its inbox."""

    def __init__(
        self,
        runtime: ServiceRuntime,
        config: TrainConfig,
        worker_id: str,
        min_seconds: float = 0.0,
        ack_timeout: float = 2.0,
    ):
        assert runtime.session is not None
        self.runtime = runtime
        self.worker_id = worker_id
        self.min_seconds = min_seconds
        self.task = load_task(config.task)
        # The trainer's seeding, so a demo is the same whichever process plans it.
        self.oracle = RRTStarOracle(self.task, dataclasses.replace(config.oracle, seed=config.seed))
        self.metrics = OracleMetrics(runtime.registry)
        self.inbox = RequestInbox()
        self.cache = AnswerCache()
        keys = runtime.keys
        self.sender = runtime.reliable_sender(
            keys.demo_answer,
            keys.demo_ack,
            ack_timeout=ack_timeout,
            attempts=None,  # until acked or stopping: a demo is never dropped here
        )

    def on_request(self, request: DemoRequest) -> None:
        """Called on zenoh's thread: count and queue, nothing more."""
        self.metrics.requests.inc()
        if not self.inbox.put(request):
            log.info(
                "%s: already on %s (attempt %d)", self.worker_id, request.query_id, request.attempt
            )

    def serve(self) -> None:
        stopping = self.runtime.stopping
        while not stopping.is_set():
            request = self.inbox.get(timeout=0.1)
            if request is None:
                continue
            try:
                self.handle(request)
            except Exception:  # keep serving whatever one request does
                self.metrics.failures.inc()
                log.exception("%s: request %s failed", self.worker_id, request.query_id)
            finally:
                self.inbox.done(request.query_id)

    def handle(self, request: DemoRequest) -> None:
        demo = self.cache.get(request.query_id)
        if demo is not None:
            self.metrics.cached.inc()
            log.info("%s: %s answered already; sending it again", self.worker_id, request.query_id)
        else:
            demo = self.plan(request)
        if demo is not None and not self.runtime.stopping.is_set():
            self.deliver(demo)

    def plan(self, request: DemoRequest) -> Demo | None:
        """The demo for ``request``, held until ``min_seconds``; ``None`` if none can be made."""
        started = time.monotonic()
        try:
            trajectory = self.oracle.demonstrate(request.feature)
        except (OracleError, ValueError) as err:  # ValueError: not a valid start of the task
            self.metrics.failures.inc()
            log.warning("%s: no demo for %s: %s", self.worker_id, request.query_id, err)
            return None
        planning = time.monotonic() - started
        self.metrics.planning.observe(planning)
        hold = self.min_seconds - (time.monotonic() - started)
        if hold > 0 and self.runtime.stopping.wait(hold):
            return None  # stopping: the broker sees our token go and asks someone else
        demo = Demo.from_trajectory(
            request.query_id,
            self.worker_id,
            trajectory,
            meta={
                "planning_seconds": planning,
                "request_attempt": request.attempt,
                "planner": "rrt*",
            },
        )
        self.cache.put(demo)
        return demo

    def deliver(self, demo: Demo) -> None:
        try:
            delivery = self.sender.send(demo)
        except DeliveryFailed:  # cancelled: we are stopping
            return
        self.metrics.resent.inc(delivery.attempts - 1)
        if delivery.ack.stored:
            self.metrics.demos_sent.inc()
            log.info(
                "%s: %s delivered (%d steps, %d cop%s)",
                self.worker_id,
                demo.query_id,
                len(demo.actions),
                delivery.attempts,
                "y" if delivery.attempts == 1 else "ies",
            )
        else:
            self.metrics.refused.inc()
            log.warning("%s: the learner refused the demo for %s", self.worker_id, demo.query_id)

    def stop(self, thread: threading.Thread, timeout: float = 10.0) -> None:
        """Wake a send waiting for an ack and wait for the thread to finish."""
        deadline = time.monotonic() + timeout
        while thread.is_alive() and time.monotonic() < deadline:
            self.sender.cancel()  # again and again: a send may start after a cancel
            thread.join(0.05)
        self.sender.close()


def run_rrt_worker(
    options: ServiceOptions,
    config: TrainConfig,
    worker_id: str,
    min_seconds: float = 0.0,
    *,
    ack_timeout: float = 2.0,
) -> None:
    """Serve demo requests addressed to ``worker_id`` until SIGTERM or SIGINT."""
    with ServiceRuntime(options, role="oracle", ident=worker_id) as runtime:
        assert runtime.session is not None
        worker = RRTWorker(runtime, config, worker_id, min_seconds, ack_timeout)
        requests = runtime.subscribe(
            runtime.keys.demo_request(worker_id), DemoRequest, worker.on_request
        )
        thread = threading.Thread(target=worker.serve, name=f"oracle-{worker_id}", daemon=True)
        thread.start()
        token = declare_demonstrator(runtime.session, runtime.keys, PLANNER, worker_id)
        log.info("%s serving requests on %s", worker_id, runtime.keys.demo_request(worker_id))
        while not runtime.stopping.wait(0.2):  # a timed wait lets the signal handler run
            pass
        token.undeclare()
        worker.stop(thread)
        requests.undeclare()
