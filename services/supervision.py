"""When to start a service again that exited before its run was complete: sans-I/O.

A service that exits is started again after a back-off that doubles with each
exit still remembered (``first_delay``, ``2 * first_delay``, ... up to
``max_delay``); one that exits ``crash_loop`` times within ``window`` seconds is
crash-looping, and the run stops rather than restart it forever (as systemd's
``StartLimitBurst`` and Erlang/OTP's restart intensity do). The clock is the
caller's::

    policy = RestartPolicy()
    delay = policy.exited("broker", now=10.0)   # 1.0: start it again at 11.0
    policy.restarted("broker")
    policy.restarts["broker"]                   # 1
    policy.exited("broker", now=11.5)           # 2.0 ... CrashLoop at the fifth within 60 s
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field


class CrashLoop(RuntimeError):
    """A service exited too often too quickly to be started again."""


@dataclass
class RestartPolicy:
    first_delay: float = 1.0  # seconds before the first restart
    max_delay: float = 10.0
    crash_loop: int = 5  # this many exits ...
    window: float = 60.0  # ... within this many seconds stop the run
    restarts: dict[str, int] = field(default_factory=dict)  # per service, so far
    _exits: dict[str, deque[float]] = field(default_factory=dict)

    def exited(self, name: str, now: float) -> float:
        """``name`` exited at ``now``: the seconds to wait before starting it again.

        :class:`CrashLoop` if that was its ``crash_loop``-th exit within ``window``.
        """
        exits = self._exits.setdefault(name, deque())
        exits.append(now)
        while exits and exits[0] < now - self.window:
            exits.popleft()
        if len(exits) >= self.crash_loop:
            raise CrashLoop(f"{name} exited {len(exits)} times within {self.window:.0f} s")
        return min(self.max_delay, self.first_delay * 2 ** (len(exits) - 1))

    def restarted(self, name: str) -> None:
        self.restarts[name] = self.restarts.get(name, 0) + 1


@dataclass
class Liveliness:
    """Which services live as processes but not on the bus: their token gone too long.

    A service whose token was seen and then went (a stopped process, a wedged
    session: zenoh drops a session that misses its lease) and stays gone for
    ``lost_after`` seconds is unresponsive, and is killed to be started again. A
    service is judged only once its token was seen since it was last started::

        watch = Liveliness(lost_after=15.0)
        watch.started("broker", now=0.0)
        watch.changed("broker", alive=True, now=2.0)
        watch.changed("broker", alive=False, now=10.0)
        watch.unresponsive(now=30.0)          # ["broker"]
    """

    lost_after: float = 15.0
    _gone_since: dict[str, float] = field(default_factory=dict)
    _seen: set[str] = field(default_factory=set)

    def started(self, name: str, now: float) -> None:
        self._seen.discard(name)
        self._gone_since.pop(name, None)

    def changed(self, name: str, alive: bool, now: float) -> None:
        if alive:
            self._seen.add(name)
            self._gone_since.pop(name, None)
        elif name in self._seen:
            self._gone_since.setdefault(name, now)

    def unresponsive(self, now: float) -> list[str]:
        return sorted(n for n, t in self._gone_since.items() if now - t >= self.lost_after)

    def gone_for(self, name: str, now: float) -> float:
        return now - self._gone_since[name] if name in self._gone_since else 0.0
