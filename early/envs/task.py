"""A navigation task as data: the map, its walls and its start and goal samplers.

Every part of the system (environments, oracle, plots, teaching stations) reads
the map from a :class:`Task`, so a new map is a TOML file, not code::

    task = load_task("nav-1")               # a built-in task
    task = load_task("maps/corridor.toml")  # or any file of the same schema
    states = task.sample_initial_states(np.random.default_rng(0), n=1000)
"""

from __future__ import annotations

import hashlib
import json
import tomllib
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from early.envs.dynamics import invalid_start_reason, valid_starts
from early.query import ratio_problem

BUILTIN_TASKS = ("nav-1", "nav-2", "nav-3")


class TaskError(ValueError):
    """A task file that cannot be used; the message names the offending field."""


@dataclass(frozen=True)
class Range:
    """A closed interval ``[lo, hi]``; ``lo == hi`` means a fixed value."""

    lo: float
    hi: float

    def sample(self, rng: np.random.Generator, n: int) -> np.ndarray:
        if self.lo == self.hi:
            return np.full(n, self.lo)
        return rng.uniform(self.lo, self.hi, size=n)


@dataclass(frozen=True)
class Region:
    """An axis-aligned box of positions, sampled uniformly."""

    x: Range
    y: Range

    def sample(self, rng: np.random.Generator, n: int) -> np.ndarray:
        return np.stack([self.x.sample(rng, n), self.y.sample(rng, n)], axis=1)


@dataclass(frozen=True)
class Task:
    """One navigation task: a ``size[0] x size[1]`` map with zero-thickness walls.

    The observation of the task's environments is ``(x, y, x_goal, y_goal)``.
    """

    name: str
    size: tuple[float, float]
    goal_radius: float
    max_steps: int
    r_query: float
    walls: tuple[tuple[tuple[float, float], tuple[float, float]], ...]
    start: Region
    goal: Region

    @property
    def wall_array(self) -> np.ndarray:
        """Walls as a float64 array of shape ``(W, 2, 2)``: wall, endpoint, coordinate."""
        return np.asarray(self.walls, dtype=np.float64).reshape(-1, 2, 2)

    @property
    def fingerprint(self) -> str:
        """A short hash of everything that defines the task, for caches and run records."""
        return hashlib.sha256(json.dumps(self.to_dict(), sort_keys=True).encode()).hexdigest()[:16]

    def to_dict(self) -> dict[str, Any]:
        """The task in the TOML schema, as plain data (for ``config.json`` and web pages)."""
        return {
            "name": self.name,
            "size": list(self.size),
            "goal_radius": self.goal_radius,
            "max_steps": self.max_steps,
            "r_query": self.r_query,
            "walls": [[list(a), list(b)] for a, b in self.walls],
            "start": {
                "x": [self.start.x.lo, self.start.x.hi],
                "y": [self.start.y.lo, self.start.y.hi],
            },
            "goal": {"x": [self.goal.x.lo, self.goal.x.hi], "y": [self.goal.y.lo, self.goal.y.hi]},
        }

    def sample_initial_states(self, rng: np.random.Generator, n: int) -> np.ndarray:
        """Draw ``n`` initial states ``(x, y, x_goal, y_goal)`` as float32, shape ``(n, 4)``.

        Draws that land exactly on a wall (possible only in maps whose walls cross
        the start region) are drawn again.
        """
        states = np.concatenate([self.start.sample(rng, n), self.goal.sample(rng, n)], axis=1)
        states = states.astype(np.float32)
        # All checked at once, the few bad ones redrawn in order: the same draws as
        # checking one by one (a batched env's masked reset spent most of its time there).
        for i in np.flatnonzero(~valid_starts(self, states)):
            while invalid_start_reason(self, states[i]) is not None:
                fresh = np.concatenate(
                    [self.start.sample(rng, 1), self.goal.sample(rng, 1)], axis=1
                )
                states[i] = fresh[0].astype(np.float32)
        return states


def _field(data: dict[str, Any], key: str, where: str) -> Any:
    if key not in data:
        raise TaskError(f"{where}: missing field '{key}'")
    return data[key]


def _number(value: Any, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not np.isfinite(value):
        raise TaskError(f"{where}: expected a finite number, got {value!r}")
    return float(value)


def _pair(value: Any, where: str) -> tuple[float, float]:
    if not isinstance(value, list) or len(value) != 2:
        raise TaskError(f"{where}: expected a pair [a, b], got {value!r}")
    return _number(value[0], f"{where}[0]"), _number(value[1], f"{where}[1]")


def _range(value: Any, where: str, upper: float) -> Range:
    lo, hi = _pair(value, where)
    if lo > hi:
        raise TaskError(f"{where}: lower bound {lo} is above upper bound {hi}")
    if lo <= 0.0 or hi >= upper:
        raise TaskError(f"{where}: [{lo}, {hi}] must lie strictly inside (0, {upper})")
    return Range(lo, hi)


def _region(data: dict[str, Any], key: str, size: tuple[float, float], where: str) -> Region:
    table = _field(data, key, where)
    if not isinstance(table, dict):
        raise TaskError(f"{where}: '{key}' must be a table with 'x' and 'y'")
    return Region(
        x=_range(_field(table, "x", f"{where}.{key}"), f"{where}.{key}.x", size[0]),
        y=_range(_field(table, "y", f"{where}.{key}"), f"{where}.{key}.y", size[1]),
    )


def parse_task(data: dict[str, Any], where: str = "task") -> Task:
    """Build a :class:`Task` from TOML data, raising :class:`TaskError` naming the bad field."""
    known = {"name", "size", "goal_radius", "max_steps", "r_query", "walls", "start", "goal"}
    unknown = sorted(set(data) - known)
    if unknown:
        raise TaskError(f"{where}: unknown field(s) {', '.join(unknown)}")
    name = _field(data, "name", where)
    if not isinstance(name, str) or not name:
        raise TaskError(f"{where}.name: expected a non-empty string")
    size = _pair(_field(data, "size", where), f"{where}.size")
    if min(size) <= 0:
        raise TaskError(f"{where}.size: both sides must be positive, got {list(size)}")
    goal_radius = _number(_field(data, "goal_radius", where), f"{where}.goal_radius")
    if goal_radius <= 0:
        raise TaskError(f"{where}.goal_radius: must be positive, got {goal_radius}")
    max_steps = _field(data, "max_steps", where)
    if isinstance(max_steps, bool) or not isinstance(max_steps, int) or max_steps < 1:
        raise TaskError(f"{where}.max_steps: expected a positive integer, got {max_steps!r}")
    r_query = _number(_field(data, "r_query", where), f"{where}.r_query")
    if problem := ratio_problem(r_query):
        raise TaskError(f"{where}.r_query: {problem}")
    raw_walls = _field(data, "walls", where)
    if not isinstance(raw_walls, list):
        raise TaskError(f"{where}.walls: expected a list of segments [[x1, y1], [x2, y2]]")
    walls = []
    for i, segment in enumerate(raw_walls):
        at = f"{where}.walls[{i}]"
        if not isinstance(segment, list) or len(segment) != 2:
            raise TaskError(f"{at}: expected a segment [[x1, y1], [x2, y2]], got {segment!r}")
        a, b = _pair(segment[0], f"{at}[0]"), _pair(segment[1], f"{at}[1]")
        if a == b:
            raise TaskError(f"{at}: the two endpoints are the same point {list(a)}")
        walls.append((a, b))
    return Task(
        name=name,
        size=size,
        goal_radius=goal_radius,
        max_steps=max_steps,
        r_query=r_query,
        walls=tuple(walls),
        start=_region(data, "start", size, where),
        goal=_region(data, "goal", size, where),
    )


def load_task(name_or_path: str | Path | Task) -> Task:
    """A built-in task by name (``nav-1``, ``nav-2``, ``nav-3``) or a task TOML file by path."""
    if isinstance(name_or_path, Task):
        return name_or_path
    text_name = str(name_or_path)
    if text_name in BUILTIN_TASKS:
        text = resources.files("early.envs.tasks").joinpath(f"{text_name}.toml").read_text()
        where = text_name
    else:
        path = Path(text_name)
        if not path.is_file():
            raise TaskError(
                f"no task '{text_name}': not a built-in task ({', '.join(BUILTIN_TASKS)}) "
                "and no such file"
            )
        text, where = path.read_text(), str(path)
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as error:
        raise TaskError(f"{where}: not valid TOML: {error}") from error
    return parse_task(data, where)
