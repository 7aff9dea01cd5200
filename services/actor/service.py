"""The actor service: roll out episodes with the latest weights, within the learner's credit.

    run_actor(ServiceOptions(run="run-42", connect=["tcp/127.0.0.1:7447"]),
              TrainConfig.from_dict(...), actor_id="a0", seed=1000)

It waits for the first weights, then steps ``NavEnv`` one action at a time,
uniformly random while the learner's env step is below ``config.random_steps``
and from the stochastic policy after, never past its ``Credit.grant``. Its steps
go out as :class:`TransitionBatch` es (best effort) of at most ``batch_steps``,
and before it waits for credit it sends what it has, so the learner can train on
them and grant more. Each finished episode is scored with the actor's copy of
the critics and sent as an :class:`EpisodeSummary` (reliable). Batches and
summaries are tagged with the newest policy version that acted: newer weights
are swapped in at any step, as inline. It stops on SIGTERM or when the learner
says the run is done.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable

import numpy as np
import torch
from prometheus_client import CollectorRegistry, Counter, Gauge

from early.envs import NavEnv, load_task
from early.sac import build_networks
from early.torch_setup import configure_torch
from early.train import TrainConfig
from early.trajectory import Trajectory
from services.actor.episodes import (
    DEFAULT_BATCH_STEPS,
    BatchCutter,
    episode_summary,
    episode_uncertainty,
)
from services.bus import publisher, subscribe
from services.learner.weights import load_tensors
from services.messages import Credit, LearnerStatus, TransitionBatch, Weights
from services.service import ServiceOptions, ServiceRuntime

log = logging.getLogger(__name__)

POLL = 0.1  # seconds between looks at the stop flag while waiting (signals do not notify)
# Seconds between resends of the last batch while waiting for credit: if it was lost,
# nothing else would tell the learner the steps were taken (the learner drops copies).
RESEND_EVERY = 1.0


class ActorMetrics:
    """The actor's Prometheus metrics, on the service's own registry."""

    def __init__(self, registry: CollectorRegistry):
        self.env_steps = Counter("early_actor_env_steps", "Env steps taken", registry=registry)
        self.episodes = Counter("early_actor_episodes", "Episodes finished", registry=registry)
        self.policy_version = Gauge(
            "early_actor_policy_version", "Version of the weights acting", registry=registry
        )
        self.waiting = Counter(
            "early_actor_waiting_for_credit_seconds",
            "Time spent waiting for the learner's credit",
            registry=registry,
        )
        self.uncertainty = Gauge(
            "early_actor_episode_uncertainty",
            "TD uncertainty of the last finished episode",
            registry=registry,
        )
        self.grant = Gauge(
            "early_actor_credit_grant", "Env steps granted so far", registry=registry
        )
        self.policy_version.set(-1)


class PolicyCopy:
    """The actor's copy of the learner's policy and online critics (no optimisers: an actor
    does not learn, and building torch's Adam costs seconds of imports)."""

    def __init__(self, obs_high: np.ndarray, config: TrainConfig):
        obs_high = np.asarray(obs_high, dtype=np.float64)
        self.actor, self.critic = build_networks(4, 2, obs_high, config.sac)

    @torch.no_grad()
    def act(self, obs: np.ndarray) -> np.ndarray:
        """A stochastic action for one observation, as :meth:`early.sac.SAC.act` draws it."""
        action, _ = self.actor.sample(torch.as_tensor(obs, dtype=torch.float32)[None])
        return action[0].numpy()


class LearnerFeed:
    """What the learner sends this actor, handed from zenoh's threads to the roll-out loop."""

    def __init__(self, stopping: threading.Event):
        self.stopping = stopping
        self._cond = threading.Condition()
        self.weights: Weights | None = None
        self.grant = 0
        self.learner_step = 0
        self.done = False

    def on_weights(self, msg: Weights) -> None:
        with self._cond:
            if self.weights is None or msg.policy_version > self.weights.policy_version:
                self.weights = msg
                self._cond.notify_all()

    def on_credit(self, msg: Credit) -> None:
        with self._cond:
            # Cumulative: a late or repeated credit never takes back what was granted.
            self.grant = max(self.grant, msg.grant)
            self.learner_step = max(self.learner_step, msg.env_step)
            self._cond.notify_all()

    def on_status(self, msg: LearnerStatus) -> None:
        if msg.done:
            with self._cond:
                self.done = True
                self._cond.notify_all()

    @property
    def over(self) -> bool:
        return self.done or self.stopping.is_set()

    def wait_until(self, ready: Callable[[], bool], timeout: float | None = None) -> bool | None:
        """Wait for ``ready()``: ``True``; ``False`` if the run ends or the service stops
        first; ``None`` if ``timeout`` seconds pass."""
        deadline = None if timeout is None else time.monotonic() + timeout
        with self._cond:
            while not ready():
                if self.over:
                    return False
                if deadline is not None and time.monotonic() >= deadline:
                    return None
                self._cond.wait(POLL)
            return not self.over


class RolloutWorker:
    """One actor's environment, policy copy and episode counter."""

    def __init__(
        self,
        runtime: ServiceRuntime,
        config: TrainConfig,
        actor_id: str,
        seed: int,
        batch_steps: int = DEFAULT_BATCH_STEPS,
    ):
        self.runtime = runtime
        self.config = config
        self.actor_id = actor_id
        self.seed = seed
        self.env = NavEnv(load_task(config.task))
        self.rng = np.random.default_rng(seed)
        self.policy = PolicyCopy(self.env.observation_space.high, config)
        self.version = -1
        self.steps = 0
        self.episode = 0
        self.cutter = BatchCutter(actor_id, batch_steps)
        self.last_batch: TransitionBatch | None = None
        self.metrics = ActorMetrics(runtime.registry)
        self.feed = LearnerFeed(runtime.stopping)
        session, keys, rejected = runtime.session, runtime.keys, runtime.rejected
        assert session is not None
        self.batches_out = publisher(session, keys.transitions, reliable=False)
        self.summaries_out = publisher(session, keys.episodes, reliable=True)
        feed = self.feed
        self.subscriptions = [
            subscribe(session, keys.weights, Weights, feed.on_weights, rejected),
            subscribe(session, keys.credit(actor_id), Credit, feed.on_credit, rejected),
            subscribe(session, keys.status, LearnerStatus, feed.on_status, rejected),
        ]

    def run(self) -> None:
        if not self.feed.wait_until(lambda: self.feed.weights is not None):
            return
        obs, _ = self.env.reset(seed=self.seed)
        while True:
            rollout = self.roll_out(obs)
            if rollout is None:
                return
            self.send(rollout)
            obs, _ = self.env.reset()

    def swap_weights(self) -> None:
        weights = self.feed.weights
        if weights is None or weights.policy_version == self.version:
            return
        try:
            load_tensors(self.policy.actor, self.policy.critic, weights.tensors)
        except (KeyError, RuntimeError) as err:
            # Weights of other networks: refuse them, keep acting with the ones we have.
            self.runtime.rejected.reject(weights.KIND, "bad_shape", str(err)[:200])
            return
        self.version = weights.policy_version
        self.metrics.policy_version.set(self.version)
        log.debug("actor %s: weights version %d", self.actor_id, self.version)

    def roll_out(self, obs: np.ndarray) -> Trajectory | None:
        """One episode from ``obs``, a step at a time within credit; ``None`` if stopped."""
        self.cutter.start(obs)
        while True:
            if self.steps >= self.feed.grant and self.cutter.pending:
                self.send_batch()  # the learner needs these steps to grant more
            if not self.wait_for_credit():
                return None
            # Newer weights take over mid-episode, as the inline trainer's policy changes
            # after every update: waiting for the episode's end made early episodes run
            # on a policy hundreds of updates old.
            self.swap_weights()
            action = self.act(obs)
            obs, reward, terminated, truncated, _ = self.env.step(action)
            self.cutter.record(action, reward, obs)
            self.steps += 1
            self.metrics.env_steps.inc()
            if terminated or truncated:
                self.send_batch(terminated=terminated, episode_end=True)
                return self.cutter.finish(terminated, truncated)
            if self.cutter.full:
                self.send_batch()

    def send_batch(self, terminated: bool = False, episode_end: bool = False) -> None:
        batch = self.cutter.cut(self.version, self.steps, terminated, episode_end)
        self.batches_out.send(batch)
        self.last_batch = batch

    def wait_for_credit(self) -> bool:
        if self.steps < self.feed.grant:
            return not self.feed.over
        next_resend = time.monotonic() + RESEND_EVERY
        while True:  # in slices, so the waiting-time metric grows while it waits
            start = time.perf_counter()
            ready = self.feed.wait_until(lambda: self.steps < self.feed.grant, timeout=POLL)
            self.metrics.waiting.inc(time.perf_counter() - start)
            if ready is not None:
                self.metrics.grant.set(self.feed.grant)
                return ready
            if self.last_batch is not None and time.monotonic() >= next_resend:
                next_resend = time.monotonic() + RESEND_EVERY
                self.batches_out.send(self.last_batch)

    def act(self, obs: np.ndarray) -> np.ndarray:
        if self.feed.learner_step < self.config.random_steps:
            return self.rng.uniform(-1.0, 1.0, size=2).astype(np.float32)
        return self.policy.act(obs)

    def send(self, rollout: Trajectory) -> None:
        """The finished episode's summary (its steps went out as batches)."""
        policy = self.policy
        u = episode_uncertainty(
            rollout, policy.actor, policy.critic, self.config.sac, self.seed, self.episode
        )
        last_batch = self.cutter.seq - 1
        self.summaries_out.send(
            episode_summary(
                self.actor_id, self.episode, self.version, rollout, u, self.steps, last_batch
            )
        )
        self.metrics.episodes.inc()
        self.metrics.uncertainty.set(u)
        self.metrics.grant.set(self.feed.grant)
        self.episode += 1


def run_actor(options: ServiceOptions, config: TrainConfig, actor_id: str, seed: int) -> None:
    """Roll out episodes for the run's learner until it is done or the service is stopped."""
    config.validate()
    configure_torch()
    torch.manual_seed(seed)  # the policy's action noise
    with ServiceRuntime(options, role="actor", ident=actor_id) as runtime:
        worker = RolloutWorker(runtime, config, actor_id, seed)
        log.info("actor %s (seed %d) up; metrics at %s", actor_id, seed, runtime.metrics_url)
        worker.run()
        log.info("actor %s: %d episodes, %d env steps", actor_id, worker.episode, worker.steps)
