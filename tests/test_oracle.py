"""The RRT* oracle against the real OMPL: valid, short, reproducible and quiet demos."""

from __future__ import annotations

import hashlib
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

import early.oracle as oracle_module
from early.envs import BUILTIN_TASKS, NavEnv, Task, load_task
from early.envs.dynamics import GOAL_REWARD
from early.oracle import (
    Demonstrator,
    OracleConfig,
    OracleError,
    RRTStarOracle,
    Trajectory,
    replay,
)

REPO = Path(__file__).resolve().parents[1]

CUSTOM_TASK = """
name = "diagonal"
size = [20.0, 20.0]
goal_radius = 1.0
max_steps = 200
r_query = 0.5
walls = [[[2.0, 6.0], [12.0, 14.0]], [[15.0, 3.0], [15.0, 19.0]]]

[start]
x = [0.01, 19.99]
y = [0.01, 19.99]

[goal]
x = [0.01, 19.99]
y = [0.01, 19.99]
"""

# The goal sits in a closed square room: no demo can exist.
ENCLOSED_TASK = """
name = "enclosed"
size = [20.0, 20.0]
goal_radius = 1.0
max_steps = 200
r_query = 0.5
walls = [
    [[8.0, 12.0], [12.0, 12.0]],
    [[12.0, 12.0], [12.0, 16.0]],
    [[12.0, 16.0], [8.0, 16.0]],
    [[8.0, 16.0], [8.0, 12.0]],
]

[start]
x = [1.0, 19.0]
y = [2.0, 6.0]

[goal]
x = [10.0, 10.0]
y = [14.0, 14.0]
"""

# Starts a hair from the border, at the wall ends and in the gaps of the nav maps, with goals
# anywhere (these are valid NavEnv initial states even where the task's sampler never goes).
EDGE_STATES = [
    (0.01, 4.0, 10.0, 16.0),
    (19.99, 4.0, 10.0, 16.0),
    (0.01, 4.0, 0.01, 16.0),
    (19.99, 4.0, 0.01, 16.0),
    (0.01, 0.01, 19.99, 19.99),
    (19.99, 19.99, 0.01, 0.01),
    (4.99, 10.0, 10.0, 16.0),
    (5.0, 9.99, 10.0, 16.0),
    (13.0, 9.999, 14.0, 16.0),
    (13.01, 10.0, 6.0, 12.0),
    (14.0, 10.0, 1.0, 19.0),
    (14.99, 10.0, 10.0, 10.01),
    (15.0, 9.99, 1.0, 12.0),
    (17.001, 10.0, 5.0, 12.0),
    (17.0, 10.001, 19.0, 1.0),
    (9.0, 9.9, 9.0, 11.5),
    (16.0, 9.999, 16.0, 10.001),  # goal disc reached in one step, across the wall
    (0.01, 10.0, 19.99, 10.0),
]


def assert_valid_demo(task: Task, query: np.ndarray, demo: Trajectory) -> None:
    """A successful episode from exactly ``query`` that NavEnv reproduces step for step."""
    query = np.asarray(query, dtype=np.float32)
    assert demo.success
    assert np.array_equal(demo.initial_state, query)
    assert 1 <= demo.length <= task.max_steps
    assert demo.observations.shape == (demo.length + 1, 4)
    assert demo.observations.dtype == np.float32 and demo.actions.dtype == np.float32
    assert np.all(np.abs(demo.actions) <= 1.0)
    assert np.all(np.linalg.norm(demo.actions.astype(np.float64), axis=1) <= 1.0 + 1e-6)
    env = NavEnv(task)
    obs, _ = env.reset(options={"initial_state": query})
    assert np.array_equal(obs, demo.observations[0])
    for t, action in enumerate(demo.actions):
        obs, reward, terminated, truncated, info = env.step(action)
        assert np.array_equal(obs, demo.observations[t + 1])
        assert reward == demo.rewards[t]
        last = t == demo.length - 1
        assert terminated == last and not truncated
    assert info["is_success"] and reward == GOAL_REWARD


def demo_digest(demos: list[Trajectory]) -> str:
    return hashlib.sha256(
        b"".join(d.observations.tobytes() + d.actions.tobytes() for d in demos)
    ).hexdigest()


@pytest.mark.parametrize("name", BUILTIN_TASKS)
def test_demos_from_random_starts_succeed(name: str) -> None:
    task = load_task(name)
    oracle = RRTStarOracle(task, OracleConfig(seed=1))
    assert isinstance(oracle, Demonstrator)
    for query in task.sample_initial_states(np.random.default_rng(7), 30):
        assert_valid_demo(task, query, oracle.demonstrate(query))


def test_demos_are_short() -> None:
    # From (2, 4) to (10, 16) on nav-1 the way round the left end of the long wall is
    # |(2,4)-(4.9,9)| + |(4.9,9)-(4.9,11)| + |(4.9,11)-(10,16)| = 14.92 with the wall grown
    # by 1, i.e. 14 steps to get within 1 of the goal; the demo takes no more than one extra.
    task = load_task("nav-1")
    demo = RRTStarOracle(task).demonstrate(np.array([2.0, 4.0, 10.0, 16.0], np.float32))
    assert demo.success and demo.length <= 15
    # A clear straight line is taken as is: (14, 4) -> (14, 15.5) through the gap, 11 steps.
    demo = RRTStarOracle(task).demonstrate(np.array([14.0, 4.0, 14.0, 15.5], np.float32))
    assert demo.success and demo.length == 11
    assert np.allclose(demo.actions[:, 0], 0.0)


@pytest.mark.parametrize("state", EDGE_STATES, ids=[str(s) for s in EDGE_STATES])
def test_demos_from_the_border_and_next_to_walls(state: tuple[float, ...]) -> None:
    task = load_task("nav-3")
    query = np.array(state, dtype=np.float32)
    assert_valid_demo(task, query, RRTStarOracle(task).demonstrate(query))


def test_custom_task_file(tmp_path: Path) -> None:
    path = tmp_path / "diagonal.toml"
    path.write_text(CUSTOM_TASK)
    task = load_task(path)
    oracle = RRTStarOracle(task, OracleConfig(seed=2))
    queries = list(task.sample_initial_states(np.random.default_rng(0), 20))
    # Either side of the diagonal wall and of the vertical wall, and along them.
    queries += [
        np.array(s, np.float32)
        for s in [
            (3.0, 9.0, 11.0, 9.0),
            (14.9, 10.0, 15.1, 10.0),
            (7.0, 10.01, 7.0, 9.99),
            (1.0, 1.0, 19.0, 19.0),
            (14.99, 2.0, 19.99, 19.99),
        ]
    ]
    for query in queries:
        assert_valid_demo(task, query, oracle.demonstrate(query))


def test_same_seed_same_demos_in_one_process() -> None:
    task = load_task("nav-2")
    queries = task.sample_initial_states(np.random.default_rng(3), 8)
    first = [RRTStarOracle(task, OracleConfig(seed=5)).demonstrate(q) for q in queries]
    # Interleave another oracle with another seed: OMPL's RNG is process-wide, so this would
    # shift the random streams if the oracle did not re-seed for every query.
    same, other = RRTStarOracle(task, OracleConfig(seed=5)), RRTStarOracle(task)
    second = []
    for query in queries:
        other.demonstrate(query)
        second.append(same.demonstrate(query))
    for a, b in zip(first, second, strict=True):
        assert np.array_equal(a.observations, b.observations)
        assert np.array_equal(a.actions, b.actions)
        assert np.array_equal(a.rewards, b.rewards)


def raw_plans(seeds: list[int]) -> list[list[tuple[float, float]]]:
    """RRT*'s own paths, before the shortcuts (which often erase what the seed changed)."""
    task = load_task("nav-1")
    geometry = oracle_module._Geometry(task, 1.0, 0.1, 0.5)
    return [
        oracle_module._rrt_star(task, geometry, (2.0, 4.0), (10.0, 16.0), seed, 300, 60.0)
        for seed in seeds
    ]


def test_planner_is_seeded_per_query() -> None:
    # The demos are robust to the planner's randomness; its raw paths are not, so they show
    # that re-seeding works: the same seed gives the same path, whatever was planned before.
    first, other, again = raw_plans([7, 8, 7])
    assert first is not None and first == again
    assert other != first


DETERMINISM_SCRIPT = """
import hashlib, sys
import numpy as np
from early.envs import load_task
from early.oracle import OracleConfig, RRTStarOracle
from tests.test_oracle import raw_plans
task = load_task("nav-3")
oracle = RRTStarOracle(task, OracleConfig(seed=11))
demos = [oracle.demonstrate(q) for q in task.sample_initial_states(np.random.default_rng(4), 8)]
digest = hashlib.sha256(
    b"".join(d.observations.tobytes() + d.actions.tobytes() for d in demos)
).hexdigest()
open(sys.argv[1], "w").write(digest + repr(raw_plans([7, 8])))
"""


def run_script(script: str, *args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-c", textwrap.dedent(script), *args],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
    )


def test_same_seed_same_demos_across_processes(tmp_path: Path) -> None:
    task = load_task("nav-3")
    oracle = RRTStarOracle(task, OracleConfig(seed=11))
    queries = task.sample_initial_states(np.random.default_rng(4), 8)
    here = demo_digest([oracle.demonstrate(q) for q in queries]) + repr(raw_plans([7, 8]))
    out = tmp_path / "digest.txt"
    result = run_script(DETERMINISM_SCRIPT, str(out))
    assert result.returncode == 0, result.stderr
    assert out.read_text() == here


QUIET_SCRIPT = """
import numpy as np
from early.oracle import RRTStarOracle
from early.envs import load_task
task = load_task("nav-1")
oracle = RRTStarOracle(task)  # kept alive until the interpreter exits
demo = oracle.demonstrate(np.array([2.0, 4.0, 10.0, 16.0], dtype=np.float32))  # needs RRT*
assert demo.success
"""


def test_oracle_prints_nothing() -> None:
    # No OMPL log lines while planning, no nanobind "leaked instance" report at exit.
    result = run_script(QUIET_SCRIPT)
    assert result.returncode == 0, result.stderr
    assert result.stdout == ""
    assert result.stderr == ""


def test_impossible_query_raises_in_bounded_time(tmp_path: Path) -> None:
    path = tmp_path / "enclosed.toml"
    path.write_text(ENCLOSED_TASK)
    oracle = RRTStarOracle(load_task(path))
    begin = time.perf_counter()
    with pytest.raises(OracleError, match="no demo"):
        oracle.demonstrate(np.array([3.0, 3.0, 10.0, 14.0], np.float32))
    assert time.perf_counter() - begin < 20.0


def test_invalid_start_is_rejected() -> None:
    task = load_task("nav-1")
    with pytest.raises(ValueError, match="on a wall"):
        RRTStarOracle(task).demonstrate(np.array([6.0, 10.0, 10.0, 16.0], np.float32))
    with pytest.raises(ValueError, match="not strictly inside"):
        RRTStarOracle(task).demonstrate(np.array([0.0, 4.0, 10.0, 16.0], np.float32))


def test_replay_stops_at_the_end_of_the_episode() -> None:
    task = load_task("nav-1")
    start = np.array([10.0, 14.5, 10.0, 16.0], np.float32)
    demo = replay(task, start, np.array([[0.0, 1.0], [0.0, 1.0], [0.0, 1.0]], np.float32))
    assert demo.length == 1 and demo.success and demo.terminated
    crash = replay(task, np.array([6.0, 9.5, 10.0, 16.0], np.float32), [[0.0, 1.0]])
    assert crash.length == 1 and crash.terminated and not crash.success
    assert np.array_equal(crash.observations[1], crash.observations[0])
