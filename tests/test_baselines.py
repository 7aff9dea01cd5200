"""The baselines and ablations: short real trainings, and their rules on hand-made cases."""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from early.baselines.ddpg_lfd import DDPGLfD, PrioritisedReplay
from early.baselines.i_arld import IARLDTeacher, StateQuery
from early.config import DDPGLfDConfig, IARLDConfig, TrainConfig
from early.demo_store import DemoStore
from early.envs import NavEnv, load_task
from early.evaluate import Evaluator
from early.methods import METHODS, load_policy, upfront_demo_starts
from early.n_step import NStepAdder, n_step_transitions
from early.oracle import RRTStarOracle
from early.query import BernoulliQuery, CurrentQuery, EarlyQuery
from early.sac import SAC, SACConfig
from early.train import train
from early.trajectory import Trajectory, replay
from support import child_env

NEW_METHODS = ("ddpg-lfd", "i-arld", "gail", "bc", "early-bernoulli", "early-current")
UPFRONT = ("ddpg-lfd", "gail", "bc")


@pytest.fixture(autouse=True)
def private_cache(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))


def smoke_config(method: str) -> TrainConfig:
    # A short history makes the query rules fire within a few hundred steps; I-ARLD's
    # step budget is small enough that the last takeover is likely cut.
    return TrainConfig(
        task="nav-1",
        method=method,
        steps=300,
        seed=1,
        eval_every=100,
        eval_episodes=10,
        history=4,
        r_query=0.5,
        i_arld=IARLDConfig(history=20, ratio=0.1, takeover_steps=10, step_budget=25),
    )


@pytest.fixture(scope="module")
def smoke_runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("smoke")
    os.environ.setdefault("EARLY_TORCH_THREADS", "1")
    old_cache = os.environ.get("XDG_CACHE_HOME")
    os.environ["XDG_CACHE_HOME"] = str(root / "cache")
    try:
        runs = {}
        for method in NEW_METHODS:
            train(smoke_config(method), root / method)
            runs[method] = root / method
        return runs
    finally:
        if old_cache is None:
            os.environ.pop("XDG_CACHE_HOME")
        else:
            os.environ["XDG_CACHE_HOME"] = old_cache


def read_rows(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as file:
        return list(csv.DictReader(file))


# --------------------------------------------------------------------------- smoke trainings


def test_every_method_is_registered():
    assert set(METHODS) == {"early", "sac", "sac-lfd", *NEW_METHODS}


@pytest.mark.parametrize("method", NEW_METHODS)
def test_method_writes_a_valid_run_directory(method: str, smoke_runs: dict[str, Path]):
    run = smoke_runs[method]
    for name in ("config.json", "metrics.csv", "queries.csv", "summary.json", "demos.sqlite"):
        assert (run / name).is_file(), name
    config = json.loads((run / "config.json").read_text())["config"]
    assert TrainConfig.from_dict(config) == smoke_config(method)
    summary = json.loads((run / "summary.json").read_text())
    assert summary["method"] == method and summary["status"] == "completed"
    assert summary["env_steps"] == 300
    metrics = read_rows(run / "metrics.csv")
    assert [int(row["env_step"]) for row in metrics] == [100, 200, 300]
    for row in metrics:
        assert 0.0 <= float(row["success_rate"]) <= 1.0
    assert int(metrics[-1]["updates"]) > 0

    # queries.csv has a row per stored demo, with the demo's start.
    queries = read_rows(run / "queries.csv")
    store = DemoStore(run / "demos.sqlite")
    demos = store.load()
    store.close()
    assert len(queries) == len(demos) == summary["demos_used"] > 0
    assert sum(d.trajectory.length for d in demos) == summary["demo_steps"]
    for row, demo in zip(queries, demos, strict=True):
        assert row["query_id"] == demo.query_id
        start = demo.trajectory.initial_state
        assert (float(row["x"]), float(row["y"])) == pytest.approx(tuple(start[:2]), abs=1e-4)
        assert int(row["demo_length"]) == demo.trajectory.length


@pytest.mark.parametrize("method", UPFRONT)
def test_upfront_methods_use_the_60_uniform_demos(method: str, smoke_runs: dict[str, Path]):
    store = DemoStore(smoke_runs[method] / "demos.sqlite")
    demos = store.load()
    store.close()
    config = smoke_config(method)
    expected = upfront_demo_starts(config, load_task("nav-1"))
    assert len(demos) == config.demo_budget == 60
    starts = np.stack([d.trajectory.initial_state for d in demos])
    np.testing.assert_allclose(starts, expected, atol=1e-6)
    assert all(d.env_step == 0 and d.trajectory.success for d in demos)


def test_i_arld_takeovers_stay_within_their_budgets(smoke_runs: dict[str, Path]):
    run = smoke_runs["i-arld"]
    store = DemoStore(run / "demos.sqlite")
    demos = store.load()
    store.close()
    task = load_task("nav-1")
    lengths = [d.trajectory.length for d in demos]
    assert lengths and max(lengths) <= 10 and sum(lengths) <= 25
    for demo in demos:
        # Each takeover is a piece of a real episode: the oracle's actions from the state
        # the agent was in, through the exact dynamics.
        again = replay(task, demo.trajectory.initial_state, demo.trajectory.actions)
        np.testing.assert_array_equal(again.observations, demo.trajectory.observations)
    # Some takeover started mid-episode, not at one of the task's starts (y = 4).
    assert any(abs(float(d.trajectory.initial_state[1]) - 4.0) > 1e-6 for d in demos)


def test_ablations_query_with_the_early_columns(smoke_runs: dict[str, Path]):
    for method in ("early-bernoulli", "early-current"):
        rows = read_rows(smoke_runs[method] / "queries.csv")
        assert rows and all(row["query_id"].startswith("q") for row in rows)
        assert all(float(row["uncertainty"]) >= 0 and row["threshold"] != "" for row in rows)
    current = read_rows(smoke_runs["early-current"] / "queries.csv")
    # What is asked for is the roll-out's own start, so its uncertainty is the trigger's.
    assert all(row["uncertainty"] == row["trigger_uncertainty"] for row in current)


@pytest.mark.parametrize("method", NEW_METHODS)
def test_saved_policy_re_evaluates_to_the_last_score(method: str, smoke_runs: dict[str, Path]):
    run = smoke_runs[method]
    checkpoint = torch.load(run / "policy.pt", weights_only=False)
    task = load_task("nav-1")
    result = Evaluator(task, episodes=10).evaluate(load_policy(checkpoint, task))
    last = read_rows(run / "metrics.csv")[-1]
    assert result.success_rate == pytest.approx(float(last["success_rate"]))
    assert result.mean_return == pytest.approx(float(last["mean_return"]), rel=1e-5)


def test_train_without_inline_runs_other_methods_inline_with_a_note(tmp_path: Path):
    early = Path(sys.executable).parent / "early"
    env = child_env(tmp_path)
    args = ["train", "--method", "bc", "--steps", "100", "--eval-every", "100"]
    args += ["--eval-episodes", "5", "--run-dir", str(tmp_path / "bc")]
    result = subprocess.run(
        [str(early), *args], capture_output=True, text=True, timeout=300, env=env
    )
    assert result.returncode == 0, result.stderr
    assert "running bc inline" in result.stderr
    summary = json.loads((tmp_path / "bc" / "summary.json").read_text())
    assert summary["mode"] == "inline" and summary["method"] == "bc"


# --------------------------------------------------------------------------- DDPG-LfD


def hand_made_episode(terminated: bool) -> Trajectory:
    observations = np.arange(16, dtype=np.float32).reshape(4, 4)  # s0..s3
    return Trajectory(
        observations=observations,
        actions=np.zeros((3, 2), dtype=np.float32),
        rewards=np.array([1.0, 2.0, 3.0], dtype=np.float32),
        terminated=terminated,
        truncated=not terminated,
    )


def test_n_step_returns_of_a_terminated_episode():
    rows = n_step_transitions(hand_made_episode(terminated=True), n=2, gamma=0.5)
    np.testing.assert_allclose(rows["n_returns"], [1 + 0.5 * 2, 2 + 0.5 * 3, 3])
    np.testing.assert_allclose(rows["n_discounts"], [0.25, 0.0, 0.0])  # no bootstrap at the end
    obs = hand_made_episode(True).observations
    np.testing.assert_array_equal(rows["n_observations"], obs[[2, 3, 3]])
    np.testing.assert_allclose(rows["rewards"], [1, 2, 3])
    np.testing.assert_allclose(rows["terminated"], [0, 0, 1])


def test_n_step_returns_of_an_episode_shorter_than_n():
    ended = n_step_transitions(hand_made_episode(terminated=True), n=5, gamma=0.5)
    np.testing.assert_allclose(ended["n_returns"], [1 + 1 + 0.75, 2 + 1.5, 3])
    np.testing.assert_allclose(ended["n_discounts"], [0, 0, 0])
    # A time-limit ending still bootstraps, after the m < n steps that were left.
    cut = n_step_transitions(hand_made_episode(terminated=False), n=5, gamma=0.5)
    np.testing.assert_allclose(cut["n_returns"], [2.75, 3.5, 3])
    np.testing.assert_allclose(cut["n_discounts"], [0.125, 0.25, 0.5])
    np.testing.assert_array_equal(
        cut["n_observations"], hand_made_episode(False).observations[[3] * 3]
    )


def test_n_step_adder_streams_with_a_delay_of_n_minus_one():
    adder = NStepAdder(n=3, gamma=0.5)
    s = np.zeros(4, dtype=np.float32)
    a = np.zeros(2, dtype=np.float32)
    assert adder.add(s, a, 1.0, s, False, False) == []
    assert adder.add(s, a, 1.0, s, False, False) == []
    (first,) = adder.add(s, a, 1.0, s, False, False)
    assert first["n_returns"] == pytest.approx(1.75) and first["n_discounts"] == 0.125
    out = adder.add(s, a, 8.0, s, True, True)  # the episode ends: everything comes out
    assert [row["n_returns"] for row in out] == pytest.approx([1 + 0.5 + 2, 1 + 4, 8])
    assert not adder.pending


def rows_of(n: int, reward: float = 0.0) -> dict[str, np.ndarray]:
    episode = Trajectory(
        observations=np.ones((n + 1, 4), dtype=np.float32),
        actions=np.zeros((n, 2), dtype=np.float32),
        rewards=np.full(n, reward, dtype=np.float32),
        terminated=False,
        truncated=True,
    )
    return n_step_transitions(episode, n=3, gamma=0.9)


def test_demos_carry_a_priority_bonus_and_are_never_dropped():
    replay_ = PrioritisedReplay(capacity=8, alpha=1.0, epsilon=0.01, demo_bonus=0.5)
    replay_.add(rows_of(4), demo=True)
    replay_.add(rows_of(4), demo=False)
    assert replay_.demo.priorities[:4].tolist() == pytest.approx([1.5] * 4)  # max + bonus
    assert replay_.agent.priorities[:4].tolist() == pytest.approx([1.0] * 4)

    # The same TD priority leaves a demo ahead by exactly the bonus.
    index = torch.tensor([0, 4])  # a demo, then an agent transition
    replay_.update_priorities(index, torch.tensor([0.2, 0.2]))
    assert float(replay_.demo.priorities[0]) == pytest.approx(0.2 + 0.01 + 0.5)
    assert float(replay_.agent.priorities[0]) == pytest.approx(0.2 + 0.01)

    # With alpha = 1 the draw is proportional to the priorities.
    replay_.update_priorities(torch.arange(8), torch.zeros(8))
    probabilities = replay_.probabilities()
    assert float(probabilities[0] / probabilities[4]) == pytest.approx(0.51 / 0.01)
    index, weights, batch = replay_.sample(
        4000, beta=1.0, generator=torch.Generator().manual_seed(0)
    )
    assert float(batch["is_demo"].mean()) > 0.95
    assert float(weights.max()) == pytest.approx(1.0) and float(weights.min()) < 0.05

    # The agent's ring wraps; the demos stay.
    replay_.add(rows_of(20), demo=False)
    assert replay_.demo.size == 4 and replay_.agent.size == 8


def test_ddpg_lfd_learns_from_the_n_step_target():
    """An update moves Q(s0, a0) of a demo towards its (scaled) n-step return."""
    task = load_task("nav-1")
    torch.manual_seed(0)
    config = DDPGLfDConfig(batch_size=8, reward_scale=0.001, n_step=3, l2=0.0)
    agent = DDPGLfD(NavEnv(task).observation_space.high, config, capacity=100, seed=0)
    demo = RRTStarOracle(task).demonstrate(np.array([3.0, 4.0, 10.0, 16.0], dtype=np.float32))
    agent.add_demo(demo)
    generator = torch.Generator().manual_seed(0)
    losses = [agent.update(generator).critic for _ in range(300)]
    assert losses[-1] < losses[0]
    obs = torch.as_tensor(demo.observations[-2:-1])
    action = torch.as_tensor(demo.actions[-1:])
    with torch.no_grad():
        last_q = float(agent.q(obs, action))
    assert last_q == pytest.approx(1.0, rel=0.2)  # the goal step: its reward, no bootstrap


# --------------------------------------------------------------------------- I-ARLD


def test_takeover_budget_on_hand_made_uncertainties():
    rule = StateQuery(history=4, ratio=0.25, takeover_steps=10, step_budget=25)
    assert [rule.decide(u) for u in (1.0, 1.0, 1.0)] == [0, 0, 0]  # history not full yet
    assert rule.decide(5.0) == 10  # beats the threshold (the second largest, 1.0)
    rule.spend(10)
    assert rule.decide(0.5) == 0  # not uncertain enough
    assert rule.decide(9.0) == 10
    rule.spend(3)  # the episode ended after 3 of the 10 steps: only 3 are spent
    assert rule.used == 13
    assert rule.decide(9.5) == 10
    with pytest.raises(RuntimeError):
        rule.decide(9.9)  # not while a takeover runs
    rule.spend(10)
    assert rule.decide(10.0) == 2  # the last takeover is cut to what remains
    with pytest.raises(ValueError):
        rule.spend(3)  # more than granted
    rule.spend(2)
    assert rule.used == 25 and rule.remaining == 0
    assert rule.decide(100.0) == 0  # the budget is spent


def test_takeover_plans_from_a_mid_episode_state_and_is_cut():
    task = load_task("nav-2")
    sac = SAC(4, 2, NavEnv(task).observation_space.high, SACConfig())
    oracle = RRTStarOracle(task)
    teacher = IARLDTeacher(IARLDConfig(history=3, ratio=0.34, step_budget=13), oracle, sac.actor)
    teacher.rule.uncertainties.extend([0.0, 0.0])  # a history that any state beats
    state = np.array([7.3, 2.6, 17.0, 15.0], dtype=np.float32)  # somewhere mid-episode
    takeover = teacher.consider(state)
    assert takeover is not None and len(takeover.actions) == 10
    np.testing.assert_array_equal(takeover.actions, oracle.demonstrate(state).actions[:10])
    teacher.finish(takeover, 10)
    teacher.rule.uncertainties.extend([0.0, 0.0])
    cut = teacher.consider(state)
    assert cut is not None and len(cut.actions) == 3  # 13 - 10 left
    teacher.finish(cut, 3)
    assert teacher.consider(state) is None and teacher.takeovers == 2


# --------------------------------------------------------------------------- the ablations


def feed(rule: EarlyQuery, uncertainties: list[float]):
    features = [np.array([i, 4.0, 10.0, 16.0], dtype=np.float32) for i in range(len(uncertainties))]
    return [rule.decide(f, u) for f, u in zip(features, uncertainties, strict=True)]


def test_early_current_asks_for_the_current_roll_out():
    # history 4, ratio 0.5: the threshold is the third largest of the five entries.
    history = [5.0, 1.0, 1.0, 1.0, 4.0]
    early = feed(EarlyQuery(history=4, ratio=0.5, budget=60), history)[-1]
    current = feed(CurrentQuery(history=4, ratio=0.5, budget=60), history)[-1]
    assert early.threshold == current.threshold == 1.0
    assert early.feature[0] == 0.0 and early.feature_uncertainty == 5.0  # argmax of H
    assert current.feature[0] == 4.0 and current.feature_uncertainty == 4.0  # its own start
    quiet = feed(CurrentQuery(history=4, ratio=0.5, budget=60), [5.0, 1.0, 1.0, 1.0, 1.0])
    assert quiet[-1].feature is None  # not above the threshold: no query, as in EARLY


def test_early_bernoulli_ignores_the_uncertainty():
    uncertainties = [5.0, 1.0, 1.0, 1.0] + [0.0, 9.0] * 20
    coins = np.random.default_rng(7)
    decisions = feed(BernoulliQuery(4, 0.35, 60, np.random.default_rng(7)), uncertainties)
    assert all(d.feature is None for d in decisions[:4])  # history not full yet
    asked = [d.feature is not None for d in decisions[4:]]
    assert asked == [bool(coins.random() < 0.35) for _ in asked]
    assert any(asked) and not all(asked)
    # When it asks, it asks for the history's most uncertain start, as EARLY does.
    for i, d in enumerate(decisions[4:], start=4):
        if d.feature is not None:
            window = uncertainties[max(0, i - 4) : i + 1]
            assert d.feature_uncertainty == max(window)
    # The budget holds: ratio 1 asks after every roll-out until it is spent.
    always = feed(BernoulliQuery(4, 1.0, 3, np.random.default_rng(0)), [0.0] * 12)
    assert sum(d.feature is not None for d in always) == 3
