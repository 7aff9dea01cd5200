"""The actor service against a learner played by the test: credit, weights, what it sends.

``python -m services.actor`` runs as a process, a client of a hub session opened
here. The test publishes weights from fresh SACs and grants credit by hand, so it
knows exactly what the actor may do, and checks what the actor did from its
/metrics page and the batches and summaries it sent. Waits poll with generous
deadlines: the machine is shared.

    .venv/bin/python -m pytest tests/test_actor_service.py -q
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import torch
import zenoh
from prometheus_client import CollectorRegistry

from early.config import TrainConfig
from early.envs import NavEnv, load_task
from early.sac import SAC
from early.uncertainty import trajectory_uncertainty
from services.actor.episodes import (
    DEFAULT_BATCH_STEPS,
    BatchCutter,
    join_batches,
    uncertainty_seed,
)
from services.actor.service import SCORE_WAIT
from services.bus import (
    BusConfig,
    Keys,
    RejectCounter,
    free_port,
    loopback_endpoint,
    open_session,
    publisher,
    subscribe,
)
from services.learner.weights import sac_tensors
from services.messages import Credit, EpisodeSummary, TransitionBatch, Weights
from support import Inbox, learner_done, metric, wait_for

ROOT = Path(__file__).resolve().parents[1]
ACTOR, SEED = "a-test", 7
START_TIMEOUT = 60.0  # seconds for a python process with torch to come up on a loaded machine


class PlayedLearner:
    """The test's side of the bus: weights and credit out; batches and summaries in."""

    def __init__(self, hub: zenoh.Session, keys: Keys, actor_port: int):
        self.actor_port = actor_port
        rejected = RejectCounter("test", registry=CollectorRegistry())
        self.batches, self.summaries = Inbox(), Inbox()
        self.subscriptions = [
            subscribe(hub, keys.transitions, TransitionBatch, self.batches, rejected),
            subscribe(hub, keys.episodes, EpisodeSummary, self.summaries, rejected),
        ]
        self.weights_out = publisher(hub, keys.weights, reliable=True)
        self.credit_out = publisher(hub, keys.credit(ACTOR), reliable=True)
        self.status_out = publisher(hub, keys.status, reliable=True)
        self.grant = 0
        self.readings: list[tuple[float, int]] = []  # (actor env steps, grant then)

    def give(self, grant: int) -> None:
        self.grant = grant
        self.credit_out.send(Credit(actor_id=ACTOR, grant=grant, env_step=0))

    def start(self, weights: Weights, credit: Credit, log: Path) -> None:
        """Resend ``weights`` and ``credit`` until the actor acts on that version: its
        subscribers come up after its liveliness token, so a first send may reach no one."""

        def started() -> bool:
            self.weights_out.send(weights)
            self.grant = credit.grant
            self.credit_out.send(credit)
            try:
                version = metric(self.actor_port, "early_actor_policy_version")
            except OSError:  # its metrics server is not up yet
                return False
            return version == weights.policy_version

        try:
            wait_for(
                f"the actor to take weights v{weights.policy_version}",
                started,
                START_TIMEOUT,
                every=0.3,
            )
        except AssertionError:
            pytest.fail(f"the actor did not start; its log:\n{log.read_text()[-3000:]}")

    def actor_steps(self) -> float:
        """The actor's env steps now; every reading is checked against the credit given."""
        steps = metric(self.actor_port, "early_actor_env_steps_total")
        self.readings.append((steps, self.grant))
        return steps

    def wait_steps(self, steps: int, timeout: float = 30.0) -> None:
        wait_for(f"{steps} actor steps", lambda: self.actor_steps() == steps, timeout)

    def close(self) -> None:
        for subscription in self.subscriptions:
            subscription.undeclare()
        for out in (self.weights_out, self.credit_out, self.status_out):
            out.close()


@pytest.fixture
def setup(tmp_path: Path) -> Iterator[tuple[PlayedLearner, subprocess.Popen, Path]]:
    endpoint = loopback_endpoint()
    hub = open_session(BusConfig.hub(endpoint))
    keys = Keys("actor-test")
    config = TrainConfig(task="nav-1", method="sac", steps=10_000, seed=0, random_steps=0)
    config_path = tmp_path / "train_config.json"
    config_path.write_text(json.dumps(config.to_dict()))
    port = free_port()
    played = PlayedLearner(hub, keys, port)
    log = tmp_path / "actor.log"
    env = {**os.environ, "EARLY_TORCH_THREADS": "1", "PYTHONUNBUFFERED": "1"}
    args = ["--run", keys.run, "--config", str(config_path), "--connect", endpoint]
    args += ["--actor-id", ACTOR, "--seed", str(SEED), "--metrics-port", str(port)]
    with log.open("wb") as out:
        process = subprocess.Popen(
            [sys.executable, "-m", "services.actor", *args],
            cwd=ROOT,
            env=env,
            stdout=out,
            stderr=subprocess.STDOUT,
        )
    try:
        yield played, process, log
    finally:
        if process.poll() is None:
            process.send_signal(signal.SIGTERM)
            try:
                process.wait(timeout=15)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait()
        played.close()
        hub.close()


def fresh_sac(seed: int) -> SAC:
    torch.manual_seed(seed)
    return SAC(4, 2, NavEnv(load_task("nav-1")).observation_space.high, TrainConfig().sac)


def test_episodes_cut_into_batches_join_back_into_the_same_episodes():
    env = NavEnv(load_task("nav-1"))
    rng = np.random.default_rng(0)
    cutter = BatchCutter("a0", batch_steps=5)
    played, batches = [], []
    for episode in range(3):
        obs, _ = env.reset(seed=episode)
        cutter.start(obs)
        observations, actions, rewards = [obs], [], []
        while True:
            action = rng.uniform(-1, 1, 2).astype(np.float32)
            obs, reward, terminated, truncated, _ = env.step(action)
            cutter.record(action, reward, obs)
            observations.append(obs), actions.append(action), rewards.append(reward)
            if terminated or truncated:
                batches.append(cutter.cut(0, 0, terminated, episode_end=True))
                whole = cutter.finish(terminated, truncated)
                np.testing.assert_array_equal(whole.observations, np.array(observations))
                np.testing.assert_array_equal(whole.actions, np.array(actions))
                break
            if cutter.full:
                batches.append(cutter.cut(0, 0))
        played.append((np.array(observations), np.array(actions), terminated))
    assert [b.seq for b in batches] == list(range(len(batches)))
    assert all(1 <= len(b.rewards) <= 5 for b in batches)
    assert sum(b.terminated.sum() for b in batches) == sum(t for *_, t in played)
    for trajectory, (observations, actions, terminated) in zip(
        join_batches(batches), played, strict=True
    ):
        np.testing.assert_array_equal(trajectory.observations, observations)
        np.testing.assert_array_equal(trajectory.actions, actions)
        assert trajectory.terminated == terminated and trajectory.truncated == (not terminated)


def test_the_actor_stays_within_credit_and_reports_what_it_did(
    setup: tuple[PlayedLearner, subprocess.Popen, Path],
):
    played, process, log = setup
    sacs = {3: fresh_sac(1), 4: fresh_sac(2)}
    weights = {v: Weights(policy_version=v, tensors=sac_tensors(s)) for v, s in sacs.items()}

    played.start(weights[3], Credit(actor_id=ACTOR, grant=50, env_step=0), log)
    played.wait_steps(50)
    time.sleep(1.0)  # out of credit, it must stay put
    assert played.actor_steps() == 50
    assert metric(played.actor_port, "early_actor_waiting_for_credit_seconds_total") > 0.5

    played.give(600)  # more credit: it resumes, and stops again at the new grant
    played.wait_steps(600)
    played.weights_out.send(weights[4])  # swapped in at its next step
    played.give(1200)
    played.wait_steps(1200)
    wait_for(
        "a batch acted with weights v4",
        lambda: any(b.policy_version == 4 for b in played.batches.snapshot()),
        10.0,
    )
    time.sleep(0.5)  # let the last batch and summary land
    assert all(steps <= grant for steps, grant in played.readings), played.readings

    received, summaries = played.batches.snapshot(), played.summaries.snapshot()
    # While it waited for credit it resent its last batch (in case that was lost).
    batches = list({b.seq: b for b in received}.values())
    assert len(received) > len(batches)
    assert [b.seq for b in batches] == list(range(len(batches)))
    assert max(len(b.rewards) for b in batches) <= DEFAULT_BATCH_STEPS
    versions = [b.policy_version for b in batches]
    assert versions == sorted(versions) and set(versions) == {3, 4}
    # env_steps counts every step up to the end of the batch, and never passes the credit.
    assert [b.env_steps for b in batches] == np.cumsum([len(b.rewards) for b in batches]).tolist()
    assert batches[-1].env_steps <= 1200
    # Out of credit at 50 steps, it sent the steps it had before waiting.
    assert 50 in [b.env_steps for b in batches]

    ends = [b for b in batches if b.episode_end]
    episodes = join_batches(batches)
    assert [s.episode for s in summaries] == list(range(len(ends))) and len(episodes) == len(ends)
    assert [s.last_batch for s in summaries] == [b.seq for b in ends]
    for trajectory, batch, summary in zip(episodes, ends, summaries, strict=True):
        np.testing.assert_array_equal(summary.phi, trajectory.initial_state)
        assert summary.policy_version == batch.policy_version
        assert (summary.length, summary.env_steps) == (trajectory.length, batch.env_steps)
        assert summary.success == trajectory.success
        # Scored with the acting policy and the newest critics: v4's may have come
        # between the episode's last step and its scoring, before v4 acted.
        acting = sacs[batch.policy_version]
        expected = []
        for version, sac in sacs.items():
            if version < batch.policy_version:
                continue
            with torch.random.fork_rng(devices=[]):
                torch.manual_seed(uncertainty_seed(SEED, summary.episode))
                expected.append(
                    trajectory_uncertainty(
                        trajectory,
                        sac.critic,
                        acting.actor,
                        sac.config.gamma,
                        sac.config.reward_scale,
                    )
                )
        assert any(summary.uncertainty == pytest.approx(u, rel=1e-5, abs=1e-6) for u in expected), (
            summary.uncertainty,
            expected,
        )

    # A done status ends it, cleanly.
    played.status_out.send(learner_done(1200))
    assert process.wait(timeout=30) == 0, log.read_text()[-3000:]


def test_a_finished_episode_is_scored_with_the_critics_that_trained_on_it(
    setup: tuple[PlayedLearner, subprocess.Popen, Path],
):
    """A learner that says what it trained on (``Credit.consumed``) sends the critics for a
    finished episode once it has trained on the episode's last batch, before the credit
    that says so and names their version. The actor waits for that credit and those
    critics to score the episode, even when the credit is handled first (each key has
    its own callback thread, and the critics take longer to decode); an episode whose
    credit never comes is scored after ``SCORE_WAIT`` with what it has."""
    played, _, log = setup
    acting, trained = fresh_sac(1), fresh_sac(2)
    full = Weights(policy_version=3, tensors=sac_tensors(acting))
    critics = Weights(policy_version=4, tensors=sac_tensors(trained, ("critic",)))
    played.start(full, Credit(actor_id=ACTOR, grant=500, env_step=0, consumed=0), log)
    first_end = played.batches.wait_for(lambda b: b.episode_end, 30.0)
    time.sleep(0.5)
    assert not played.summaries.snapshot(), "scored before the learner trained on it"

    ends = first_end.env_steps
    played.credit_out.send(
        Credit(actor_id=ACTOR, grant=500, env_step=ends, consumed=ends, critics=4)
    )
    time.sleep(0.5)  # the race, lost on purpose: the credit is in, the critics are not
    assert not played.summaries.snapshot(), "scored without the critics the credit named"
    played.weights_out.send(critics)
    summary = played.summaries.wait_for(lambda s: s.episode == 0, 10.0)
    batches = list({b.seq: b for b in played.batches.snapshot()}.values())
    trajectory = join_batches(sorted(batches, key=lambda b: b.seq))[0]
    assert summary.env_steps == ends and summary.policy_version == 3

    def uncertainty(critic_source: SAC) -> float:
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(uncertainty_seed(SEED, 0))
            return trajectory_uncertainty(
                trajectory, critic_source.critic, acting.actor, acting.config.gamma
            )

    assert summary.uncertainty == pytest.approx(uncertainty(trained), rel=1e-5, abs=1e-6)
    assert summary.uncertainty != pytest.approx(uncertainty(acting), rel=1e-3)

    # The next episodes end too (credit to 500 steps), and are never said to be trained on.
    played.batches.wait_for(lambda b: b.episode_end and b.env_steps > ends, 30.0)
    assert played.summaries.wait_for(lambda s: s.episode == 1, SCORE_WAIT + 10.0)
    stale = "early_actor_episodes_scored_without_fresh_critics_total"
    assert metric(played.actor_port, stale) >= 1


def test_in_lockstep_the_step_a_credit_allows_goes_out_before_the_episode_is_scored(
    setup: tuple[PlayedLearner, subprocess.Popen, Path],
):
    """At a window of one step the learner waits for each step while the actor waits for
    each credit. Scoring a finished episode takes milliseconds, so the actor does it after
    sending the step that the "trained on it" credit allows, while the learner trains on
    that step, not between the credit and the step."""
    played, _, log = setup
    full = Weights(policy_version=0, tensors=sac_tensors(fresh_sac(1)))
    played.start(full, Credit(actor_id=ACTOR, grant=1, env_step=0, consumed=0), log)
    step = 1
    while True:  # one step of credit at a time, each once the step before has come
        batch = played.batches.wait_for(lambda b, s=step: b.env_steps == s, 10.0)
        if batch.episode_end:
            break
        played.credit_out.send(Credit(actor_id=ACTOR, grant=step + 1, env_step=step))
        step += 1
    ends = step
    assert not played.summaries.snapshot(), "scored before the learner trained on it"

    critics = Weights(policy_version=1, tensors=sac_tensors(fresh_sac(2), ("critic",)))
    played.weights_out.send(critics)
    played.credit_out.send(
        Credit(actor_id=ACTOR, grant=ends + 1, env_step=ends, consumed=ends, critics=1)
    )
    summary = played.summaries.wait_for(lambda s: s.episode == 0, 10.0)
    after = played.batches.wait_for(lambda b: b.env_steps == ends + 1, 10.0)
    assert summary.env_steps == ends
    # Both stamped in the actor's process, as each message was made.
    assert after.sent_at <= summary.sent_at, "scored between the credit and its step"


def test_weights_that_do_not_fit_never_become_the_newest_policy():
    """A forged huge version whose tensors do not fit is refused before it is ranked."""
    import threading

    from services.actor.service import LearnerFeed
    from services.messages import Weights

    good = sac_tensors(fresh_sac(1))
    forged = {name: np.zeros((3,), np.float32) for name in good}
    feed = LearnerFeed(threading.Event(), fits=lambda w, part: w.tensors is good)
    feed.on_weights(Weights(policy_version=10**12, tensors=forged))
    assert feed.weights is None and feed.critics is None
    feed.on_weights(Weights(policy_version=3, tensors=good))
    assert feed.weights is not None and feed.weights.policy_version == 3
