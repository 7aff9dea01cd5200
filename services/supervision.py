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
