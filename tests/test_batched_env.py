"""BatchedNavEnv against NavEnv step for step, and the batched env's own episode bookkeeping."""

from __future__ import annotations

import numpy as np
import pytest

from early.envs import BUILTIN_TASKS, BatchedNavEnv, NavEnv, Task, dynamics, load_task, parse_task

NUM_ENVS = 64
NUM_STEPS = 300  # more than max_steps, so timid episodes truncate and restart

CUSTOM_TASK = parse_task(
    {
        "name": "slanted",
        "size": [20.0, 20.0],
        "goal_radius": 1.0,
        "max_steps": 200,
        "r_query": 0.5,
        "walls": [
            [[2.0, 2.0], [12.0, 12.0]],  # diagonal, through the start and goal regions
            [[14.0, 1.0], [14.0, 15.0]],  # vertical
            [[3.0, 15.0], [9.0, 15.0]],  # horizontal
        ],
        "start": {"x": [0.5, 19.5], "y": [0.5, 9.0]},
        "goal": {"x": [0.5, 19.5], "y": [6.0, 19.5]},
    }
)
TASKS = {name: load_task(name) for name in BUILTIN_TASKS} | {"custom": CUSTOM_TASK}


def mixed_actions(rng: np.random.Generator, states: np.ndarray) -> np.ndarray:
    """float64 actions from three kinds of agent, by index modulo 3.

    Wild agents act uniformly in [-3, 3]^2 (mostly clipped), timid ones barely move
    (so they reach the time limit) and seekers head for the goal with noise (so they
    reach it or hit a wall on the way).
    """
    n = len(states)
    kind = np.arange(n) % 3
    wild = rng.uniform(-3.0, 3.0, size=(n, 2))
    timid = rng.uniform(-0.005, 0.005, size=(n, 2))
    seek = 2.0 * (states[:, 2:] - states[:, :2]) + rng.normal(0.0, 0.3, size=(n, 2))
    return np.where((kind == 0)[:, None], wild, np.where((kind == 1)[:, None], timid, seek))


def step_singles(
    envs: list[NavEnv], actions: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Step each single env with its row of ``actions`` and stack the results."""
    results = [env.step(action) for env, action in zip(envs, actions, strict=True)]
    obs = np.stack([r[0] for r in results])
    rewards = np.array([r[1] for r in results])
    terminated = np.array([r[2] for r in results])
    truncated = np.array([r[3] for r in results])
    return obs, rewards, terminated, truncated


def reset_singles(envs: list[NavEnv], states: np.ndarray) -> np.ndarray:
    return np.stack(
        [env.reset(options={"initial_state": s})[0] for env, s in zip(envs, states, strict=True)]
    )


def started_batch(states: list[list[float]], task: str = "nav-1") -> BatchedNavEnv:
    env = BatchedNavEnv(task, num_envs=len(states), seed=0)
    env.reset(initial_states=np.array(states))
    return env


# --- equivalence with the single env -----------------------------------------------------------


@pytest.mark.parametrize("task_name", list(TASKS))
def test_batched_env_matches_single_envs_step_for_step(task_name: str) -> None:
    task: Task = TASKS[task_name]
    rng = np.random.default_rng(1234)
    singles = [NavEnv(task) for _ in range(NUM_ENVS)]
    batched = BatchedNavEnv(task, num_envs=NUM_ENVS, seed=0)
    starts = task.sample_initial_states(rng, NUM_ENVS)
    assert np.array_equal(batched.reset(initial_states=starts), reset_singles(singles, starts))
    obs = starts
    goals = collisions = truncations = 0

    for _ in range(NUM_STEPS):
        actions = mixed_actions(rng, obs)
        want_obs, want_rewards, want_terminated, want_truncated = step_singles(singles, actions)
        obs, rewards, terminated, truncated = batched.step(actions)
        assert np.array_equal(obs, want_obs)
        assert np.array_equal(rewards, want_rewards)
        assert np.array_equal(terminated, want_terminated)
        assert np.array_equal(truncated, want_truncated)

        goals += int(np.sum(rewards == 1000.0))
        collisions += int(np.sum(rewards == -1000.0))
        truncations += int(np.sum(truncated))
        ended = terminated | truncated
        if ended.any():
            fresh = task.sample_initial_states(rng, int(ended.sum()))
            obs = batched.reset(initial_states=fresh, mask=ended)
            want_obs[ended] = reset_singles(
                [e for e, d in zip(singles, ended, strict=True) if d], fresh
            )
            assert np.array_equal(obs, want_obs)

    # every kind of ending happened, so the comparison covered them all
    assert goals > 0
    assert collisions > 0
    assert truncations > 0


def test_batched_env_accepts_float32_and_float64_actions_alike() -> None:
    states = [[2.0, 4.0, 10.0, 16.0], [14.0, 9.5, 10.0, 16.0]]
    actions = np.array([[0.1, 0.3], [5.0, -0.7]])
    as_64, as_32 = started_batch(states), started_batch(states)
    assert np.array_equal(as_64.step(actions)[0], as_32.step(actions.astype(np.float32))[0])


# --- episode bookkeeping -----------------------------------------------------------------------


def test_no_episode_runs_before_the_first_reset() -> None:
    env = BatchedNavEnv("nav-1", num_envs=4, seed=0)
    assert env.done.all()
    _, rewards, terminated, truncated = env.step(np.zeros((4, 2)))
    assert np.array_equal(rewards, np.zeros(4))
    assert not terminated.any() and not truncated.any()


def test_terminated_episode_stays_frozen_with_reward_zero() -> None:
    # the first episode hits the wall at once, the second moves freely
    env = started_batch([[10.0, 9.5, 10.0, 16.0], [2.0, 4.0, 10.0, 16.0]])
    up = np.array([[0.0, 1.0], [0.0, 1.0]])
    obs, rewards, terminated, _ = env.step(up)
    assert np.array_equal(rewards, [-1000.0, -1.0])
    assert np.array_equal(terminated, [True, False])
    for k in range(2, 6):
        obs, rewards, terminated, truncated = env.step(up)
        assert np.array_equal(obs[0], np.array([10.0, 9.5, 10.0, 16.0], dtype=np.float32))
        assert np.array_equal(obs[1], np.array([2.0, 4.0 + k, 10.0, 16.0], dtype=np.float32))
        assert np.array_equal(rewards, [0.0, -1.0])
        assert not terminated.any() and not truncated.any()
    assert np.array_equal(env.done, [True, False])
    assert np.array_equal(env.steps, [1, 5])


def test_truncated_episode_stays_frozen_with_reward_zero() -> None:
    env = started_batch([[3.0, 4.0, 10.0, 16.0], [6.0, 4.0, 10.0, 16.0]])
    still = np.zeros((2, 2))
    for _ in range(199):
        env.step(still)
    _, rewards, terminated, truncated = env.step(still)
    assert np.array_equal(rewards, [-1.0, -1.0])
    assert np.array_equal(truncated, [True, True])
    assert not terminated.any()
    obs, rewards, _, truncated = env.step(np.ones((2, 2)))
    assert np.array_equal(rewards, [0.0, 0.0])
    assert not truncated.any()
    assert np.array_equal(obs[:, :2], [[3.0, 4.0], [6.0, 4.0]])
    assert np.array_equal(env.steps, [200, 200])


def test_reset_with_mask_restarts_only_the_masked_episodes() -> None:
    env = started_batch([[10.0, 9.5, 10.0, 16.0], [2.0, 4.0, 10.0, 16.0], [14.0, 9.5, 10.0, 16.0]])
    env.step(np.array([[0.0, 1.0], [0.0, 1.0], [0.0, 1.0]]))  # the first one collides
    assert np.array_equal(env.done, [True, False, False])
    obs = env.reset(initial_states=np.array([[4.0, 4.0, 10.0, 16.0]]), mask=[True, False, False])
    assert np.array_equal(
        obs,
        np.array(
            [[4.0, 4.0, 10.0, 16.0], [2.0, 5.0, 10.0, 16.0], [14.0, 10.5, 10.0, 16.0]],
            dtype=np.float32,
        ),
    )
    assert np.array_equal(env.done, [False, False, False])
    assert np.array_equal(env.steps, [0, 1, 1])
    _, rewards, _, _ = env.step(np.array([[1.0, 0.0], [1.0, 0.0], [1.0, 0.0]]))
    assert np.array_equal(rewards, [-1.0, -1.0, -1.0])


def test_reset_with_mask_samples_fresh_starts_for_the_masked_episodes_only() -> None:
    env = BatchedNavEnv("nav-3", num_envs=6, seed=3)
    before = env.reset()
    mask = np.array([True, False, True, False, False, True])
    after = env.reset(mask=mask)
    assert np.array_equal(after[~mask], before[~mask])
    assert not np.any(np.all(after[mask] == before[mask], axis=1))
    assert np.all((after[:, 1] >= 1.0) & (after[:, 1] <= 8.0))


def test_reset_without_mask_restarts_every_episode() -> None:
    env = started_batch([[10.0, 9.5, 10.0, 16.0], [2.0, 4.0, 10.0, 16.0]])
    env.step(np.array([[0.0, 1.0], [0.0, 1.0]]))
    env.reset(initial_states=np.array([[1.0, 1.0, 10.0, 16.0], [2.0, 2.0, 10.0, 16.0]]))
    assert not env.done.any()
    assert np.array_equal(env.steps, [0, 0])


def test_same_seed_gives_the_same_sampled_starts() -> None:
    first = BatchedNavEnv("nav-2", num_envs=50, seed=11).reset()
    second = BatchedNavEnv("nav-2", num_envs=50, seed=11).reset()
    other = BatchedNavEnv("nav-2", num_envs=50, seed=12).reset()
    assert np.array_equal(first, second)
    assert not np.array_equal(first, other)


def test_sampled_starts_follow_the_task_distribution() -> None:
    starts = BatchedNavEnv("nav-1", num_envs=500, seed=0).reset()
    assert starts.dtype == np.float32
    assert np.all((starts[:, 0] >= 0.01) & (starts[:, 0] <= 19.99))
    assert np.all(starts[:, 1] == 4.0)
    assert np.all(starts[:, 2:] == (10.0, 16.0))


@pytest.mark.parametrize(
    ("state", "message"),
    [
        ([10.0, 10.0, 10.0, 16.0], "lies on a wall"),
        ([0.0, 5.0, 10.0, 16.0], "not strictly inside"),
        ([5.0, float("nan"), 10.0, 16.0], "4 finite numbers"),
    ],
)
def test_invalid_initial_state_raises_value_error(state: list[float], message: str) -> None:
    env = BatchedNavEnv("nav-1", num_envs=2, seed=0)
    with pytest.raises(ValueError, match=f"invalid initial state: .*{message}"):
        env.reset(initial_states=np.array([[2.0, 4.0, 10.0, 16.0], state]))


@pytest.mark.parametrize("name", BUILTIN_TASKS)
def test_the_batch_start_check_agrees_with_the_one_that_says_why(name: str) -> None:
    task = load_task(name)
    states = np.random.default_rng(0).uniform(-2.0, 22.0, (5000, 4))
    states[::97] = np.nan
    states[::89, 1] = np.inf
    ends = task.wall_array.reshape(-1, 2)
    states[: len(ends), :2] = ends  # on a wall...
    states[: len(ends), 2:] = task.sample_initial_states(np.random.default_rng(1), 1)[0, 2:]
    expected = [dynamics.invalid_start_reason(task, s) is None for s in states]
    assert dynamics.valid_starts(task, states).tolist() == expected
    assert 0 < sum(expected) < len(states)
    assert not any(expected[: len(ends)])  # ...with a goal that is fine


def test_rejected_reset_leaves_the_episodes_unchanged() -> None:
    env = started_batch([[2.0, 4.0, 10.0, 16.0], [3.0, 4.0, 10.0, 16.0]])
    env.step(np.array([[0.0, 1.0], [0.0, 1.0]]))
    with pytest.raises(ValueError):
        env.reset(initial_states=np.array([[6.0, 4.0, 10.0, 16.0], [10.0, 10.0, 10.0, 16.0]]))
    assert np.array_equal(env.states[:, :2], [[2.0, 5.0], [3.0, 5.0]])
    assert np.array_equal(env.steps, [1, 1])
