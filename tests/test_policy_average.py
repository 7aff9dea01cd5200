"""SAC's averaged policy: an exponential average of the actor's weights, evaluated and saved."""

from __future__ import annotations

import copy
import csv
import subprocess
import sys
from pathlib import Path

import numpy as np
import torch

from early.config import SACConfig
from early.envs import NavEnv, load_task
from early.methods import load_policy
from early.sac import SAC, Batch
from support import child_env

RATE = 0.05


def batch(seed: int) -> Batch:
    g = torch.Generator().manual_seed(seed)
    obs = torch.rand(128, 4, generator=g) * 20
    done = (torch.rand(128, generator=g) < 0.1).float()
    actions = torch.rand(128, 2, generator=g) * 2 - 1
    next_obs = obs + torch.rand(128, 4, generator=g) - 0.5
    return Batch(obs, actions, done * 1001 - 1, next_obs, done, 0.95 * (1 - done))


def make_sac(rate: float) -> SAC:
    torch.manual_seed(0)
    high = NavEnv(load_task("nav-1")).observation_space.high
    return SAC(4, 2, high, SACConfig(policy_average=rate))


def test_the_averaged_policy_follows_the_actor_by_the_rate_and_is_what_is_evaluated():
    sac = make_sac(RATE)
    assert sac.averaged_actor is not None
    expected = [p.detach().clone() for p in sac.actor.parameters()]
    for i in range(5):
        sac.update(batch(i))
        # After each update: average <- average + rate * (actor - average).
        expected = [
            a + RATE * (p - a) for a, p in zip(expected, sac.actor.parameters(), strict=True)
        ]
    for averaged, want in zip(sac.averaged_actor.parameters(), expected, strict=True):
        torch.testing.assert_close(averaged, want)
    obs = np.array([[3.0, 4.0, 10.0, 16.0], [15.0, 4.0, 10.0, 16.0]], np.float32)
    averaged_actions = sac.act_evaluated(obs, deterministic=True)
    assert not np.allclose(averaged_actions, sac.act(obs, deterministic=True))
    only_average = copy.deepcopy(sac)
    only_average.actor.load_state_dict(sac.averaged_actor.state_dict())
    np.testing.assert_array_equal(averaged_actions, only_average.act(obs, deterministic=True))

    # A saved state brings the average back; off, the evaluated policy is the actor.
    again = make_sac(RATE)
    again.load_state_dict(sac.state_dict())
    np.testing.assert_array_equal(again.act_evaluated(obs, deterministic=True), averaged_actions)
    plain = make_sac(0.0)
    assert plain.averaged_actor is None and "averaged_actor" not in plain.state_dict()
    plain.update(batch(0))
    np.testing.assert_array_equal(
        plain.act_evaluated(obs, deterministic=True), plain.act(obs, deterministic=True)
    )


def test_a_run_with_an_averaged_policy_saves_and_scores_it(tmp_path: Path):
    run = tmp_path / "averaged"
    args = [sys.executable, "-m", "early", "train", "--inline", "--steps", "1200"]
    args += ["--eval-every", "600", "--eval-episodes", "20", "--no-compile"]
    args += ["--policy-average", "0.01", "--run-dir", str(run)]
    result = subprocess.run(
        args, capture_output=True, text=True, timeout=300, env=child_env(tmp_path)
    )
    assert result.returncode == 0, result.stderr[-3000:]
    checkpoint = torch.load(run / "policy.pt", weights_only=False)
    state = checkpoint["sac"]
    assert state["updates"] > 0
    task = load_task("nav-1")
    obs = task.sample_initial_states(np.random.default_rng(0), 8)
    saved_policy = load_policy(checkpoint, task)
    live = SAC(4, 2, NavEnv(task).observation_space.high, SACConfig())
    live.actor.load_state_dict(state["actor"])
    averaged = SAC(4, 2, NavEnv(task).observation_space.high, SACConfig())
    averaged.actor.load_state_dict(state["averaged_actor"])
    np.testing.assert_array_equal(saved_policy(obs), averaged.act(obs, deterministic=True))
    assert not np.allclose(saved_policy(obs), live.act(obs, deterministic=True))
    rows = list(csv.DictReader((run / "metrics.csv").open()))
    assert [int(r["env_step"]) for r in rows] == [600, 1200]
