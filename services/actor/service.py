"""The actor service: roll out episodes with the latest weights, within the learner's credit.

    run_actor(ServiceOptions(run="run-42", connect=["tcp/127.0.0.1:7447"]),
              TrainConfig.from_dict(...), actor_id="a0", seed=1000)

It waits for the first weights, then steps ``NavEnv`` one action at a time,
uniformly random while the learner's env step is below ``config.random_steps``
and from the stochastic policy after, never past its ``Credit.grant``. Its steps
go out as :class:`TransitionBatch` es (best effort) of at most ``batch_steps``,
and before it waits for credit it sends what it has, so the learner can train on
them and grant more. Each finished episode is scored for uncertainty and sent as
an :class:`EpisodeSummary` (reliable), as inline, with the critics that trained on
its last step: the learner sends the critics once it has trained on an episode's
last batch, before the credit whose ``consumed`` says so (and whose ``critics``
names their version), and the actor keeps stepping meanwhile: it scores the
episode once it holds both that credit and those critics, after it has sent the
step the credit allowed and before it waits again, or after ``SCORE_WAIT``
seconds with the critics it has. Batches and
summaries are tagged with the newest policy version that acted: newer weights
are swapped in at any step, as inline. It stops on SIGTERM or when the learner
says the run is done.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
from prometheus_client import CollectorRegistry, Counter, Gauge

from early.config import TrainConfig
from early.envs import ACTION_DIM, OBS_DIM, NavEnv, load_task, random_action
from early.sac import build_networks
from early.torch_setup import configure_torch, torch_threads
from early.trajectory import Trajectory
from services.actor.episodes import (
    DEFAULT_BATCH_STEPS,
    BatchCutter,
    episode_summary,
    episode_uncertainty,
)
from services.learner.weights import check_tensors, load_tensors, tensor_parts
from services.messages import Credit, LearnerStatus, TransitionBatch, Weights
from services.service import ServiceOptions, ServiceRuntime

log = logging.getLogger(__name__)

POLL = 0.1  # seconds between looks at the stop flag while waiting (signals do not notify)
# Seconds between resends of the last batch while waiting for credit: if it was lost,
# nothing else would tell the learner the steps were taken (the learner drops copies).
RESEND_EVERY = 1.0
# Seconds a finished episode waits for the critics that trained on it before it is
# scored with the critics the actor has (a learner that restarted, or a lost batch).
SCORE_WAIT = 10.0
# The counter of episodes scored after SCORE_WAIT without their critics; the last log line reads it.
SCORED_STALE = "early_actor_episodes_scored_without_fresh_critics"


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
        self.scored_stale = Counter(
            SCORED_STALE,
            f"Episodes scored without the critics that trained on them (after {SCORE_WAIT:g} s, "
            "or left when the run ended)",
            registry=registry,
        )
        self.policy_version.set(-1)


class PolicyCopy:
    """The actor's copy of the learner's policy and online critics (no optimisers: an actor
    does not learn, and building torch's Adam costs seconds of imports)."""

    def __init__(self, obs_high: np.ndarray, config: TrainConfig):
        obs_high = np.asarray(obs_high, dtype=np.float64)
        self.actor, self.critic = build_networks(OBS_DIM, ACTION_DIM, obs_high, config.sac)

    @torch.no_grad()
    def act(self, obs: np.ndarray) -> np.ndarray:
        """A stochastic action for one observation, as :meth:`early.sac.SAC.act` draws it."""
        return self.actor.draw(torch.as_tensor(obs, dtype=torch.float32)[None])[0].numpy()

    @torch.no_grad()
    def act_mean(self, obs: np.ndarray) -> np.ndarray:
        """The policy's mean action for one observation (what the task protocol scores)."""
        obs_t = torch.as_tensor(obs, dtype=torch.float32)[None]
        return self.actor.deterministic(obs_t)[0].numpy()

    def load(self, weights: Weights, part: str) -> None:
        """``part`` (``actor`` or ``critic``) of ``weights`` into this copy; ``KeyError``/
        ``RuntimeError`` if it does not fit, with nothing changed."""
        load_tensors(self.actor, self.critic, weights.tensors, (part,))


@dataclass
class FinishedEpisode:
    """An episode whose last batch went out, waiting for the critics to score it with."""

    rollout: Trajectory
    episode: int
    policy_version: int  # the newest version that acted in it
    env_steps: int  # the actor's count at its last step
    last_batch: int  # the seq of its last batch
    ended_at: float  # time.monotonic() at its end


class LearnerFeed:
    """What the learner sends this actor, handed from zenoh's threads to the roll-out loop."""

    def __init__(
        self, stopping: threading.Event, fits: Callable[[Weights, str], bool] = lambda w, p: True
    ):
        self.stopping = stopping
        # Whether a message's tensors of one part fit this actor's networks: a version
        # is taken as the newest only if they do, so a forged huge version cannot freeze
        # the policy.
        self.fits = fits
        self._cond = threading.Condition()
        self.weights: Weights | None = None  # the newest with the policy
        self.critics: Weights | None = None  # the newest with the critics
        self.grant = 0
        self.learner_step = 0
        self.consumed = -1  # -1: the learner does not say; then episodes are scored at once
        self.critics_needed = -1  # the version of the critics that trained on ``consumed``
        self.done = False

    def on_weights(self, msg: Weights) -> None:
        parts = tensor_parts(msg.tensors)
        policy = "actor" in parts and self.fits(msg, "actor")
        critics = "critic" in parts and self.fits(msg, "critic")
        with self._cond:
            newest = self.weights is None or msg.policy_version > self.weights.policy_version
            if policy and newest:
                self.weights = msg
                self._cond.notify_all()
            # Critics alone come at the version of the policy they go with, after it.
            if critics and (
                self.critics is None or msg.policy_version >= self.critics.policy_version
            ):
                self.critics = msg
                self._cond.notify_all()

    def on_credit(self, msg: Credit) -> None:
        with self._cond:
            # Cumulative: a late or repeated credit never takes back what was granted.
            self.grant = max(self.grant, msg.grant)
            self.learner_step = max(self.learner_step, msg.env_step)
            self.consumed = max(self.consumed, msg.consumed)
            self.critics_needed = max(self.critics_needed, msg.critics)
            self._cond.notify_all()

    def trained_on(self) -> int:
        """The actor's step count up to which the learner has trained and its critics
        for scoring have come; -1 if the learner does not say what it trained on."""
        with self._cond:
            if self.consumed < 0:
                return -1
            needed = self.critics_needed
            if needed >= 0 and (self.critics is None or self.critics.policy_version < needed):
                # The credit overtook the critics (another subscriber's thread): wait.
                return 0
            return self.consumed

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
        self.critics: Weights | None = None  # the critics loaded into the policy copy
        self.finished: list[FinishedEpisode] = []  # episodes not scored yet
        self.steps = 0
        self.episode = 0
        self.cutter = BatchCutter(actor_id, batch_steps)
        self.last_batch: TransitionBatch | None = None
        self.metrics = ActorMetrics(runtime.registry)
        self.feed = LearnerFeed(runtime.stopping, fits=self._fits)
        keys, feed = runtime.keys, self.feed
        self.batches_out = runtime.publisher(keys.transitions, reliable=False)
        self.summaries_out = runtime.publisher(keys.episodes, reliable=True)
        self.subscriptions = [
            runtime.subscribe(keys.weights, Weights, feed.on_weights),
            runtime.subscribe(keys.credit(actor_id), Credit, feed.on_credit),
            runtime.subscribe(keys.status, LearnerStatus, feed.on_status),
        ]

    def run(self) -> None:
        if not self.feed.wait_until(lambda: self.feed.weights is not None):
            return
        obs, _ = self.env.reset(seed=self.seed)
        try:
            while True:
                rollout = self.roll_out(obs)
                if rollout is None:
                    return
                self.finish_episode(rollout)
                obs, _ = self.env.reset()
        finally:
            self.score_finished(wait=False)  # the run is over: score what is left as it is

    def swap_weights(self) -> None:
        weights = self.feed.weights
        if weights is None or weights.policy_version == self.version:
            return
        if not self._load(weights, "actor"):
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
            # Score here, after a send and before the wait: the learner is training on
            # what was sent, so the scoring (about 4 ms) overlaps its update. Between a
            # credit and the step it allows, it would hold up the step the learner waits for.
            self.score_finished()
            if not self.wait_for_credit():
                return None
            # Newer weights take over mid-episode, as the inline trainer's policy changes
            # after every update: waiting for the episode's end would leave early episodes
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
            self.score_finished()  # one that waited too long for its critics
            if self.last_batch is not None and time.monotonic() >= next_resend:
                next_resend = time.monotonic() + RESEND_EVERY
                self.batches_out.send(self.last_batch)

    def act(self, obs: np.ndarray) -> np.ndarray:
        if self.feed.learner_step < self.config.random_steps:
            return random_action(self.rng)
        if self.config.mean_episode(self.episode):
            return self.policy.act_mean(obs)
        return self.policy.act(obs)

    def finish_episode(self, rollout: Trajectory) -> None:
        """Queue the finished episode (its steps went out as batches) to be scored."""
        self.finished.append(
            FinishedEpisode(
                rollout,
                self.episode,
                self.version,
                self.steps,
                self.cutter.seq - 1,
                time.monotonic(),
            )
        )
        self.episode += 1
        self.metrics.episodes.inc()
        self.score_finished()

    def score_finished(self, wait: bool = True) -> None:
        """Score and send the finished episodes the learner has trained on (all of them if
        it does not say what it trained on, those older than ``SCORE_WAIT``, or every
        one without ``wait``), with the newest critics it sent."""
        now = time.monotonic()
        consumed = self.feed.trained_on()
        while self.finished:
            episode = self.finished[0]
            trained = consumed < 0 or consumed >= episode.env_steps
            if wait and not trained and now - episode.ended_at < SCORE_WAIT:
                return
            if not trained:
                self.metrics.scored_stale.inc()
            self.finished.pop(0)
            self.send_summary(episode)

    def send_summary(self, finished: FinishedEpisode) -> None:
        critics = self.feed.critics
        if critics is not None and critics is not self.critics and self._load(critics, "critic"):
            self.critics = critics
        policy = self.policy
        u = episode_uncertainty(
            finished.rollout,
            policy.actor,
            policy.critic,
            self.config.sac,
            self.seed,
            finished.episode,
        )
        self.summaries_out.send(
            episode_summary(
                self.actor_id,
                finished.episode,
                finished.policy_version,
                finished.rollout,
                u,
                finished.env_steps,
                finished.last_batch,
            )
        )
        self.metrics.uncertainty.set(u)
        self.metrics.grant.set(self.feed.grant)

    def _fits(self, weights: Weights, part: str) -> bool:
        """Whether ``part`` of ``weights`` fits this actor's networks (refusals are counted)."""
        try:
            check_tensors(self.policy.actor, self.policy.critic, weights.tensors, (part,))
        except (KeyError, RuntimeError) as err:
            self.runtime.rejected.reject(weights.KIND, "bad_shape", str(err)[:200])
            return False
        return True

    def _load(self, weights: Weights, part: str) -> bool:
        """Load ``part`` of ``weights``; refuse weights of other networks (and say so)."""
        try:
            self.policy.load(weights, part)
        except (KeyError, RuntimeError) as err:
            # Weights of other networks: refuse them, keep the ones we have.
            self.runtime.rejected.reject(weights.KIND, "bad_shape", str(err)[:200])
            return False
        return True


def run_actor(options: ServiceOptions, config: TrainConfig, actor_id: str, seed: int) -> None:
    """Roll out episodes for the run's learner until it is done or the service is stopped."""
    config.validate()
    configure_torch(torch_threads("actor"))
    torch.manual_seed(seed)  # the policy's action noise
    with ServiceRuntime(options, role="actor", ident=actor_id) as runtime:
        worker = RolloutWorker(runtime, config, actor_id, seed)
        log.info("actor %s (seed %d) up; metrics at %s", actor_id, seed, runtime.metrics_url)
        worker.run()
        log.info(
            "actor %s: %d episodes, %d env steps, %d scored without the critics that "
            "trained on them",
            actor_id,
            worker.episode,
            worker.steps,
            runtime.registry.get_sample_value(f"{SCORED_STALE}_total"),
        )
