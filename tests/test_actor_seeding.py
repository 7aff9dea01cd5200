"""A run's actor explores alike however it is launched: as a local process or under Ray.

The local launcher starts the command :func:`services.launcher.plan_services` gives
(``python -m services.actor``, which takes its seed from the run's seed and its id);
under Ray, a :class:`services.ray_pool.ServiceHost` runs :func:`services.ray_pool.service_target`
on a thread of its own process, with what :func:`services.launcher.plan_ray_services`
gives. Here the first runs as that process and the second as that thread (what the Ray
host does, without starting Ray, which takes minutes on a loaded machine), each against
a learner played by the test that sends one set of weights and credit for ``STEPS``
steps. Both must send the same steps and score the same episodes.
"""

from __future__ import annotations

import json
import signal
import subprocess
import threading
from pathlib import Path

import numpy as np
import torch
import zenoh
from prometheus_client import CollectorRegistry

from early.config import TrainConfig
from early.envs import ACTION_DIM, OBS_DIM, NavEnv, load_task
from early.sac import SAC
from services import bus
from services.actor.episodes import actor_id, actor_seed, join_batches
from services.launcher import EmbeddedOptions, plan_ray_services, plan_services
from services.learner.weights import sac_tensors
from services.messages import Credit, EpisodeSummary, TransitionBatch, Weights
from services.ray_pool import service_target
from services.service import ServiceOptions
from support import Inbox, child_env, learner_done, wait_for

ROOT = Path(__file__).resolve().parents[1]
STEPS = 300  # a few episodes of nav-1, policy actions from the first step
START_TIMEOUT = 120.0  # seconds for torch to come up beside the benchmarks of a loaded machine


class PlayedLearner:
    """Weights and credit out to actor ``a0`` of ``run``; its batches and summaries in."""

    def __init__(self, hub: zenoh.Session, run: str, weights: Weights):
        keys = bus.Keys(run)
        rejected = bus.RejectCounter("test", registry=CollectorRegistry())
        self.weights = weights
        self.batches, self.summaries = Inbox(), Inbox()
        self.subscriptions = [
            bus.subscribe(hub, keys.transitions, TransitionBatch, self.batches, rejected),
            bus.subscribe(hub, keys.episodes, EpisodeSummary, self.summaries, rejected),
        ]
        self.weights_out = bus.publisher(hub, keys.weights, reliable=True)
        self.credit_out = bus.publisher(hub, keys.credit(actor_id(0)), reliable=True)
        self.status_out = bus.publisher(hub, keys.status, reliable=True)

    def serve(self) -> bool:
        """Send the weights and the credit again (a first send may reach no one); whether
        the actor has taken all of its credit."""
        self.weights_out.send(self.weights)
        self.credit_out.send(Credit(actor_id=actor_id(0), grant=STEPS, env_step=0))
        return any(b.env_steps == STEPS for b in self.batches.snapshot())

    def finish(self) -> None:
        self.status_out.send(learner_done(STEPS))

    def steps(self) -> list[TransitionBatch]:
        """The batches, each once (an actor out of credit resends its last), in order."""
        return sorted({b.seq: b for b in self.batches.snapshot()}.values(), key=lambda b: b.seq)

    def close(self) -> None:
        for subscription in self.subscriptions:
            subscription.undeclare()
        for out in (self.weights_out, self.credit_out, self.status_out):
            out.close()


def test_a_ray_actor_explores_exactly_as_the_local_actor_of_the_same_seed(tmp_path: Path):
    config = TrainConfig(task="nav-1", method="sac", steps=10_000, seed=5, random_steps=0)
    config_path = tmp_path / "train_config.json"
    config_path.write_text(json.dumps(config.to_dict()))
    options = EmbeddedOptions(actors=1, oracle_workers=0)
    torch.manual_seed(1)
    sac = SAC(OBS_DIM, ACTION_DIM, NavEnv(load_task("nav-1")).observation_space.high, config.sac)
    weights = Weights(policy_version=0, tensors=sac_tensors(sac))

    endpoint = bus.loopback_endpoint()
    # What each launch path hands to the actor.
    plan = plan_services(config_path, tmp_path, "local", [endpoint], options)
    [local] = [s for s in plan if s.role == "actor"]
    [hosted] = [s for s in plan_ray_services(config, options) if s.role == "actor"]
    assert hosted.ident == local.command[local.command.index("--actor-id") + 1] == actor_id(0)
    assert "--seed" not in local.command  # the process takes actor_seed(run seed, id) itself
    assert hosted.extra == {"seed": actor_seed(config.seed, hosted.ident)}

    hub = bus.open_session(bus.BusConfig.hub(endpoint))
    learners = {run: PlayedLearner(hub, run, weights) for run in ("local", "ray")}
    log = tmp_path / "local-actor.log"
    with log.open("wb") as out:
        process = subprocess.Popen(
            local.command, cwd=ROOT, env=child_env(tmp_path), stdout=out, stderr=subprocess.STDOUT
        )
    ray_options = ServiceOptions(run="ray", connect=[endpoint], metrics_port=bus.free_port())
    thread = threading.Thread(
        target=service_target("actor", hosted.ident, ray_options, config, hosted.extra)
    )
    thread.start()
    try:
        wait_for(
            f"both actors to take {STEPS} steps",
            lambda: all([learner.serve() for learner in learners.values()]),
            START_TIMEOUT,
            every=0.5,
            alive={"the local actor": process},
            log=log,
        )
        for learner in learners.values():
            learner.finish()
        assert process.wait(timeout=60) == 0, log.read_text()[-3000:]
        thread.join(timeout=60)
        assert not thread.is_alive()
    finally:
        if process.poll() is None:
            process.send_signal(signal.SIGTERM)
            process.wait(timeout=30)
        for learner in learners.values():
            learner.finish()
            learner.close()
        thread.join(timeout=30)
        hub.close()

    local_steps, ray_steps = learners["local"].steps(), learners["ray"].steps()
    assert [b.seq for b in local_steps] == list(range(len(local_steps)))
    assert [b.env_steps for b in ray_steps] == [b.env_steps for b in local_steps]
    for mine, theirs in zip(ray_steps, local_steps, strict=True):
        for name in ("obs", "actions", "rewards", "next_obs", "terminated"):
            np.testing.assert_array_equal(getattr(mine, name), getattr(theirs, name))
    episodes = join_batches(local_steps)
    assert len(episodes) >= 2  # starts drawn by the env's seeded resets, not one alone
    assert len({tuple(e.initial_state) for e in episodes}) == len(episodes)
    local_scores = [(s.episode, s.uncertainty) for s in learners["local"].summaries.items]
    ray_scores = [(s.episode, s.uncertainty) for s in learners["ray"].summaries.items]
    assert sorted(set(ray_scores)) == sorted(set(local_scores))
    assert len(set(local_scores)) >= len(episodes)


def test_each_actor_of_a_run_has_a_seed_of_its_own():
    assert len({actor_seed(5, actor_id(i)) for i in range(8)}) == 8
    assert actor_seed(6, actor_id(3)) != actor_seed(5, actor_id(3))
