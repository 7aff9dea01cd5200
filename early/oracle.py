"""The demonstrator: an RRT* planner (OMPL) that answers "show me how to reach the goal from here".

A query is an initial state ``(x, y, x_goal, y_goal)``; the answer is a :class:`Trajectory`
of the exact environment dynamics, so a demo can go straight into a replay buffer::

    task = load_task("nav-2")
    oracle = RRTStarOracle(task, OracleConfig(seed=0))
    demo = oracle.demonstrate(np.array([0.01, 4.0, 19.0, 16.0], dtype=np.float32))
    assert demo.success and demo.length <= task.max_steps
    again = replay(task, demo.initial_state, demo.actions)  # same trajectory, bit for bit

How a demo is made:

1. Plan a path from the start to the goal with OMPL's RRT* around the walls, each wall grown
   into a box (``margin`` across the wall, a small ``end_clearance`` along it, so the 2-unit
   gaps of the nav maps stay open) and the map shrunk by a ``border_margin``. A straight
   start-goal segment that is already clear skips the planner.
2. Shortcut the path (OMPL's simplifier, then a greedy pass and a tightening pass of our own),
   so that demos are close to the shortest ones: they teach an agent what "good" looks like.
3. Walk the path in steps of length at most 1, cutting corners where the cut stays clear,
   and roll the actions through the exact dynamics from the exact initial state.
4. If planning fails or the replay does not reach the goal, try again with a smaller margin,
   a new planner seed and a larger iteration budget. (Margins that put the start inside a
   grown wall are skipped: a start a hair from a wall gets a thin margin at once.)

Demos are a deterministic function of ``(config, task, initial_state)``: the planner is seeded
per query from the oracle seed and the query, and stops after a number of iterations, not a
time budget (a wall-clock budget makes RRT* results depend on machine load). OMPL's seed and
log level are process-wide, so run concurrent oracles in separate processes, not threads.
"""

from __future__ import annotations

import contextlib
import hashlib
import math
import time
from collections.abc import Iterator

import numpy as np
from ompl import base as ob
from ompl import geometric as og
from ompl import util as ou

# The oracle's interface lives without OMPL in early.demonstrator; it is exported here too.
from early.demonstrator import Demonstrator, OracleConfig, OracleError
from early.envs import dynamics
from early.envs.task import Task

# One episode type for the whole system: the trainer, replay buffer and demo store already use
# early.trajectory's, so the oracle returns (and re-exports) that one rather than a twin.
from early.trajectory import Trajectory, replay

__all__ = [
    "Demonstrator",
    "OracleConfig",
    "OracleError",
    "RRTStarOracle",
    "Trajectory",
    "replay",
]

Point = tuple[float, float]

# Steps are planned a hair shorter than 1 so that the float32 action, whose rounding can add a
# few 1e-6 to the planned length, still has Euclidean length below 1 (the dynamics only clip
# each component to [-1, 1]; a demo should not use the diagonal's extra reach).
_STEP = 1.0 - 1e-5

# Paths end anywhere within this fraction of the goal radius of the goal (see _rrt_star).
_GOAL_TOLERANCE = 0.9


class _Geometry:
    """The grown walls and shrunk map one attempt plans in, with exact point and segment tests.

    Each wall becomes an oriented box (centre, unit axis along the wall, half-length, half-width);
    a point or segment is free if it stays strictly outside every box and strictly inside the
    border band. Plain Python floats: these run inside OMPL callbacks, where numpy's per-call
    overhead would dominate.
    """

    def __init__(
        self, task: Task, margin: float, end_clearance: float, border_margin: float
    ) -> None:
        self.margin = margin
        self.border_margin = border_margin
        width, height = task.size
        self.x_lo, self.x_hi = border_margin, width - border_margin
        self.y_lo, self.y_hi = border_margin, height - border_margin
        along = min(end_clearance, margin)
        self.boxes: list[tuple[float, ...]] = []
        for (ax, ay), (bx, by) in task.walls:
            length = math.hypot(bx - ax, by - ay)
            ux, uy = (bx - ax) / length, (by - ay) / length
            cx, cy = (ax + bx) / 2.0, (ay + by) / 2.0
            half_length, half_width = length / 2.0 + along, margin
            # World-frame bounding box of the oriented box, for a cheap first rejection.
            ex = abs(ux) * half_length + abs(uy) * half_width
            ey = abs(uy) * half_length + abs(ux) * half_width
            self.boxes.append(
                (cx, cy, ux, uy, half_length, half_width, cx - ex, cx + ex, cy - ey, cy + ey)
            )
        # The corners of the boxes, a hair outside them: a shortest path around boxes bends
        # only at their corners, so these are the vertices the tightening tries first.
        self.corners: list[Point] = []
        for cx, cy, ux, uy, hl, hw, *_ in self.boxes:
            s, t = hl * (1.0 + 1e-9) + 1e-9, hw * (1.0 + 1e-9) + 1e-9
            for a, b in ((s, t), (s, -t), (-s, t), (-s, -t)):
                corner = (cx + a * ux - b * uy, cy + a * uy + b * ux)
                if self.point_free(*corner):
                    self.corners.append(corner)

    def point_free(self, x: float, y: float) -> bool:
        """Whether ``(x, y)`` lies strictly inside the border band and outside every box."""
        if not (self.x_lo < x < self.x_hi and self.y_lo < y < self.y_hi):
            return False
        for cx, cy, ux, uy, hl, hw, *_ in self.boxes:
            dx, dy = x - cx, y - cy
            if abs(dx * ux + dy * uy) <= hl and abs(dy * ux - dx * uy) <= hw:
                return False
        return True

    def segment_free(self, px: float, py: float, qx: float, qy: float) -> bool:
        """Whether the segment ``p -> q`` stays in the border band and touches no box."""
        # The free band inside the border is convex, so checking the endpoints suffices.
        if not (self.x_lo < px < self.x_hi and self.y_lo < py < self.y_hi):
            return False
        if not (self.x_lo < qx < self.x_hi and self.y_lo < qy < self.y_hi):
            return False
        for cx, cy, ux, uy, hl, hw, x0, x1, y0, y1 in self.boxes:
            if max(px, qx) < x0 or min(px, qx) > x1 or max(py, qy) < y0 or min(py, qy) > y1:
                continue
            # Clip the segment, in the box frame, against both slabs (Liang-Barsky); a
            # non-empty (closed) overlap means the segment touches the box.
            dx, dy = px - cx, py - cy
            s0, t0 = dx * ux + dy * uy, dy * ux - dx * uy
            ex, ey = qx - px, qy - py
            ds, dt = ex * ux + ey * uy, ey * ux - ex * uy
            lo, hi = 0.0, 1.0
            for p0, d, h in ((s0, ds, hl), (t0, dt, hw)):
                if d == 0.0:
                    if abs(p0) > h:
                        lo, hi = 1.0, 0.0
                        break
                    continue
                a, b = (-h - p0) / d, (h - p0) / d
                if a > b:
                    a, b = b, a
                lo, hi = max(lo, a), min(hi, b)
                if lo > hi:
                    break
            if lo <= hi:
                return False
        return True


class _ExactMotionValidator(ob.MotionValidator):
    """OMPL motion check by exact segment-box clipping instead of sampling along the motion.

    Sampling at a resolution could step over a thin grown wall (small margins); the exact test
    is also far cheaper than the dozens of state checks sampling would need.
    """

    def __init__(self, si: ob.SpaceInformation, geometry: _Geometry) -> None:
        super().__init__(si)
        self._geometry = geometry

    def checkMotion(self, a: ob.State, b: ob.State) -> bool:
        return self._geometry.segment_free(a[0], a[1], b[0], b[1])


@contextlib.contextmanager
def _ompl_silenced() -> Iterator[None]:
    """Mute OMPL's log (planner chatter, and the error re-seeding the RNG logs) for a block."""
    previous = ou.getLogLevel()
    ou.setLogLevel(ou.LOG_NONE)
    try:
        yield
    finally:
        ou.setLogLevel(previous)


def _seed_for(root: int, initial_state: np.ndarray, attempt: int) -> int:
    """A planner seed from the oracle seed, the query's exact bytes and the attempt number.

    A stable hash (not Python's salted ``hash``), so seeds agree across processes; OMPL
    rejects 0, hence the ``+ 1``.
    """
    digest = hashlib.blake2b(
        np.float32(initial_state).tobytes() + f"/{root}/{attempt}".encode(), digest_size=4
    ).digest()
    return int.from_bytes(digest, "little") % (2**31 - 1) + 1


def _rrt_star(
    task: Task,
    geometry: _Geometry,
    start: Point,
    goal: Point,
    seed: int,
    iterations: int,
    max_time: float,
) -> list[Point] | None:
    """Plan ``start -> goal`` with RRT* in ``geometry`` and OMPL-simplify the path.

    Returns the polyline, ending in the goal disc, or ``None`` without a solution. Every OMPL
    object is local to this call, so none outlives the interpreter (nanobind prints a "leaked
    instance" warning at exit for each one that does).
    """
    with _ompl_silenced():
        # OMPL draws every RNG's seed from one global generator. Re-seeding it right before
        # this query's objects (sampler, planner, nearest neighbours, simplifier) are built
        # makes their random streams depend only on ``seed``, whatever ran earlier in the
        # process. (OMPL logs an error when re-seeding after first use; it re-seeds anyway.)
        ou.RNG.setSeed(seed)
        space = ob.RealVectorStateSpace(2)
        bounds = ob.RealVectorBounds(2)
        bounds.setLow(0, 0.0)
        bounds.setHigh(0, float(task.size[0]))
        bounds.setLow(1, 0.0)
        bounds.setHigh(1, float(task.size[1]))
        space.setBounds(bounds)
        setup = og.SimpleSetup(space)
        # The callback closes over the geometry only: a closure holding an OMPL object would
        # make a reference cycle through C++ that Python's garbage collector cannot see.
        point_free = geometry.point_free
        setup.setStateValidityChecker(lambda state: point_free(state[0], state[1]))
        info = setup.getSpaceInformation()
        info.setMotionValidator(_ExactMotionValidator(info, geometry))
        start_state, goal_state = space.allocState(), space.allocState()
        start_state[0], start_state[1] = start
        goal_state[0], goal_state[1] = goal
        # Any state well inside the goal disc ends the episode, so it ends the path too. An
        # exact goal state would also fail when the goal is a hair across a wall from the
        # tree: RRT* only ever tries to connect the goal to its nearest tree node.
        setup.setStartAndGoalStates(start_state, goal_state, _GOAL_TOLERANCE * task.goal_radius)
        planner = og.RRTstar(info)
        setup.setPlanner(planner)
        # Terminate on the number of iterations (RRT* evaluates the condition once per
        # iteration, in this thread, since no checking period is given). The deadline is only
        # a safety net against a stalled machine.
        deadline = time.perf_counter() + max_time
        calls = 0

        def done() -> bool:
            nonlocal calls
            calls += 1
            return calls > iterations or time.perf_counter() > deadline

        setup.solve(ob.PlannerTerminationCondition(done))
        if not setup.haveExactSolutionPath():
            return None
        path = setup.getSolutionPath()
        simplifier = og.PathSimplifier(info)
        simplifier.reduceVertices(path)
        simplifier.collapseCloseVertices(path)
        return [(state[0], state[1]) for state in path.getStates()]


def _shortcut(points: list[Point], geometry: _Geometry) -> list[Point]:
    """Greedy shortcut: from each kept vertex, jump to the farthest vertex in plain sight."""
    kept = [points[0]]
    i = 0
    while i < len(points) - 1:
        j = len(points) - 1
        while j > i + 1 and not geometry.segment_free(*points[i], *points[j]):
            j -= 1
        kept.append(points[j])
        i = j
    return kept


def _tighten(points: list[Point], geometry: _Geometry, passes: int = 30) -> list[Point]:
    """Shorten the path vertex by vertex, keeping it free, until it is about taut.

    Each interior vertex ``v`` between ``a`` and ``b`` is dropped if ``a -> b`` is free, else
    moved to the box corner that makes ``a -> corner -> b`` shortest (free, and shorter than
    now), else pulled towards the chord ``ab``: ``|a - v| + |v - b|`` is convex in ``v`` with
    its minimum on ``ab``, so moving ``v`` towards its nearest point there only shortens the
    path, and a bisection finds how far it can go before a segment hits a grown wall.
    """
    points = list(points)
    for _ in range(passes):
        moved = 0.0
        i = 1
        while i < len(points) - 1:
            (ax, ay), (vx, vy), (bx, by) = points[i - 1], points[i], points[i + 1]
            if geometry.segment_free(ax, ay, bx, by):
                del points[i]
                continue
            now = math.hypot(vx - ax, vy - ay) + math.hypot(bx - vx, by - vy)
            detours = sorted(
                (math.hypot(x - ax, y - ay) + math.hypot(bx - x, by - y), (x, y))
                for x, y in geometry.corners
            )
            corner = next(
                (
                    c
                    for length, c in detours
                    if length < now - 1e-9
                    and geometry.segment_free(ax, ay, *c)
                    and geometry.segment_free(*c, bx, by)
                ),
                None,
            )
            if corner is not None:
                points[i] = corner
                moved = max(
                    moved, now - math.dist(points[i - 1], corner) - math.dist(corner, points[i + 1])
                )
                i += 1
                continue
            ex, ey = bx - ax, by - ay
            t = min(1.0, max(0.0, ((vx - ax) * ex + (vy - ay) * ey) / (ex * ex + ey * ey)))
            cx, cy = ax + t * ex, ay + t * ey
            lo, hi = 0.0, 1.0
            for _ in range(20):
                mid = (lo + hi) / 2.0
                mx, my = vx + mid * (cx - vx), vy + mid * (cy - vy)
                if geometry.segment_free(ax, ay, mx, my) and geometry.segment_free(mx, my, bx, by):
                    lo = mid
                else:
                    hi = mid
            if lo > 0.0:
                points[i] = (vx + lo * (cx - vx), vy + lo * (cy - vy))
                moved = max(moved, lo * math.hypot(cx - vx, cy - vy))
            i += 1
        if moved < 1e-4:
            break
    return points


def _walk(
    task: Task, initial_state: np.ndarray, points: list[Point], geometry: _Geometry
) -> np.ndarray:
    """Actions that follow the polyline in steps of length ``_STEP``, as float32 ``(T, 2)``.

    Each step goes to the point of the path at distance ``_STEP`` from the current one, which
    cuts the corners the path turns at; a cut is taken only if it stays free in ``geometry``
    (the grown walls at half margin), otherwise the step stops at a vertex. The final step
    heads straight into the goal disc once it is in reach. Positions are tracked in float32
    exactly as the dynamics compute them, so the replay lands where planned.
    """
    goal = (float(initial_state[2]), float(initial_state[3]))
    position = np.asarray(initial_state[:2], dtype=np.float32).copy()
    on_path = points[0]  # the float64 point of the path the agent is at
    segment = 0  # ... which lies on segment points[segment] -> points[segment + 1]
    actions: list[np.ndarray] = []
    radius = task.goal_radius
    for _ in range(task.max_steps):
        px, py = on_path
        gap = math.hypot(goal[0] - px, goal[1] - py)
        if gap <= _STEP + radius - 1e-6 and geometry.segment_free(px, py, *goal):
            # The goal disc is one step away: go straight for the goal (or onto it).
            scale = min(1.0, _STEP / gap) if gap > 0.0 else 0.0
            target = (px + scale * (goal[0] - px), py + scale * (goal[1] - py))
            next_segment, finished = segment, True
        else:
            target, next_segment = _next_point(points, on_path, segment, geometry)
            finished = False
        action = np.asarray(target, dtype=np.float32) - position
        actions.append(action)
        position = position + action
        on_path, segment = target, next_segment
        if finished or on_path == points[-1]:
            break
    return np.asarray(actions, dtype=np.float32).reshape(-1, 2)


def _next_point(
    points: list[Point], here: Point, segment: int, geometry: _Geometry
) -> tuple[Point, int]:
    """The point one step ahead of ``here`` along the path, and the segment it lies on."""
    hx, hy = here
    last = len(points) - 1
    # The farthest vertex ahead still within one step.
    j = segment
    while j < last and math.dist(points[j + 1], here) <= _STEP:
        j += 1
    if j == last:
        candidate, on = points[last], last - 1
    else:
        # Where the circle of radius _STEP around ``here`` leaves the path, on segment
        # j -> j+1: points[j] is inside the circle (or starts the segment), points[j+1] not.
        (ax, ay), (bx, by) = points[j], points[j + 1]
        ex, ey = bx - ax, by - ay
        fx, fy = ax - hx, ay - hy
        a = ex * ex + ey * ey
        b = 2.0 * (fx * ex + fy * ey)
        c = fx * fx + fy * fy - _STEP * _STEP
        t = (-b + math.sqrt(max(0.0, b * b - 4.0 * a * c))) / (2.0 * a)
        t = min(1.0, max(0.0, t))
        candidate, on = (ax + t * ex, ay + t * ey), j
    # Along the current segment the step is on the path itself; a cut needs checking.
    if on == segment or geometry.segment_free(hx, hy, *candidate):
        return candidate, on
    # The cut hits a grown wall: stop at the last vertex whose cut is free instead.
    for k in range(j, segment, -1):
        if geometry.segment_free(hx, hy, *points[k]):
            return points[k], k
    return points[segment + 1], segment + 1


class RRTStarOracle:
    """Demos from OMPL's RRT* on a task's map, replayed in the exact dynamics.

    Example::

        oracle = RRTStarOracle(load_task("nav-1"), OracleConfig(seed=3))
        demo = oracle.demonstrate(task.sample_initial_states(rng, 1)[0])
        demo.actions  # float32 (T, 2), every step of length <= 1

    ``demonstrate`` is a pure function of the config, the task and the query, so a trainer
    seeded the same way gets the same demos in any process.
    """

    def __init__(self, task: Task, config: OracleConfig | None = None) -> None:
        self.task = task
        self.config = config if config is not None else OracleConfig()
        if not self.config.margins or min(self.config.margins) <= 0.0:
            raise ValueError("OracleConfig.margins must be a non-empty tuple of positive margins")
        if self.config.max_attempts < 1 or self.config.planning_iterations < 1:
            raise ValueError("OracleConfig.max_attempts and planning_iterations must be >= 1")

    def demonstrate(self, initial_state: np.ndarray) -> Trajectory:
        """A successful demo from ``initial_state`` (float32 ``(x, y, x_goal, y_goal)``).

        Raises:
            ValueError: the state cannot start an episode of the task.
            OracleError: no attempt produced a demo that reaches the goal.
        """
        state = np.asarray(initial_state, dtype=np.float32).reshape(-1)
        reason = dynamics.invalid_start_reason(self.task, state)
        if reason is not None:
            raise ValueError(f"invalid initial_state: {reason}")
        start = (float(state[0]), float(state[1]))
        goal = (float(state[2]), float(state[3]))
        if math.dist(start, goal) <= self.task.goal_radius:
            return self._one_step(state)
        levels = self._levels(start, goal)
        if not levels:  # unreachable: invalid_start_reason rejects starts on a wall
            raise OracleError(f"the start ({start[0]:g}, {start[1]:g}) lies on a wall")
        config, failures = self.config, []
        for attempt in range(config.max_attempts):
            geometry = levels[min(attempt, len(levels) - 1)]
            if geometry.segment_free(*start, *goal):
                points = [start, goal]
            else:
                seed = _seed_for(config.seed, state, attempt)
                planned = _rrt_star(
                    self.task,
                    geometry,
                    start,
                    goal,
                    seed,
                    config.planning_iterations * (attempt + 1),
                    config.max_planning_time,
                )
                if planned is None:
                    failures.append(f"margin {geometry.margin:g}: no path")
                    continue
                if planned[-1] != goal and geometry.segment_free(*planned[-1], *goal):
                    # The path ends somewhere in the goal disc; aimed at the goal itself, the
                    # shortcuts make it the shortest path there, and the walk then leaves it
                    # for the disc as soon as the disc is one step away.
                    planned.append(goal)
                points = _tighten(_shortcut(planned, geometry), geometry)
            half = _Geometry(
                self.task,
                geometry.margin / 2.0,
                config.end_clearance / 2.0,
                geometry.border_margin / 2.0,
            )
            demo = replay(self.task, state, _walk(self.task, state, points, half))
            if demo.success:
                return demo
            ending = "truncated" if demo.truncated else "collided"
            failures.append(f"margin {geometry.margin:g}: replay {ending}")
        raise OracleError(
            f"no demo from {state.tolist()} on task '{self.task.name}' after "
            f"{config.max_attempts} attempts ({'; '.join(failures)})"
        )

    def _one_step(self, state: np.ndarray) -> Trajectory:
        """The demo from a start already in the goal disc: one step, onto the goal if clear.

        The goal is checked before collisions, so any step that stays in the disc succeeds;
        still, a demo should not cross a wall, so with a wall in the way the agent stays put.
        """
        position, goal = state[None, :2], state[None, 2:]
        offset = (goal - position).astype(np.float64)
        distance = float(np.hypot(*offset[0]))
        action = offset * min(1.0, _STEP / distance) if distance > 0.0 else offset
        target = (position + action).astype(np.float32)
        if dynamics.segments_touch(position, target, self.task.wall_array)[0]:
            action = np.zeros_like(action)
        demo = replay(self.task, state, action)
        if not demo.success:  # the dynamics make this impossible; guard against edits
            raise OracleError(f"no one-step demo from {state.tolist()}")
        return demo

    def _levels(self, start: Point, goal: Point) -> list[_Geometry]:
        """The geometries to try, from the largest margin that leaves the start free."""
        width, height = self.task.size
        to_border = min(start[0], start[1], width - start[0], height - start[1])
        to_border = min(to_border, goal[0], goal[1], width - goal[0], height - goal[1])
        border = min(self.config.border_margin, to_border / 2.0)
        levels = []
        # Only the start must be free: the path may end anywhere in the goal disc, so a goal
        # inside a grown wall (or on a wall) can still be reached.
        for margin in sorted(set(self.config.margins), reverse=True):
            geometry = _Geometry(self.task, margin, self.config.end_clearance, border)
            if geometry.point_free(*start):
                levels.append(geometry)
        nearest = _distance_to_walls(self.task, start)
        if not levels and nearest > 0.0:
            # A start closer to a wall than every margin: use half its distance to the wall
            # (a box of margin m lies within m * sqrt(2) of its wall).
            levels.append(_Geometry(self.task, nearest / 2.0, self.config.end_clearance, border))
        return levels


def _distance_to_walls(task: Task, point: Point) -> float:
    """Euclidean distance from ``point`` to the nearest wall (infinite without walls)."""
    best = math.inf
    x, y = point
    for (ax, ay), (bx, by) in task.walls:
        ex, ey = bx - ax, by - ay
        t = min(1.0, max(0.0, ((x - ax) * ex + (y - ay) * ey) / (ex * ex + ey * ey)))
        best = min(best, math.hypot(x - ax - t * ex, y - ay - t * ey))
    return best
