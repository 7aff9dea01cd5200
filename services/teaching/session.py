"""One person's episodes at a teaching station: a request in, inputs at a steady rate, a demo out.

No sockets and no clock of its own: the station calls :meth:`TeachingSession.tick` about
ten times a second and passes the person's latest input in between, so every accepted
demo is an episode of the real :class:`~early.envs.NavEnv`, stepped at the same rate
whatever the browser does::

    session = TeachingSession(load_task("nav-1"), guided=True)
    session.offer("q0001", np.array([3.0, 4.0, 10.0, 16.0]), attempt=1)
    session.set_input(0.0, 1.0)          # up: the episode starts on the first input
    while session.phase == Phase.DRIVING:
        session.tick()                   # one env step with the input held now
    if session.phase == Phase.ACCEPTED:
        trajectory, meta = session.demo()   # meta["human_seconds"], meta["human_retries"]
    elif session.phase == Phase.FAILED:
        session.retry()                  # back to the start, one more retry counted

Guided mode (EARLY, I-ARLD) drives from the queried start. Unguided mode (demo-then-train,
``sac-lfd``) lets the person pick the start with :meth:`choose_start`; the goal stays the
request's. Time counts from the request appearing (:meth:`offer`) to the demo being
accepted, retries included; an episode that collides or runs out of steps is a retry.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from enum import StrEnum
from typing import Any

import numpy as np

from early.envs import NavEnv, Task
from early.envs.dynamics import invalid_start_reason
from early.trajectory import Trajectory


class Phase(StrEnum):
    """Where the person is with the current request."""

    IDLE = "idle"  # no request: waiting for the agent to ask
    CHOOSING = "choosing"  # unguided: click a start on the map
    READY = "ready"  # at the start; the first input starts the episode
    DRIVING = "driving"  # the env steps at the station's rate
    FAILED = "failed"  # collided or out of steps: retry
    ACCEPTED = "accepted"  # reached the goal: the demo is being delivered


@dataclass(frozen=True)
class Request:
    """The request a person is answering (the broker's query id and attempt)."""

    query_id: str
    feature: np.ndarray  # (x, y, x_goal, y_goal) as the broker asked for it
    attempt: int


class TeachingSession:
    """The env, the current request and attempt, and the person's timing and retries."""

    def __init__(
        self, task: Task, guided: bool = True, clock: Callable[[], float] = time.monotonic
    ):
        self.task = task
        self.guided = guided
        self.clock = clock
        self.env = NavEnv(task)
        self.phase = Phase.IDLE
        self.request: Request | None = None
        self.start: np.ndarray | None = None  # the state the episode starts from
        self.state: np.ndarray | None = None
        self.shown_at: float | None = None
        self.accepted_at: float | None = None
        self.retries = 0
        self.outcome: str | None = None  # of the last episode: reached, collided, timeout
        self.input = np.zeros(2, dtype=np.float32)
        self._observations: list[np.ndarray] = []
        self._actions: list[np.ndarray] = []
        self._rewards: list[float] = []
        self._terminated = self._truncated = False

    # ----------------------------------------------------------------- the request

    def offer(self, query_id: str, feature: np.ndarray, attempt: int) -> None:
        """Show a request; the clock of its human time starts now."""
        feature = np.asarray(feature, dtype=np.float32).reshape(4)
        self.request = Request(query_id, feature, attempt)
        self.shown_at, self.accepted_at = self.clock(), None
        self.retries, self.outcome = 0, None
        self._clear_episode()
        if self.guided:
            self._place(feature)
        else:
            self.start = self.state = None
            self.phase = Phase.CHOOSING

    def choose_start(self, x: float, y: float) -> str | None:
        """Unguided mode: start from ``(x, y)`` towards the request's goal; why not, or ``None``."""
        if self.request is None:
            return "there is no request to answer"
        if self.guided:
            return "this station drives from the queried start"
        if self.phase not in (Phase.CHOOSING, Phase.READY, Phase.FAILED):
            return "finish or retry the current episode first"
        goal = self.request.feature[2:]
        state = np.array([x, y, goal[0], goal[1]], dtype=np.float32)
        reason = invalid_start_reason(self.task, state)
        if reason is None and math.dist(state[:2], goal) <= self.task.goal_radius:
            reason = "that start is inside the goal"
        if reason is not None:
            return reason
        self._place(state)
        return None

    def drop(self) -> Request | None:
        """Forget the request (delivered, given back or answered elsewhere); it is returned."""
        request, self.request = self.request, None
        self.phase, self.start, self.state = Phase.IDLE, None, None
        self.input[:] = 0.0
        self._clear_episode()
        return request

    # ----------------------------------------------------------------- the person's input

    def set_input(self, x: float, y: float) -> None:
        """The person's action now, each axis clipped to [-1, 1]; starts a ready episode."""
        self.input[:] = np.clip([x, y], -1.0, 1.0)
        if self.phase == Phase.READY and np.any(self.input != 0.0):
            assert self.start is not None
            obs, _ = self.env.reset(options={"initial_state": self.start})
            self.state = obs
            self._observations = [obs.copy()]
            self.phase = Phase.DRIVING

    def retry(self) -> bool:
        """Back to the start after a failed episode; ``False`` if there was none to retry."""
        if self.phase != Phase.FAILED or self.start is None:
            return False
        self._place(self.start)
        return True

    def restart(self) -> None:
        """Back to the start without counting a retry (another tab took the station over)."""
        if self.request is not None and self.start is not None and self.phase != Phase.ACCEPTED:
            self._place(self.start)

    def tick(self) -> str | None:
        """One env step with the input held now, while driving; the outcome if it ended."""
        if self.phase != Phase.DRIVING:
            return None
        action = self.input.copy()
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._actions.append(np.clip(action, -1.0, 1.0))
        self._rewards.append(reward)
        self._observations.append(obs.copy())
        self.state = obs
        if not (terminated or truncated):
            return None
        self._terminated, self._truncated = terminated, truncated
        if info["is_success"]:
            self.outcome, self.phase = "reached", Phase.ACCEPTED
            self.accepted_at = self.clock()
        else:
            self.outcome = "collided" if terminated else "timeout"
            self.phase = Phase.FAILED
            self.retries += 1
        self.input[:] = 0.0  # a held key must not start the retry by itself
        return self.outcome

    # ----------------------------------------------------------------- results

    def demo(self) -> tuple[Trajectory, dict[str, float | int | str | bool]]:
        """The accepted episode and its meta (the person's seconds and retries)."""
        if self.phase != Phase.ACCEPTED or self.request is None:
            raise RuntimeError("no accepted demo")
        assert self.shown_at is not None and self.accepted_at is not None
        trajectory = Trajectory(
            observations=np.asarray(self._observations, dtype=np.float32),
            actions=np.asarray(self._actions, dtype=np.float32).reshape(-1, 2),
            rewards=np.asarray(self._rewards, dtype=np.float32),
            terminated=self._terminated,
            truncated=self._truncated,
        )
        meta: dict[str, float | int | str | bool] = {
            "human_seconds": self.accepted_at - self.shown_at,
            "human_retries": self.retries,
            "request_attempt": self.request.attempt,
            "guided": self.guided,
            "planner": "human",
        }
        if not self.guided:
            meta["start_x"], meta["start_y"] = (float(v) for v in trajectory.observations[0, :2])
        return trajectory, meta

    def seconds(self) -> float:
        """The person's time on the current request so far (0 without one)."""
        if self.shown_at is None or self.request is None:
            return 0.0
        end = self.accepted_at if self.accepted_at is not None else self.clock()
        return end - self.shown_at

    def view(self) -> dict[str, Any]:
        """What the page draws, as JSON data."""
        request = self.request
        return {
            "phase": self.phase.value,
            "query_id": None if request is None else request.query_id,
            "attempt": None if request is None else request.attempt,
            "feature": None if request is None else [float(v) for v in request.feature],
            "start": None if self.start is None else [float(v) for v in self.start[:2]],
            "position": None if self.state is None else [float(v) for v in self.state[:2]],
            "goal": None if request is None else [float(v) for v in request.feature[2:]],
            "step": len(self._actions),
            "max_steps": self.task.max_steps,
            "retries": self.retries,
            "outcome": self.outcome,
            "seconds": self.seconds(),
            "trail": [[float(o[0]), float(o[1])] for o in self._observations],
        }

    # ----------------------------------------------------------------- internals

    def _place(self, state: np.ndarray) -> None:
        self.start = np.asarray(state, dtype=np.float32).copy()
        self.state = self.start.copy()
        self.phase = Phase.READY
        self.input[:] = 0.0
        self._clear_episode()

    def _clear_episode(self) -> None:
        self._observations, self._actions, self._rewards = [], [], []
        self._terminated = self._truncated = False
