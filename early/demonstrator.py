"""What answers a query with a demo, without the planner: the :class:`Demonstrator`
protocol, :class:`OracleError` and the RRT* oracle's settings.

Code that takes any demonstrator, catches its failures or configures the oracle
(evaluation, I-ARLD, a run's config) imports this rather than :mod:`early.oracle`,
which loads OMPL; :mod:`early.oracle` exports these names too.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from early.trajectory import Trajectory


class OracleError(RuntimeError):
    """The oracle could not produce a demo that reaches the goal for this query."""


@runtime_checkable
class Demonstrator(Protocol):
    """Anything that answers a query with a demo: the RRT* oracle, a human at a station...

    Code that collects demos takes any of them::

        def collect(demonstrator: Demonstrator, starts: np.ndarray) -> list[Trajectory]:
            return [demonstrator.demonstrate(s) for s in starts]
    """

    def demonstrate(self, initial_state: np.ndarray) -> Trajectory: ...


@dataclass(frozen=True)
class OracleConfig:
    """Settings of :class:`RRTStarOracle`.

    Attributes:
        margins: the wall margins (half-thickness of the grown walls) to try, largest first.
            Attempt ``k`` uses the ``k``-th margin that leaves the start outside the grown
            walls; later attempts keep the smallest one. (The goal may lie inside: the path
            only has to end in the goal disc.)
        end_clearance: how far a grown wall extends past each end of the wall, capped at the
            margin. Kept small: the nav maps' gap between x = 13 and x = 15 is only 2 wide.
        border_margin: distance the path keeps from the map border, capped at half the start's
            and the goal's own distance to the border (a start at x = 0.01 stays valid).
        planning_iterations: RRT* iterations of the first attempt; attempt ``k`` (from 0) gets
            ``k + 1`` times as many. Counting iterations rather than seconds is what makes
            demos reproducible.
        max_planning_time: seconds after which an attempt is stopped anyway. A safety net for
            a stalled machine only: if it fires, that demo is no longer reproducible.
        max_attempts: planning attempts per query before :class:`OracleError`.
        seed: root of the per-query planner seeds.
    """

    margins: tuple[float, ...] = (1.0, 0.5, 0.25, 0.1, 0.03, 0.01)
    end_clearance: float = 0.1
    border_margin: float = 0.5
    planning_iterations: int = 600
    max_planning_time: float = 10.0
    max_attempts: int = 8
    seed: int = 0
