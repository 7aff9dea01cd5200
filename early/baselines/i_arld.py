"""I-ARLD (Chen et al.): ask for help at uncertain *states*; the teacher takes over briefly.

The learner is EARLY's (SAC on the dual replay); what differs is when and how demos come:

- Every state the agent is about to act in is scored by the policy's own doubt,
  ``u(s) = |std(s)|`` (the norm of the Gaussian policy's action std, before tanh).
- A shifting history keeps the last ``history`` (5000) scores. Once it is full, a state
  whose score beats the history's top ``ratio`` (0.1) fraction triggers a query.
- On a query the oracle plans from the current, mid-episode state and *takes over*
  for at most ``takeover_steps`` (10) steps of the same episode; then the agent goes on
  from wherever the oracle left it. The steps are environment steps (they count towards
  the run's budget) and go to the demo buffer as one short demo.
- The whole run gets ``step_budget`` (1500) teacher steps, about 60 demos' worth; the
  last takeover is cut to what remains.

::

    teacher = IARLDTeacher(IARLDConfig(), oracle, sac.actor)
    takeover = teacher.consider(obs)         # None, or the oracle's next few actions
    ...                                      # the trainer steps them through the env
    teacher.finish(takeover, steps_taken)    # spends exactly the steps taken
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from early.config import IARLDConfig
from early.demonstrator import Demonstrator, OracleError
from early.sac import Actor


@torch.no_grad()
def action_std_norm(actor: Actor, obs: np.ndarray) -> float:
    """``|std(s)|``: the norm of the policy's (pre-tanh) action std at one state."""
    _, log_std = actor(torch.as_tensor(np.asarray(obs, dtype=np.float32)).reshape(1, -1))
    return float(log_std.exp().norm())


class StateQuery:
    """When to ask, per state, and for how many teacher steps, within the step budget.

    ``decide`` returns the number of teacher steps granted (0: do not ask); the caller
    reports how many it used with ``spend``, which may be fewer (the episode ended)::

        rule = StateQuery(history=5000, ratio=0.1, takeover_steps=10, step_budget=1500)
        granted = rule.decide(u)             # 0 or 1..10
        rule.spend(taken)                    # taken <= granted
    """

    def __init__(
        self,
        history: int = 5000,
        ratio: float = 0.1,
        takeover_steps: int = 10,
        step_budget: int = 1500,
    ):
        if history < 1 or takeover_steps < 1 or step_budget < 0:
            raise ValueError("history and takeover_steps must be >= 1, step_budget >= 0")
        if not 0.0 <= ratio <= 1.0:
            raise ValueError(f"ratio must lie in [0, 1], got {ratio}")
        self.history = history
        self.takeover_steps = takeover_steps
        self.step_budget = step_budget
        self.threshold_index = min(round(history * ratio), history - 1)
        self.uncertainties: deque[float] = deque(maxlen=history)
        self.used = 0
        self.granted = 0  # steps granted and not yet reported
        self.threshold: float | None = None

    @property
    def remaining(self) -> int:
        return self.step_budget - self.used

    def decide(self, uncertainty: float) -> int:
        """Record one state's uncertainty; return the teacher steps granted for it."""
        if self.granted:
            raise RuntimeError("a takeover is still running: spend() its steps first")
        self.uncertainties.append(float(uncertainty))
        if len(self.uncertainties) < self.history:
            return 0
        self.threshold = sorted(self.uncertainties, reverse=True)[self.threshold_index]
        if uncertainty <= self.threshold or self.remaining <= 0:
            return 0
        self.granted = min(self.takeover_steps, self.remaining)
        return self.granted

    def spend(self, steps: int) -> None:
        """Report the steps the takeover really took (the episode may have ended first)."""
        if not 0 <= steps <= self.granted:
            raise ValueError(f"a takeover granted {self.granted} steps cannot take {steps}")
        self.used += steps
        self.granted = 0


@dataclass
class Takeover:
    """The oracle's next actions from ``start``, and why it was asked."""

    start: np.ndarray
    actions: np.ndarray  # (k, 2), k <= the steps granted
    uncertainty: float
    threshold: float


class IARLDTeacher:
    """The query rule, the policy it measures and the oracle that takes over."""

    def __init__(self, config: IARLDConfig, oracle: Demonstrator, actor: Actor):
        self.rule = StateQuery(
            config.history, config.ratio, config.takeover_steps, config.step_budget
        )
        self.oracle = oracle
        self.actor = actor
        self.takeovers = 0  # finished so far
        self.failed_plans = 0  # queries the oracle could not answer (no budget spent)

    def consider(self, obs: np.ndarray) -> Takeover | None:
        """Score the state the agent is in; plan a takeover when the rule asks for one."""
        if self.rule.remaining <= 0:
            return None  # the budget is spent: no need to score states any more
        u = action_std_norm(self.actor, obs)
        granted = self.rule.decide(u)
        if granted == 0:
            return None
        try:
            # The oracle plans a whole episode from this mid-episode state; only its
            # first steps are used.
            plan = self.oracle.demonstrate(obs)
        except OracleError:
            self.failed_plans += 1
            self.rule.spend(0)  # nothing shown, nothing spent
            return None
        assert self.rule.threshold is not None
        return Takeover(np.array(obs, copy=True), plan.actions[:granted], u, self.rule.threshold)

    def finish(self, takeover: Takeover, steps: int) -> None:
        """The takeover is over after ``steps`` environment steps."""
        self.rule.spend(steps)
        self.takeovers += 1

    def state(self) -> dict[str, Any]:
        """What a resumed run needs to ask as this one would have: the rule's history,
        its budget spent and the counts (the oracle plans each query from its seed)."""
        return {"rule": self.rule, "takeovers": self.takeovers, "failed_plans": self.failed_plans}

    def restore(self, state: dict[str, Any]) -> None:
        self.rule = state["rule"]
        self.takeovers, self.failed_plans = state["takeovers"], state["failed_plans"]
