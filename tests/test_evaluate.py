"""The fixed-start evaluation: success rate, and how and where each test episode ended."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from early.envs import load_task
from early.evaluate import OUTCOMES, Evaluator
from early.plots import plot_eval_outcomes

EPISODES = 200


@pytest.fixture(scope="module")
def evaluator() -> Evaluator:
    return Evaluator(load_task("nav-1"), episodes=EPISODES)


def test_standing_still_runs_every_episode_out_of_time_in_place(evaluator: Evaluator):
    result = evaluator.evaluate(lambda obs: np.zeros((len(obs), 2), np.float32), record_paths=True)
    assert result.outcome_counts() == {"goal": 0, "crash": 0, "time limit": EPISODES}
    assert result.paths is not None and result.starts is not None
    assert result.paths.shape == (evaluator.task.max_steps + 1, EPISODES, 2)
    np.testing.assert_array_equal(result.paths[-1], result.starts[:, :2])


def test_driving_left_crashes_every_episode_where_its_path_ends(evaluator: Evaluator):
    def left(obs: np.ndarray) -> np.ndarray:
        return np.tile(np.float32([-1.0, 0.0]), (len(obs), 1))

    result = evaluator.evaluate(left, record_paths=True)
    assert result.outcome_counts()["crash"] == EPISODES and result.success_rate == 0.0
    assert result.paths is not None and result.starts is not None
    # On a crash the agent stays where it was: the last position is one short of the border.
    assert (result.paths[-1, :, 0] > 0).all() and (result.paths[-1, :, 0] <= 1).all()
    np.testing.assert_array_equal(result.paths[-1, :, 1], result.starts[:, 1])


def test_outcomes_agree_with_the_success_rate_and_the_goal(evaluator: Evaluator):
    def towards_goal(obs: np.ndarray) -> np.ndarray:  # straight at it, walls or not
        return np.clip(obs[:, 2:] - obs[:, :2], -1.0, 1.0).astype(np.float32)

    result = evaluator.evaluate(towards_goal, record_paths=True)
    counts = result.outcome_counts()
    assert sum(counts.values()) == EPISODES and 0 < counts["goal"] < EPISODES
    assert counts["goal"] == round(result.success_rate * EPISODES)
    assert result.outcomes is not None and result.paths is not None and result.starts is not None
    reached = result.outcomes == OUTCOMES.index("goal")
    distance = np.linalg.norm(result.paths[-1] - result.starts[:, 2:], axis=1)
    assert (distance[reached] <= evaluator.task.goal_radius).all()
    assert (distance[~reached] > evaluator.task.goal_radius).all()
    # Without record_paths the outcomes are the same and no paths are kept.
    again = evaluator.evaluate(towards_goal)
    assert again.paths is None and again.outcome_counts() == counts


def test_the_failure_map_is_drawn_and_needs_the_paths(evaluator: Evaluator, tmp_path: Path):
    def towards_goal(obs: np.ndarray) -> np.ndarray:
        return np.clip(obs[:, 2:] - obs[:, :2], -1.0, 1.0).astype(np.float32)

    result = evaluator.evaluate(towards_goal, record_paths=True)
    out = plot_eval_outcomes(result, evaluator.task, tmp_path / "outcomes.png", title="nav-1")
    assert out.is_file() and out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(ValueError, match="record_paths=True"):
        plot_eval_outcomes(evaluator.evaluate(towards_goal), evaluator.task, tmp_path / "x.png")
