"""The single nav environment against the SPEC dynamics, with hand-made exact cases.

Built-in maps (nav-1/2/3) have two horizontal walls at y = 10, x in [5, 13] and
[15, 17]. Most cases start from a chosen state via ``reset(options={"initial_state": ...})``;
the state carries its own goal, so a case can place the goal wherever it needs.
"""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import early  # noqa: F401  (registers the gymnasium ids)
from early.envs import BUILTIN_TASKS, NavEnv, Task, load_task
from early.envs.dynamics import segments_touch
from early.envs.render import AGENT, GOAL

BUILTIN_IDS = ("early/Nav1-v0", "early/Nav2-v0", "early/Nav3-v0")
FAR_GOAL = (18.0, 18.0)  # a goal no case below comes near
StepResult = tuple[np.ndarray, float, bool, bool, dict[str, Any]]

CUSTOM_TASK_TOML = """
name = "slanted"
size = [20.0, 20.0]
goal_radius = 1.0
max_steps = 200
r_query = 0.5
# a diagonal wall on the line y = x and a vertical wall at x = 14
walls = [[[2.0, 2.0], [6.0, 6.0]], [[14.0, 2.0], [14.0, 8.0]]]

[start]
x = [0.5, 19.5]
y = [0.5, 1.5]

[goal]
x = [18.0, 18.0]
y = [18.0, 18.0]
"""


def obs(*values: float) -> np.ndarray:
    """An expected observation, as the env's float32."""
    return np.array(values, dtype=np.float32)


def started(
    x: float, y: float, goal: tuple[float, float] = FAR_GOAL, task: Task | str = "nav-1"
) -> NavEnv:
    """A fresh env reset to the given start and goal."""
    env = NavEnv(task)
    env.reset(options={"initial_state": [x, y, *goal]})
    return env


def move(
    x: float,
    y: float,
    action: tuple[float, float],
    goal: tuple[float, float] = FAR_GOAL,
    task: Task | str = "nav-1",
) -> StepResult:
    """One step of ``action`` from ``(x, y)``."""
    return started(x, y, goal, task).step(np.array(action, dtype=np.float32))


def assert_free(result: StepResult, x: float, y: float, goal: tuple[float, float]) -> None:
    """The move went through: the agent is at ``(x, y)``, reward -1, episode running."""
    observation, reward, terminated, truncated, info = result
    assert np.array_equal(observation, obs(x, y, *goal))
    assert observation.dtype == np.float32
    assert (reward, terminated, truncated) == (-1.0, False, False)
    assert info["is_success"] is False


def assert_collided(result: StepResult, x: float, y: float, goal: tuple[float, float]) -> None:
    """The move collided: the agent stayed at ``(x, y)``, reward -1000, terminated."""
    observation, reward, terminated, truncated, info = result
    assert np.array_equal(observation, obs(x, y, *goal))
    assert (reward, terminated, truncated) == (-1000.0, True, False)
    assert info["is_success"] is False


def assert_reached(result: StepResult, x: float, y: float, goal: tuple[float, float]) -> None:
    """The move reached the goal: the agent is at ``(x, y)``, reward +1000, terminated."""
    observation, reward, terminated, truncated, info = result
    assert np.array_equal(observation, obs(x, y, *goal))
    assert (reward, terminated, truncated) == (1000.0, True, False)
    assert info["is_success"] is True


def custom_task(tmp_path: Path) -> Task:
    path = tmp_path / "slanted.toml"
    path.write_text(CUSTOM_TASK_TOML)
    return load_task(path)


def resets(env: gym.Env, seed: int, n: int) -> np.ndarray:
    """``n`` successive initial observations after one seeded reset."""
    first, _ = env.reset(seed=seed)
    return np.stack([first] + [env.reset()[0] for _ in range(n - 1)])


# --- free moves and the built-in walls ---------------------------------------------------------


def test_free_move_adds_the_action_and_costs_one() -> None:
    assert_free(move(2.0, 4.0, (0.5, -0.25)), 2.5, 3.75, FAR_GOAL)


def test_crossing_the_wall_from_below_collides_and_stays() -> None:
    assert_collided(move(10.0, 9.5, (0.0, 1.0)), 10.0, 9.5, FAR_GOAL)


def test_crossing_the_wall_from_above_collides_and_stays() -> None:
    assert_collided(move(10.0, 10.5, (0.0, -1.0)), 10.0, 10.5, FAR_GOAL)


def test_diagonal_crossing_of_the_second_wall_collides() -> None:
    assert_collided(move(15.5, 9.5, (1.0, 1.0)), 15.5, 9.5, FAR_GOAL)


def test_ending_exactly_on_the_wall_collides() -> None:
    assert_collided(move(10.0, 9.5, (0.0, 0.5)), 10.0, 9.5, FAR_GOAL)


def test_ending_exactly_on_a_wall_endpoint_collides() -> None:
    assert_collided(move(12.5, 9.5, (0.5, 0.5)), 12.5, 9.5, FAR_GOAL)


def test_passing_exactly_through_a_wall_endpoint_collides() -> None:
    # (4.5, 9.5) -> (5.5, 10.5) goes through the left end (5, 10) of the first wall
    assert_collided(move(4.5, 9.5, (1.0, 1.0)), 4.5, 9.5, FAR_GOAL)


def test_crossing_through_the_middle_gap_is_free() -> None:
    assert_free(move(14.0, 9.5, (0.0, 1.0)), 14.0, 10.5, FAR_GOAL)


def test_crossing_through_the_outer_gaps_is_free() -> None:
    assert_free(move(4.5, 9.5, (0.0, 1.0)), 4.5, 10.5, FAR_GOAL)
    assert_free(move(17.5, 10.5, (0.0, -1.0)), 17.5, 9.5, FAR_GOAL)


def test_passing_just_beside_a_wall_end_is_free() -> None:
    # (4.0, 9.5) -> (5.0, 10.5) crosses y = 10 at x = 4.5, left of the wall
    assert_free(move(4.0, 9.5, (1.0, 1.0)), 5.0, 10.5, FAR_GOAL)


def test_sliding_along_the_wall_line_outside_the_wall_is_free() -> None:
    assert_free(move(1.0, 10.0, (1.0, 0.0)), 2.0, 10.0, FAR_GOAL)
    assert_free(move(13.5, 10.0, (1.0, 0.0)), 14.5, 10.0, FAR_GOAL)


def test_sliding_along_the_wall_line_into_the_wall_collides() -> None:
    assert_collided(move(4.5, 10.0, (1.0, 0.0)), 4.5, 10.0, FAR_GOAL)
    assert_collided(move(13.5, 10.0, (-1.0, 0.0)), 13.5, 10.0, FAR_GOAL)


def test_sliding_along_the_wall_line_up_to_a_wall_endpoint_collides() -> None:
    assert_collided(move(14.0, 10.0, (1.0, 0.0)), 14.0, 10.0, FAR_GOAL)


def plain_segments_touch(p: np.ndarray, q: np.ndarray, walls: np.ndarray) -> np.ndarray:
    """The textbook test, one move and one wall at a time, every case always checked."""

    def orientation(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> float:
        return float(np.sign((b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])))

    def within(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> bool:
        return bool(min(a[0], b[0]) <= c[0] <= max(a[0], b[0])) and bool(
            min(a[1], b[1]) <= c[1] <= max(a[1], b[1])
        )

    hits = []
    for start, end in zip(p.astype(np.float64), q.astype(np.float64), strict=True):
        hit = False
        for a, b in walls:
            o1, o2 = orientation(start, end, a), orientation(start, end, b)
            o3, o4 = orientation(a, b, start), orientation(a, b, end)
            hit |= (o1 * o2 < 0 and o3 * o4 < 0) or (
                (o1 == 0 and within(start, end, a))
                or (o2 == 0 and within(start, end, b))
                or (o3 == 0 and within(a, b, start))
                or (o4 == 0 and within(a, b, end))
            )
        hits.append(hit)
    return np.array(hits)


@pytest.mark.parametrize("batch", [1, 7, 400])
def test_wall_test_agrees_with_the_plain_one_on_grid_points(batch: int) -> None:
    """Moves between points of a half-unit grid around the walls: many of them collinear
    with a wall or ending on one, which the batched test only checks when it must."""
    rng = np.random.default_rng(batch)
    walls = np.concatenate(
        [load_task("nav-1").wall_array, [[[2.0, 2.0], [6.0, 6.0]], [[14.0, 2.0], [14.0, 8.0]]]]
    )
    touched = 0
    for _ in range(2000 // batch + 1):
        p = rng.integers(0, 41, size=(batch, 2)).astype(np.float32) / 2
        q = p + rng.integers(-2, 3, size=(batch, 2)).astype(np.float32) / 2
        expected = plain_segments_touch(p, q, walls)
        assert np.array_equal(segments_touch(p, q, walls), expected)
        touched += int(expected.sum())
    assert touched > 20  # the draw does reach the walls


# --- border and actions ------------------------------------------------------------------------


def test_landing_exactly_on_the_left_border_collides_and_stays() -> None:
    assert_collided(move(0.5, 5.0, (-0.5, 0.0)), 0.5, 5.0, FAR_GOAL)


def test_landing_exactly_on_the_top_border_collides_and_stays() -> None:
    assert_collided(move(5.0, 19.5, (0.0, 0.5)), 5.0, 19.5, FAR_GOAL)


def test_moving_past_the_border_collides_and_stays() -> None:
    assert_collided(move(19.5, 0.5, (1.0, -1.0)), 19.5, 0.5, FAR_GOAL)


def test_moving_next_to_the_border_is_free() -> None:
    assert_free(move(0.75, 19.0, (-0.5, 0.5)), 0.25, 19.5, FAR_GOAL)


def test_actions_are_clipped_to_unit_box() -> None:
    assert_free(move(2.0, 4.0, (5.0, 0.0)), 3.0, 4.0, FAR_GOAL)
    assert_free(move(2.0, 4.0, (-5.0, 3.0)), 1.0, 5.0, FAR_GOAL)


# --- goal --------------------------------------------------------------------------------------


def test_reaching_the_goal_gives_success_and_moves_the_agent() -> None:
    assert_reached(move(10.0, 15.0, (0.0, 1.0), goal=(10.0, 16.0)), 10.0, 16.0, (10.0, 16.0))


def test_goal_at_distance_exactly_the_radius_counts() -> None:
    # (10, 14) -> (10, 15) ends exactly 1.0 from the goal (10, 16)
    assert_reached(move(10.0, 14.0, (0.0, 1.0), goal=(10.0, 16.0)), 10.0, 15.0, (10.0, 16.0))


def test_goal_just_beyond_the_radius_does_not_count() -> None:
    assert_free(move(10.0, 13.75, (0.0, 1.0), goal=(10.0, 16.0)), 10.0, 14.75, (10.0, 16.0))


def test_goal_is_checked_before_a_wall_collision() -> None:
    # the move crosses the wall at (10, 10) but ends inside the goal disc just above it
    result = move(10.0, 9.5, (0.0, 1.0), goal=(10.0, 10.5))
    assert_reached(result, 10.0, 10.5, (10.0, 10.5))


def test_goal_is_checked_before_a_border_collision() -> None:
    result = move(10.0, 19.5, (0.0, 0.5), goal=(10.0, 19.5))
    assert_reached(result, 10.0, 20.0, (10.0, 19.5))


def test_default_nav1_episode_reaches_its_fixed_goal_with_success_info() -> None:
    env = gym.make("early/Nav1-v0")
    env.reset(options={"initial_state": [14.0, 4.0, 10.0, 16.0]})
    # up through the middle gap, then left to the goal
    actions = [(0.0, 1.0)] * 11 + [(-1.0, 0.0)] * 4
    results = [env.step(np.array(a, dtype=np.float32)) for a in actions]
    assert [r[1] for r in results] == [-1.0] * 14 + [1000.0]
    assert [r[4]["is_success"] for r in results] == [False] * 14 + [True]
    assert np.array_equal(results[-1][0], obs(10.0, 15.0, 10.0, 16.0))


# --- time limit --------------------------------------------------------------------------------


def test_truncates_on_step_200_and_not_before() -> None:
    env = started(3.0, 4.0)
    for _ in range(199):
        _, reward, terminated, truncated, _ = env.step(np.zeros(2, dtype=np.float32))
        assert (reward, terminated, truncated) == (-1.0, False, False)
    observation, reward, terminated, truncated, info = env.step(np.zeros(2, dtype=np.float32))
    assert (reward, terminated, truncated) == (-1.0, False, True)
    assert info["is_success"] is False
    assert np.array_equal(observation, obs(3.0, 4.0, *FAR_GOAL))


def test_reaching_the_goal_on_the_last_step_terminates_instead_of_truncating() -> None:
    env = started(3.0, 4.0, goal=(3.0, 6.0))
    for _ in range(199):
        env.step(np.zeros(2, dtype=np.float32))
    _, reward, terminated, truncated, info = env.step(np.array([0.0, 1.0], dtype=np.float32))
    assert (reward, terminated, truncated) == (1000.0, True, False)
    assert info["is_success"] is True


def test_reset_restarts_the_step_count() -> None:
    env = started(3.0, 4.0)
    for _ in range(150):
        env.step(np.zeros(2, dtype=np.float32))
    env.reset(options={"initial_state": [3.0, 4.0, *FAR_GOAL]})
    truncations = [env.step(np.zeros(2, dtype=np.float32))[3] for _ in range(200)]
    assert truncations == [False] * 199 + [True]


# --- custom maps: diagonal and vertical walls --------------------------------------------------


def test_crossing_a_diagonal_wall_collides(tmp_path: Path) -> None:
    task = custom_task(tmp_path)
    assert_collided(move(4.5, 3.5, (-1.0, 1.0), task=task), 4.5, 3.5, FAR_GOAL)


def test_passing_beside_a_diagonal_wall_is_free(tmp_path: Path) -> None:
    task = custom_task(tmp_path)
    # parallel to the wall, one unit below it
    assert_free(move(5.0, 4.0, (1.0, 1.0), task=task), 6.0, 5.0, FAR_GOAL)
    # crosses the line y = x at x = 20/3, beyond the wall's end (6, 6)
    assert_free(move(7.0, 6.0, (-0.5, 1.0), task=task), 6.5, 7.0, FAR_GOAL)


def test_moving_along_a_diagonal_wall_overlapping_it_collides(tmp_path: Path) -> None:
    task = custom_task(tmp_path)
    assert_collided(move(1.5, 1.5, (1.0, 1.0), task=task), 1.5, 1.5, FAR_GOAL)


def test_moving_along_a_diagonal_wall_line_short_of_it_is_free(tmp_path: Path) -> None:
    task = custom_task(tmp_path)
    assert_free(move(0.5, 0.5, (1.0, 1.0), task=task), 1.5, 1.5, FAR_GOAL)


def test_crossing_a_vertical_wall_collides(tmp_path: Path) -> None:
    task = custom_task(tmp_path)
    assert_collided(move(13.5, 5.0, (1.0, 0.0), task=task), 13.5, 5.0, FAR_GOAL)


def test_passing_beside_a_vertical_wall_is_free(tmp_path: Path) -> None:
    task = custom_task(tmp_path)
    assert_free(move(13.5, 8.5, (1.0, 0.0), task=task), 14.5, 8.5, FAR_GOAL)
    assert_free(move(13.0, 5.0, (0.5, 1.0), task=task), 13.5, 6.0, FAR_GOAL)


def test_moving_along_a_vertical_wall_overlapping_it_collides(tmp_path: Path) -> None:
    task = custom_task(tmp_path)
    assert_collided(move(14.0, 1.5, (0.0, 1.0), task=task), 14.0, 1.5, FAR_GOAL)


def test_custom_map_without_the_builtin_walls_lets_the_agent_cross_y10(tmp_path: Path) -> None:
    task = custom_task(tmp_path)
    assert_free(move(10.0, 9.5, (0.0, 1.0), task=task), 10.0, 10.5, FAR_GOAL)


# --- gymnasium integration ---------------------------------------------------------------------


@pytest.mark.parametrize(
    ("env_id", "task_name"), list(zip(BUILTIN_IDS, BUILTIN_TASKS, strict=True))
)
def test_gym_make_builds_each_builtin_task(env_id: str, task_name: str) -> None:
    env = gym.make(env_id)
    assert env.unwrapped.task == load_task(task_name)
    observation, _ = env.reset(seed=0)
    assert env.observation_space.contains(observation)


def test_gym_make_generic_id_takes_a_task_path(tmp_path: Path) -> None:
    path = tmp_path / "slanted.toml"
    path.write_text(CUSTOM_TASK_TOML)
    env = gym.make("early/Nav-v0", task=path)
    assert env.unwrapped.task.name == "slanted"
    assert env.unwrapped.task == load_task(path)


def test_gym_make_generic_id_takes_a_task_object(tmp_path: Path) -> None:
    task = custom_task(tmp_path)
    env = gym.make("early/Nav-v0", task=task)
    assert env.unwrapped.task is task
    observation, _ = env.reset(seed=1)
    assert tuple(observation[2:]) == (18.0, 18.0)


def test_gym_make_generic_id_takes_a_builtin_name() -> None:
    env = gym.make("early/Nav-v0", task="nav-3")
    assert env.unwrapped.task == load_task("nav-3")


@pytest.mark.parametrize("env_id", BUILTIN_IDS)
@pytest.mark.parametrize("render_mode", [None, "rgb_array"])
def test_gymnasium_env_checker_passes_without_warnings(
    env_id: str, render_mode: str | None
) -> None:
    env = gym.make(env_id, render_mode=render_mode)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the checker reports problems as warnings
        check_env(env.unwrapped)


# --- rendering ---------------------------------------------------------------------------------


def test_rgb_array_render_is_a_uint8_image_with_agent_and_goal() -> None:
    env = gym.make("early/Nav1-v0", render_mode="rgb_array")
    env.reset(options={"initial_state": [3.0, 4.0, 10.0, 16.0]})
    frame = env.render()
    assert frame.dtype == np.uint8
    assert frame.ndim == 3
    assert frame.shape[2] == 3
    colours = {tuple(c) for c in frame.reshape(-1, 3)}
    assert tuple(AGENT) in colours
    assert tuple(GOAL) in colours


def test_render_draws_agent_and_goal_where_they_are() -> None:
    env = NavEnv("nav-1", render_mode="rgb_array")
    env.reset(options={"initial_state": [3.0, 4.0, 10.0, 16.0]})
    frame = env.render()
    height, width, _ = frame.shape
    scale_x, scale_y = width / 20.0, height / 20.0

    def pixel(x: float, y: float) -> np.ndarray:
        return frame[int((20.0 - y) * scale_y), int(x * scale_x)]

    assert np.array_equal(pixel(3.0, 4.0), AGENT)
    assert np.array_equal(pixel(10.0, 16.0), GOAL)
    env.step(np.array([1.0, 0.0], dtype=np.float32))
    frame = env.render()
    assert np.array_equal(pixel(4.0, 4.0), AGENT)
    assert not np.array_equal(pixel(3.0, 4.0), AGENT)


def test_render_without_render_mode_returns_none() -> None:
    env = NavEnv("nav-1")
    env.reset(seed=0)
    assert env.render() is None


# --- seeding and start distributions -----------------------------------------------------------


def test_same_seed_gives_the_same_starts() -> None:
    assert np.array_equal(resets(NavEnv("nav-3"), 7, 20), resets(NavEnv("nav-3"), 7, 20))


def test_different_seeds_give_different_starts() -> None:
    assert not np.array_equal(resets(NavEnv("nav-3"), 7, 20), resets(NavEnv("nav-3"), 8, 20))


def test_nav1_starts_on_y4_with_the_fixed_goal() -> None:
    starts = resets(NavEnv("nav-1"), 0, 400)
    assert np.all((starts[:, 0] >= 0.01) & (starts[:, 0] <= 19.99))
    assert np.all(starts[:, 1] == 4.0)
    assert np.all(starts[:, 2:] == (10.0, 16.0))
    assert starts[:, 0].min() < 1.0 and starts[:, 0].max() > 19.0  # spread over the range


def test_nav2_starts_on_y4_with_goals_on_y16() -> None:
    starts = resets(NavEnv("nav-2"), 0, 400)
    for column in (0, 2):
        assert np.all((starts[:, column] >= 0.01) & (starts[:, column] <= 19.99))
        assert starts[:, column].min() < 1.0 and starts[:, column].max() > 19.0
    assert np.all(starts[:, 1] == 4.0)
    assert np.all(starts[:, 3] == 16.0)


def test_nav3_starts_and_goals_fill_their_bands() -> None:
    starts = resets(NavEnv("nav-3"), 0, 400)
    bounds = {0: (0.01, 19.99), 1: (1.0, 8.0), 2: (0.01, 19.99), 3: (12.0, 19.0)}
    for column, (lo, hi) in bounds.items():
        values = starts[:, column]
        assert np.all((values >= lo) & (values <= hi)), column
        assert values.min() < lo + 0.1 * (hi - lo) and values.max() > hi - 0.1 * (hi - lo)


def test_sampled_starts_are_redrawn_off_walls_crossing_the_start_region(tmp_path: Path) -> None:
    # starts on the line x = 14, y in [1, 9]; the vertical wall covers y in [2, 8] of it
    text = CUSTOM_TASK_TOML.replace(
        "x = [0.5, 19.5]\ny = [0.5, 1.5]", "x = [14.0, 14.0]\ny = [1.0, 9.0]"
    )
    path = tmp_path / "crossed.toml"
    path.write_text(text)
    starts = resets(NavEnv(path), 0, 200)
    assert np.all(starts[:, 0] == 14.0)
    assert np.all((starts[:, 1] < 2.0) | (starts[:, 1] > 8.0))
    assert np.any(starts[:, 1] < 2.0) and np.any(starts[:, 1] > 8.0)


# --- invalid initial states --------------------------------------------------------------------


@pytest.mark.parametrize(
    ("state", "message"),
    [
        ([25.0, 5.0, 10.0, 16.0], r"start \(25, 5\) is not strictly inside"),
        ([5.0, -1.0, 10.0, 16.0], r"start \(5, -1\) is not strictly inside"),
        ([0.0, 5.0, 10.0, 16.0], r"start \(0, 5\) is not strictly inside"),
        ([5.0, 20.0, 10.0, 16.0], r"start \(5, 20\) is not strictly inside"),
        ([5.0, 5.0, 10.0, 20.0], r"goal \(10, 20\) is not strictly inside"),
        ([10.0, 10.0, 10.0, 16.0], r"start \(10, 10\) lies on a wall"),
        ([5.0, 10.0, 10.0, 16.0], r"start \(5, 10\) lies on a wall"),
        ([17.0, 10.0, 10.0, 16.0], r"start \(17, 10\) lies on a wall"),
        ([5.0, 5.0, 10.0], r"4 finite numbers \(x, y, x_goal, y_goal\)"),
        ([5.0, 5.0, 10.0, 16.0, 1.0], r"4 finite numbers"),
        ([5.0, float("nan"), 10.0, 16.0], r"4 finite numbers"),
        ([5.0, 5.0, float("inf"), 16.0], r"4 finite numbers"),
    ],
)
def test_invalid_initial_state_raises_value_error_saying_why(
    state: list[float], message: str
) -> None:
    env = NavEnv("nav-1")
    with pytest.raises(ValueError, match=f"invalid initial_state: .*{message}"):
        env.reset(options={"initial_state": state})


@pytest.mark.parametrize(
    "state",
    [
        [20.0 - 1e-7, 5.0, 10.0, 16.0],  # rounds onto the border x = 20 in float32
        [1e-46, 5.0, 10.0, 16.0],  # rounds onto the border x = 0 in float32
        [13.0 + 1e-7, 10.0, 10.0, 16.0],  # rounds onto the wall endpoint (13, 10) in float32
    ],
)
def test_initial_state_is_validated_as_the_float32_state_the_env_keeps(
    state: list[float],
) -> None:
    env = NavEnv("nav-1")
    with pytest.raises(ValueError, match="invalid initial_state"):
        env.reset(options={"initial_state": state})


def test_initial_state_on_the_wall_line_but_in_a_gap_is_valid() -> None:
    env = NavEnv("nav-1")
    observation, _ = env.reset(options={"initial_state": [14.0, 10.0, 10.0, 16.0]})
    assert np.array_equal(observation, obs(14.0, 10.0, 10.0, 16.0))


def test_initial_state_accepts_any_sequence_and_is_copied() -> None:
    state = np.array([3.0, 4.0, 10.0, 16.0])
    env = NavEnv("nav-1")
    observation, _ = env.reset(options={"initial_state": state})
    state[0] = 9.0
    env.step(np.zeros(2, dtype=np.float32))
    assert observation[0] == 3.0
    assert env.step(np.zeros(2, dtype=np.float32))[0][0] == 3.0
