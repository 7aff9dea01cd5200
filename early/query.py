"""When to ask for a demo and which one: the EARLY query rule (Algorithm 1 of the paper).

After every roll-out the caller reports its feature (the initial state) and its
uncertainty; the rule answers with the feature to ask a demonstrator for, or
``None``::

    rule = EarlyQuery(history=20, ratio=0.35, budget=60)
    for episode in rollouts:
        feature = rule.observe(episode.initial_state, uncertainty)
        if feature is not None:
            demo = demonstrator.demonstrate(feature)

Two ablations of the paper reuse the rule and change one half of it each:
:class:`BernoulliQuery` (*when*: a coin with probability ``ratio`` instead of the
threshold) and :class:`CurrentQuery` (*what*: the roll-out's own feature instead of
the history's most uncertain one).
"""

from __future__ import annotations

from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np


def ratio_problem(ratio: float) -> str | None:
    """What is wrong with ``ratio`` as a query ratio (it must lie in [0, 1]), or None.

    The one bound behind the rule's own check, a task file's ``r_query`` and
    ``early train --r-query``; each prefixes it with the name its user knows.
    """
    return None if 0.0 <= ratio <= 1.0 else f"must lie in [0, 1], got {ratio}"


THRESHOLD_RULES = ("history", "reference")
"""Where :class:`EarlyQuery`'s threshold comes from (see its docstring)."""


def query_id(kind: str, number: int) -> str:
    """The id of a run's query, the same inline and distributed: in the demo store, in
    ``queries.csv`` and on the bus. ``kind`` is ``"q"`` for an episode query (numbered
    from 1, :attr:`QueryDecision.query_id`), ``"u"`` for an up-front demo and ``"t"``
    for an I-ARLD takeover (both numbered from 0)::

        query_id("q", 1)   # "q0001"
    """
    return f"{kind}{number:04d}"


@dataclass
class QueryDecision:
    """What the rule saw for one roll-out (a row of ``queries.csv`` when it queried)."""

    feature: np.ndarray | None  # what to ask for, None when no query
    threshold: float | None  # None until the history is full
    feature_uncertainty: float | None = None  # the queried feature's uncertainty
    query_id: str | None = None  # the query's id ("q0001" for the first), None when no query


class EarlyQuery:
    """The shifting-history query rule.

    Keeps the last ``history + 1`` (feature, uncertainty) pairs. Once full, the
    threshold is the sorted-descending uncertainty at index
    ``round(history * ratio)``; a roll-out strictly above it triggers a query for
    the most uncertain feature in the history (not necessarily its own), while
    fewer than ``budget`` demos were asked for. Then the oldest entry is dropped.

    ``threshold_rule="reference"`` is the paper's published code: the threshold is
    taken among the ``history`` roll-outs before this one, at index
    ``int(history * ratio) - 1``, and a roll-out at or above it triggers. For a
    ratio of 0.35 both ask when the roll-out is among the 7 most uncertain of the
    21; they differ on ties and on ratios where the two indices round apart.

    ``distinct=True`` is a variant, not the paper's rule: the queried entry leaves
    the history instead of the oldest one, so one feature is never asked for twice
    while it would otherwise stay the history's maximum (in the paper's rule it is
    asked for again at every trigger until it ages out).

    ``failed_only=True`` is another variant: a start whose roll-out reached the goal
    is never asked for. Its entry still counts towards the threshold, but the query
    goes to the most uncertain start that failed, and a trigger with none in the
    history asks nothing and keeps the budget. The mean TD error is largest where a
    terminal reward surprised the critics, success as much as a crash, so the paper's
    rule also spends demos on starts the agent has just solved.

    :meth:`state` and :meth:`restore` carry what the rule has seen across a restart
    (the broker's snapshot); its settings are its constructor's::

        saved = rule.state()                 # plain lists and numbers, JSON-ready
        again = EarlyQuery(history=20, ratio=0.35, budget=60)
        again.restore(saved)                 # decides as `rule` would from here on
    """

    def __init__(
        self,
        history: int = 20,
        ratio: float = 0.35,
        budget: int = 60,
        distinct: bool = False,
        threshold_rule: str = "history",
        failed_only: bool = False,
    ):
        if history < 1:
            raise ValueError(f"history must be at least 1, got {history}")
        if problem := ratio_problem(ratio):
            raise ValueError(f"ratio {problem}")
        if budget < 0:
            raise ValueError(f"budget must not be negative, got {budget}")
        if threshold_rule not in THRESHOLD_RULES:
            raise ValueError(
                f"unknown threshold rule '{threshold_rule}'; choose one of "
                f"{', '.join(THRESHOLD_RULES)}"
            )
        self.history = history
        self.ratio = ratio
        self.budget = budget
        self.distinct = distinct
        self.threshold_rule = threshold_rule
        self.failed_only = failed_only
        if threshold_rule == "reference":
            self.threshold_index = max(int(history * ratio) - 1, 0)
        else:
            self.threshold_index = round(history * ratio)
        self.features: deque[np.ndarray] = deque()
        self.uncertainties: deque[float] = deque()
        self.solved: deque[bool] = deque()
        self.used = 0
        self.threshold: float | None = None

    @property
    def remaining(self) -> int:
        return self.budget - self.used

    def observe(
        self, feature: np.ndarray, uncertainty: float, solved: bool = False
    ) -> np.ndarray | None:
        """Record one roll-out; return the feature to query, or ``None``."""
        return self.decide(feature, uncertainty, solved=solved).feature

    def decide(
        self, feature: np.ndarray, uncertainty: float, may_ask: bool = True, solved: bool = False
    ) -> QueryDecision:
        """Like :meth:`observe`, also returning the threshold the decision used.

        ``may_ask=False`` records the roll-out without asking (the reference code
        does not ask before its buffers hold a batch). ``solved`` says the roll-out
        reached the goal; only ``failed_only`` looks at it.
        """
        if not np.isfinite(uncertainty):
            raise ValueError(f"uncertainty must be finite, got {uncertainty}")
        self.features.append(np.array(feature, dtype=np.float32, copy=True))
        self.uncertainties.append(float(uncertainty))
        self.solved.append(bool(solved))
        if len(self.uncertainties) < self.history + 1:
            return QueryDecision(None, None)
        ranked = list(self.uncertainties)
        if self.threshold_rule == "reference":
            ranked.pop()  # the roll-out is compared with the history before it
        ordered = sorted(ranked, reverse=True)
        self.threshold = ordered[self.threshold_index]
        decision = QueryDecision(None, self.threshold)
        leaving = 0  # the oldest entry
        asks = may_ask and self.used < self.budget
        chosen = self.choose() if asks and self.triggered(uncertainty, self.threshold) else None
        if chosen is not None:
            self.used += 1
            decision = QueryDecision(
                self.features[chosen].copy(),
                self.threshold,
                self.uncertainties[chosen],
                query_id("q", self.used),
            )
            if self.distinct:
                leaving = chosen
        del self.features[leaving]
        del self.uncertainties[leaving]
        del self.solved[leaving]
        return decision

    def state(self) -> dict[str, Any]:
        """What the rule has seen, as plain JSON-ready values: the demos it asked for
        (``used``), its last ``threshold`` and its history, oldest first, with whether
        each roll-out reached the goal (not the coin
        of :class:`BernoulliQuery`, which a restored rule draws afresh)."""
        return {
            "used": self.used,
            "threshold": self.threshold,
            "features": [feature.tolist() for feature in self.features],
            "uncertainties": list(self.uncertainties),
            "solved": list(self.solved),
        }

    def restore(self, state: Mapping[str, Any]) -> None:
        """Continue from a :meth:`state` (of a rule with the same settings)."""
        features = [np.asarray(f, dtype=np.float32) for f in state["features"]]
        uncertainties = [float(u) for u in state["uncertainties"]]
        # A snapshot from before the rule kept outcomes: treat its roll-outs as failed.
        solved = [bool(s) for s in state.get("solved", [False] * len(features))]
        if (
            len({len(features), len(uncertainties), len(solved)}) > 1
            or len(features) > self.history
        ):
            raise ValueError(
                f"a history of {len(features)} features, {len(uncertainties)} "
                f"uncertainties and {len(solved)} outcomes does not fit a rule of "
                f"history {self.history}"
            )
        threshold = state.get("threshold")
        self.used = int(state["used"])
        self.threshold = None if threshold is None else float(threshold)
        self.features = deque(features)
        self.uncertainties = deque(uncertainties)
        self.solved = deque(solved)

    def triggered(self, uncertainty: float, threshold: float) -> bool:
        """*When*: the roll-out is more uncertain than the history's threshold (or as
        uncertain, under the reference rule)."""
        if self.threshold_rule == "reference":
            return uncertainty >= threshold
        return uncertainty > threshold

    def choose(self) -> int | None:
        """*What*: the index in the history of the feature to ask for (the most
        uncertain; under ``failed_only`` the most uncertain that failed, or ``None``)."""
        if not self.failed_only:
            return int(np.argmax(self.uncertainties))
        failed = [i for i, solved in enumerate(self.solved) if not solved]
        if not failed:
            return None
        return max(failed, key=lambda i: self.uncertainties[i])


class BernoulliQuery(EarlyQuery):
    """Ablation ``early-bernoulli``: ask with probability ``ratio`` after each roll-out.

    Everything else is EARLY's: the rule waits for a full history, asks for its most
    uncertain feature and spends at most ``budget``. Only the trigger ignores the
    uncertainty, so the comparison isolates EARLY's *when*::

        rule = BernoulliQuery(history=20, ratio=0.35, budget=60, rng=np.random.default_rng(0))
    """

    def __init__(
        self,
        history: int = 20,
        ratio: float = 0.35,
        budget: int = 60,
        rng: np.random.Generator | None = None,
        threshold_rule: str = "history",
        failed_only: bool = False,
    ):
        super().__init__(
            history, ratio, budget, threshold_rule=threshold_rule, failed_only=failed_only
        )
        self.rng = rng if rng is not None else np.random.default_rng()

    def triggered(self, uncertainty: float, threshold: float) -> bool:
        return bool(self.rng.random() < self.ratio)


class CurrentQuery(EarlyQuery):
    """Ablation ``early-current``: when to ask as EARLY, but ask for the roll-out's own start.

    Isolates EARLY's *what*: the history's most uncertain feature is not used::

        rule = CurrentQuery(history=20, ratio=0.35, budget=60)
    """

    def choose(self) -> int | None:
        latest = len(self.uncertainties) - 1  # the entry just appended
        return None if self.failed_only and self.solved[latest] else latest
