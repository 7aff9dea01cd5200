"""Whether a run can still get its demos: the demonstrators' liveliness, sans-I/O.

The learner feeds it every change of a demonstrator's token (an RRT* worker or a
teaching station) and asks how long none has been alive while demos are still owed.
The clock is the caller's::

    watch = DemonstratorWatch(now=0.0)
    watch.changed("rrt-0", alive=True, now=1.0)
    watch.changed("rrt-0", alive=False, now=5.0)
    watch.absent_for(now=45.0)        # 40.0: past NO_DEMONSTRATOR_AFTER, say so
    watch.absent_total(now=45.0)      # 41.0: the first second counts too
"""

from __future__ import annotations

# Seconds without a demonstrator after which a run owing demos says it cannot get them:
# longer than an RRT* worker's start and a supervised restart's back-off.
NO_DEMONSTRATOR_AFTER = 30.0


class DemonstratorWatch:
    """The demonstrators alive, and since when there has been none."""

    def __init__(self, now: float):
        self.alive: set[str] = set()
        self._none_since: float | None = now
        self._absent_before = 0.0  # seconds of the gaps that have ended

    def changed(self, ident: str, alive: bool, now: float) -> None:
        if alive:
            if not self.alive and self._none_since is not None:
                self._absent_before += now - self._none_since
                self._none_since = None
            self.alive.add(ident)
            return
        self.alive.discard(ident)
        if not self.alive and self._none_since is None:
            self._none_since = now

    def absent_for(self, now: float) -> float:
        """Seconds since the last demonstrator went (0 while one is alive)."""
        return 0.0 if self._none_since is None else max(0.0, now - self._none_since)

    def absent_total(self, now: float) -> float:
        """Seconds without any demonstrator since the watch began."""
        return self._absent_before + self.absent_for(now)


def absence_note(seconds: float, demos_used: int, demo_budget: int) -> str:
    """What a progress line says when demos are owed and nobody can make them ("" if not)."""
    if seconds < NO_DEMONSTRATOR_AFTER or demos_used >= demo_budget:
        return ""
    return (
        f"no demonstrator alive for {seconds:.0f} s: "
        f"{demo_budget - demos_used} of {demo_budget} demos cannot come"
    )
