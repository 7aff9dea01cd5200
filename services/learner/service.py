"""The learner service: :class:`early.learner.Learner` fed by actors and demonstrators over zenoh.

It trains exactly as the inline loop does, one SAC update per env step (times
``utd``) once the agent buffer holds a batch, only on episodes that arrive as
:class:`TransitionBatch` es rather than one step at a time::

    summary = run_learner(ServiceOptions(run="run-42", connect=["tcp/127.0.0.1:7447"]),
                          TrainConfig(method="sac", steps=100_000), Path("runs/run-42"))

:class:`LearnerService` is a composition of parts with one job each:

- :class:`~services.learner.intake.Intake` takes in, on zenoh's threads, what actors
  and demonstrators send: it stores and acks a demo at once (so an ack never waits for
  a long evaluation) and queues typed events (:mod:`services.learner.events`) for the
  main loop, which alone touches the replay buffer and SAC;
- :class:`~services.learner.arrivals.Arrivals` is flow control's main-loop side: the
  batches waiting to be learned from and each actor's credit
  (:mod:`services.learner.flow`);
- :class:`~services.learner.training.Trainer` puts batches and demos into the replay
  and runs the updates owed for them, and checkpoints;
  :class:`~services.learner.versions.WeightVersions` numbers and publishes the weights;
- :class:`~services.learner.forms.TaskLoadForms` stores people's NASA-TLX forms and
  follows the teaching sessions still open;
- :class:`~services.learner.progress.ProgressReport` publishes the learner's status.

The main loop, in the order the inline loop does things: take the next episode,
train until the updates owed for it are done, then evaluate if an ``eval_every``
mark was passed; stop once ``config.steps`` env steps have arrived and been
trained on. With ``train_ahead`` the learner does not sit idle while an actor
takes the step it was just granted: it runs that step's update before the step
arrives, on the buffer without it. Between chunks of updates it serves the bus:
credit, the policy every ``publish_every`` updates, the critics once an episode's
last batch is trained on (its actor scores the episode with them) and status a few
times a second.

People. A demo from a teaching station carries the person's time in its meta, which
:meth:`Learner.store_demo` also writes to ``human_demos.csv``. A completed run waits up
to ``task_load_wait`` seconds for the NASA-TLX forms of stations whose session is still
open, so a person can rate the session once training is over.
"""

from __future__ import annotations

import json
import logging
import math
import time
from pathlib import Path
from typing import Any, assert_never

from early.config import TrainConfig
from early.learner import Learner
from early.methods import upfront_demo_count
from early.run_dir import RunDirectory
from services.bus import Publisher
from services.learner.arrivals import Arrivals
from services.learner.events import (
    ActorLiveness,
    BatchArrived,
    DemoStored,
    EpisodeReported,
    LearnerEvent,
)
from services.learner.flow import (
    DEFAULT_PUBLISH_EVERY,
    DEFAULT_TRAIN_AHEAD,
    DEFAULT_WINDOW,
    FlowControl,
)
from services.learner.forms import TaskLoadForms
from services.learner.intake import Intake
from services.learner.metrics import LearnerMetrics
from services.learner.progress import ProgressReport
from services.learner.training import Trainer
from services.learner.versions import WeightVersions
from services.query_broker.broker import STATE_FILE as BROKER_STATE_FILE
from services.service import ServiceOptions, ServiceRuntime

log = logging.getLogger(__name__)

WEIGHTS_RETRY_EVERY = 1.0  # seconds between re-sends of weights to actors that have none
TRAIN_SLICE = 0.05  # seconds of updates between two looks at the bus
IDLE_WAIT = 0.05  # seconds to wait for an event when there is nothing to train on


class LearnerService:
    """One run's learner: its parts (see the module doc) around a :class:`Learner`."""

    def __init__(
        self,
        runtime: ServiceRuntime,
        learner: Learner,
        utd: float,
        publish_every: int,
        window: int,
        task_load_wait: float = 0.0,
        train_ahead: int = DEFAULT_TRAIN_AHEAD,
        incarnation: int = 0,
        issued: set[str] | None = None,
    ):
        self.runtime = runtime
        self.task_load_wait = task_load_wait
        self.learner = learner
        self.config = learner.config
        self.metrics = LearnerMetrics(runtime.registry)
        self.metrics.demos.inc(learner.demos_used)  # reloaded from the demo store
        self._next_weights_retry = 0.0

        keys = runtime.keys
        weights_out = runtime.publisher(keys.weights, reliable=True)
        status_out = runtime.publisher(keys.status, reliable=True)
        acks_out = runtime.publisher(keys.demo_ack, reliable=True)
        task_load_acks = runtime.publisher(keys.task_load_ack, reliable=True)

        def open_credit(actor_id: str) -> Publisher:
            return runtime.publisher(keys.credit(actor_id), reliable=True)

        self.versions = WeightVersions(learner, weights_out, self.metrics, incarnation)
        self.trainer = Trainer(
            learner, self.versions, self.metrics, utd, publish_every, train_ahead
        )
        # A resumed learner grants only the steps the run still lacks.
        flow = FlowControl(self.config.steps - learner.env_steps, window)
        self.arrivals = Arrivals(flow, self.metrics, open_credit)
        self.intake = Intake(learner, self.metrics, acks_out, runtime.rejected, issued or ())
        self.forms = TaskLoadForms(learner, task_load_acks)
        self.progress = ProgressReport(learner, status_out, self.intake)
        self.intake.subscribe(runtime)
        # Kept past finish(): a person rates the session once the run is over.
        self.forms.subscribe(runtime)

    # ------------------------------------------------------------------ the main loop

    def run(self) -> dict[str, Any]:
        self.versions.publish()  # version 0: actors start with it
        status = "completed"
        while True:
            if self.runtime.stopping.is_set():
                status = "interrupted"
                break
            self.handle_events(wait=0.0)
            if self.trainer.owed() > 0:
                self.serve_bus()
                self.trainer.train(TRAIN_SLICE)
                continue
            # The batch's updates are done: the credit they earn goes out now, before
            # any wait below (an actor held to a small window waits for exactly this).
            self.finish_batch()
            self.serve_bus()
            if self.learner.maybe_evaluate() is not None:
                self.on_evaluated()
            if self.trainer.schedule.due(self.learner.env_steps):
                self.trainer.save_checkpoint()
            if self.learner.env_steps >= self.config.steps:
                break
            if self.arrivals.queue:
                self.trainer.learn_from(self.arrivals.next())
            elif self.owed_ahead() > 0:
                self.trainer.train(TRAIN_SLICE, ahead=self.arrivals.flow.outstanding)
            else:
                self.handle_events(wait=IDLE_WAIT)
        return self.finish(status)

    def owed_ahead(self) -> int:
        """Updates to run before their steps arrive: only while no batch waits."""
        if not self.arrivals.idle:
            return 0
        return self.trainer.owed_ahead(self.arrivals.flow.outstanding)

    def finish_batch(self) -> None:
        """The current batch's updates are done; if it ended an episode its actor gets the
        critics to score that episode with (before the credit that says so, which
        :meth:`serve_bus` sends next)."""
        trained = self.arrivals.finish()
        if trained is not None:
            self.arrivals.score_with(trained.actor_id, self.versions.publish_critics())

    def handle_events(self, wait: float) -> None:
        """Everything the intake queued; wait up to ``wait`` seconds for the first."""
        for event in self.intake.events(wait):
            self.handle(event)

    def handle(self, event: LearnerEvent) -> None:
        match event:
            case BatchArrived(batch):
                self.arrivals.arrived(batch)
            case EpisodeReported(summary, at):
                self.arrivals.reported(summary, at)
            case DemoStored(trajectory):
                self.trainer.learn_demo(trajectory)
            case ActorLiveness(ident, True):
                if self.arrivals.join(ident):
                    log.info("actor %s joined", ident)
                    self._next_weights_retry = 0.0  # it needs weights now
            case ActorLiveness(ident, False):
                log.info("actor %s left", ident)
                self.arrivals.leave(ident)
            case _:
                assert_never(event)

    # ------------------------------------------------------------------ the bus

    def serve_bus(self) -> None:
        now = time.monotonic()
        queued = self.arrivals.queued_steps()
        self.metrics.backlog.set(
            max(0, self.trainer.owed()) + math.floor(self.trainer.utd * queued)
        )
        self.metrics.consumed.set(self.learner.env_steps - self.arrivals.current_steps())
        self.metrics.agent_size.set(len(self.learner.replay.agent))
        self.metrics.demo_size.set(len(self.learner.replay.demo))
        self.metrics.actors.set(len(self.arrivals.flow.accounts))
        hold = self.learner.demos_used < upfront_demo_count(self.config)
        self.arrivals.send_credit(self.learner.env_steps, now, hold=hold)
        if now >= self._next_weights_retry:
            self._next_weights_retry = now + WEIGHTS_RETRY_EVERY
            if self.arrivals.waiting_for_weights():
                self.versions.publish(republish=True)
        self.progress.publish_if_due()

    def on_evaluated(self) -> None:
        rate = self.learner.last_success_rate
        log.info(
            "env step %d: success rate %.3f, %d updates, %d demos",
            self.learner.env_steps,
            rate,
            self.learner.sac.updates,
            self.learner.demos_used,
        )
        self.metrics.success_rate.set(math.nan if rate is None else rate)
        self.progress.publish()

    def finish(self, status: str) -> dict[str, Any]:
        """Stop taking demos, write the run's files, then tell everyone: final weights, done."""
        self.intake.close()
        if not self.trainer.checkpoint_is_current():
            self.trainer.save_checkpoint()
        absent = self.intake.demonstrators_absent_total(time.monotonic())
        # A run that ends short of its demos says whether it had anyone to ask.
        summary = self.learner.finish(status, {"no_demonstrator_seconds": round(absent, 1)})
        if status == "completed" and self.task_load_wait > 0:
            self.forms.wait(
                self.task_load_wait, self.runtime.stopping, self.progress.publish_if_due
            )
        self.forms.close()
        self.versions.publish()
        self.progress.publish(done=True)
        log.info(
            "run %s: %d env steps, %d updates, final success rate %s; "
            "%d transition batches lost, %d resent copies dropped",
            status,
            summary["env_steps"],
            summary["updates"],
            summary["final_success_rate"],
            self.arrivals.flow.lost_batches,
            self.arrivals.flow.duplicates,
        )
        return summary


INCARNATION_FILE = "learner.json"  # in the run directory: how often its learner started


def issued_queries(run_dir: Path) -> set[str]:
    """The query ids of the broker's snapshot in ``run_dir`` (an embedded run shares it),
    so a restarted learner knows the queries asked before it started."""
    path = Path(run_dir) / BROKER_STATE_FILE
    try:
        state = json.loads(path.read_text())
    except (OSError, ValueError):
        return set()
    entries = [*state.get("pending", []), *state.get("answered", [])]
    return {str(entry["query_id"]) for entry in entries if "query_id" in entry}


def next_incarnation(run_dir: Path) -> int:
    """This start of the run's learner: 0 the first time, one more at each restart."""
    path = Path(run_dir) / INCARNATION_FILE
    starts = json.loads(path.read_text())["starts"] if path.is_file() else 0
    Path(run_dir).mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps({"starts": starts + 1}) + "\n")
    tmp.replace(path)
    return starts


def check_learner_options(
    utd: float, publish_every: int, window: int, train_ahead: int = 0
) -> None:
    """``ValueError`` unless the learner's options can work."""
    if utd <= 0:
        raise ValueError(f"utd must be positive, got {utd}")
    if publish_every < 1:
        raise ValueError(f"publish_every must be at least 1, got {publish_every}")
    if window < 1:
        raise ValueError(f"window must be at least one env step, got {window}")
    if train_ahead < 0:
        raise ValueError(f"train_ahead must be 0 or more updates, got {train_ahead}")


def run_learner(
    options: ServiceOptions,
    config: TrainConfig,
    run_dir: Path,
    *,
    utd: float = 1.0,
    publish_every: int = DEFAULT_PUBLISH_EVERY,
    window: int = DEFAULT_WINDOW,
    task_load_wait: float = 0.0,
    train_ahead: int = DEFAULT_TRAIN_AHEAD,
    resume: bool = False,
) -> dict[str, Any]:
    """Serve one run's learner until ``config.steps`` env steps are learned from; the summary.

    ``utd`` is updates per env step; ``publish_every`` is updates between weights;
    ``window`` is how many env steps an actor may run ahead of what was trained on;
    ``train_ahead`` is how many updates the learner may run for steps granted and
    not yet arrived; ``resume`` goes on from the run directory's ``checkpoint.pt``
    (from the first step, with every stored demo, if there is none yet).
    """
    check_learner_options(utd, publish_every, window, train_ahead)
    incarnation = next_incarnation(run_dir)
    with ServiceRuntime(options, role="learner", ident="0") as runtime:
        learner = Learner(config, RunDirectory(run_dir), mode="distributed", resume=resume)
        service = LearnerService(
            runtime,
            learner,
            utd,
            publish_every,
            window,
            task_load_wait,
            train_ahead,
            incarnation=incarnation,
            issued=issued_queries(run_dir),
        )
        if resume:
            log.info(
                "learner start %d resumes at env step %d, %d updates, %d demos",
                incarnation,
                learner.env_steps,
                learner.sac.updates,
                learner.demos_used,
            )
        log.info(
            "learner of run %s: %d steps, utd %g, window %d, train ahead %d, metrics at %s",
            options.run,
            config.steps,
            utd,
            window,
            train_ahead,
            runtime.metrics_url,
        )
        return service.run()
