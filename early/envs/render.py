"""Draw a task and an agent as an RGB image with plain numpy (no display needed)."""

from __future__ import annotations

import numpy as np

from early.envs.task import Task

BACKGROUND = np.array([250, 250, 247], dtype=np.uint8)
WALL = np.array([40, 40, 48], dtype=np.uint8)
GOAL = np.array([76, 175, 80], dtype=np.uint8)
AGENT = np.array([33, 110, 220], dtype=np.uint8)


def _distance_to_segment(
    px: np.ndarray, py: np.ndarray, a: np.ndarray, b: np.ndarray
) -> np.ndarray:
    d = b - a
    t = np.clip(((px - a[0]) * d[0] + (py - a[1]) * d[1]) / float(d @ d), 0.0, 1.0)
    return np.hypot(px - (a[0] + t * d[0]), py - (a[1] + t * d[1]))


def render_frame(task: Task, state: np.ndarray, pixels_per_unit: int = 20) -> np.ndarray:
    """The map with its walls, the goal disc and the agent, as ``(H, W, 3)`` uint8.

    Image rows run top to bottom, so ``y`` is flipped to keep the map's y axis upwards.
    """
    width = round(task.size[0] * pixels_per_unit)
    height = round(task.size[1] * pixels_per_unit)
    cols = (np.arange(width) + 0.5) / pixels_per_unit
    rows = task.size[1] - (np.arange(height) + 0.5) / pixels_per_unit
    px, py = np.meshgrid(cols, rows)
    image = np.empty((height, width, 3), dtype=np.uint8)
    image[:] = BACKGROUND
    x, y, goal_x, goal_y = (float(v) for v in state)
    image[np.hypot(px - goal_x, py - goal_y) <= task.goal_radius] = GOAL
    line = 1.5 / pixels_per_unit
    for a, b in task.wall_array:
        image[_distance_to_segment(px, py, a, b) <= line] = WALL
    border = (px < line) | (py < line) | (px > task.size[0] - line) | (py > task.size[1] - line)
    image[border] = WALL
    image[np.hypot(px - x, py - y) <= 0.3] = AGENT
    return image
