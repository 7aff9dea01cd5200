"""The nav dynamics, written once for a batch and used by every environment.

The single gymnasium env steps a batch of one through :func:`step`, the batched
env a batch of B, so both follow exactly the same arithmetic. State is float32
``(x, y, x_goal, y_goal)``; geometry is checked in float64 on those values.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

OBS_DIM = 4  # the state and observation: (x, y, x_goal, y_goal)
ACTION_DIM = 2  # the action: a step in x and y, each in [-1, 1]

GOAL_REWARD = 1000.0
COLLISION_REWARD = -1000.0
STEP_REWARD = -1.0


class TaskGeometry(Protocol):
    """What the dynamics read of a task (:class:`early.envs.task.Task`, which builds its
    start sampler on these functions and so cannot be imported here)."""

    @property
    def size(self) -> tuple[float, float]: ...

    @property
    def goal_radius(self) -> float: ...

    @property
    def max_steps(self) -> int: ...

    @property
    def wall_array(self) -> np.ndarray: ...


def _orientation(ax, ay, bx, by, cx, cy) -> np.ndarray:
    """Sign of the cross product (b - a) x (c - a): +1 left turn, -1 right turn, 0 collinear."""
    return np.sign((bx - ax) * (cy - ay) - (by - ay) * (cx - ax))


def _within_box(ax, ay, bx, by, cx, cy) -> np.ndarray:
    """Whether c lies in the bounding box of segment ab (used for collinear touches)."""
    return (
        (np.minimum(ax, bx) <= cx)
        & (cx <= np.maximum(ax, bx))
        & (np.minimum(ay, by) <= cy)
        & (cy <= np.maximum(ay, by))
    )


def segments_touch(p: np.ndarray, q: np.ndarray, walls: np.ndarray) -> np.ndarray:
    """Whether each move ``p[i] -> q[i]`` touches or crosses any wall.

    ``p`` and ``q`` have shape ``(B, 2)``, ``walls`` ``(W, 2, 2)``; returns ``(B,)`` bool.
    Exact orientation tests, so touching an endpoint or sliding along a wall counts.
    """
    if len(walls) == 0:
        return np.zeros(len(p), dtype=bool)
    px, py = p[:, 0:1].astype(np.float64), p[:, 1:2].astype(np.float64)
    qx, qy = q[:, 0:1].astype(np.float64), q[:, 1:2].astype(np.float64)
    ax, ay = walls[None, :, 0, 0], walls[None, :, 0, 1]
    bx, by = walls[None, :, 1, 0], walls[None, :, 1, 1]
    o1 = _orientation(px, py, qx, qy, ax, ay)
    o2 = _orientation(px, py, qx, qy, bx, by)
    o3 = _orientation(ax, ay, bx, by, px, py)
    o4 = _orientation(ax, ay, bx, by, qx, qy)
    move_sides, wall_sides = o1 * o2, o3 * o4
    hits = (move_sides < 0) & (wall_sides < 0)  # proper crossings
    # A touch needs three collinear points, which is rare, and its box tests cost more
    # than everything above: a single env's step took 156 us with them always run,
    # 108 us with them run only when some orientation is zero. Same result either way.
    if (move_sides * wall_sides == 0).any():
        hits |= (
            ((o1 == 0) & _within_box(px, py, qx, qy, ax, ay))
            | ((o2 == 0) & _within_box(px, py, qx, qy, bx, by))
            | ((o3 == 0) & _within_box(ax, ay, bx, by, px, py))
            | ((o4 == 0) & _within_box(ax, ay, bx, by, qx, qy))
        )
    return np.any(hits, axis=1)


def outside_map(q: np.ndarray, size: tuple[float, float]) -> np.ndarray:
    """Whether each position lies on or over the map border."""
    return (q[:, 0] <= 0.0) | (q[:, 0] >= size[0]) | (q[:, 1] <= 0.0) | (q[:, 1] >= size[1])


def step(
    task: TaskGeometry,
    walls: np.ndarray,
    states: np.ndarray,
    actions: np.ndarray,
    steps: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Advance B episodes by one step.

    Args:
        task: the map and its limits.
        walls: ``task.wall_array`` (passed in so the hot path does not rebuild it).
        states: float32 ``(B, 4)`` current states.
        actions: ``(B, 2)`` actions, clipped here to ``[-1, 1]``.
        steps: int ``(B,)`` steps already taken in each episode (before this one).

    Returns:
        ``(next_states, rewards, terminated, truncated)``. The goal is checked before
        collision; on a collision the agent stays where it was.
    """
    actions = np.clip(np.asarray(actions, dtype=np.float32), -1.0, 1.0)
    position = states[:, :2]
    moved = position + actions
    goal = states[:, 2:]
    distance = np.sqrt(np.sum((moved.astype(np.float64) - goal.astype(np.float64)) ** 2, axis=1))
    reached = distance <= task.goal_radius
    collided = ~reached & (segments_touch(position, moved, walls) | outside_map(moved, task.size))
    next_states = states.copy()
    next_states[:, :2] = np.where(collided[:, None], position, moved)
    rewards = np.where(reached, GOAL_REWARD, np.where(collided, COLLISION_REWARD, STEP_REWARD))
    terminated = reached | collided
    truncated = ~terminated & (steps + 1 >= task.max_steps)
    return next_states, rewards.astype(np.float64), terminated, truncated


def invalid_start_reason(task: TaskGeometry, state: np.ndarray) -> str | None:
    """Why ``state`` cannot start an episode of ``task``, or ``None`` if it can."""
    state = np.asarray(state, dtype=np.float64)
    if state.shape != (OBS_DIM,) or not np.all(np.isfinite(state)):
        return f"an initial state is 4 finite numbers (x, y, x_goal, y_goal), got {state.tolist()}"
    width, height = task.size
    for label, (x, y) in (("start", state[:2]), ("goal", state[2:])):
        if not (0.0 < x < width and 0.0 < y < height):
            return (
                f"the {label} ({x:g}, {y:g}) is not strictly inside the {width:g} x {height:g} map"
            )
    point = state[None, :2]
    if segments_touch(point, point, task.wall_array)[0]:
        return f"the start ({state[0]:g}, {state[1]:g}) lies on a wall"
    return None


def valid_starts(task: TaskGeometry, states: np.ndarray) -> np.ndarray:
    """For each row of ``states`` ``(N, 4)``: ``invalid_start_reason(task, row) is None``.

    The same tests as :func:`invalid_start_reason`, for a whole batch at once:
    checking starts one by one cost most of a batched env's masked reset.
    """
    s = np.asarray(states, dtype=np.float64)
    width, height = task.size
    ok = np.isfinite(s).all(axis=1)
    inside = (s[:, 0::2] > 0.0) & (s[:, 0::2] < width) & (s[:, 1::2] > 0.0)
    ok &= (inside & (s[:, 1::2] < height)).all(axis=1)
    inside_points = s[ok, :2]  # only finite points reach the wall test
    ok[ok] = ~segments_touch(inside_points, inside_points, task.wall_array)
    return ok
