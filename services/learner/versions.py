"""The learner's weight versions: each publication of SAC's parts under its own number.

After every update only the policy goes out (a third of the bytes); the critics go out
once an episode has been trained on, for its actor to score it with. A version names one
set of critics, and each start of the learner numbers its versions above every version
an earlier start published, because actors take only a newer version than theirs::

    versions = WeightVersions(learner, weights_out, metrics, incarnation=0)
    versions.publish()                   # version 0, policy and critics: actors start with it
    versions.publish(("actor",))         # version 1, the policy alone
    versions.publish_critics()           # 1: the critics, as version 1's, since no update came
    versions.publish(republish=True)     # version 1 again, for an actor that has none
"""

from __future__ import annotations

import zenoh

from early.learner import Learner
from services.bus import Publisher
from services.learner.metrics import LearnerMetrics
from services.learner.weights import PARTS, WeightsWire

# Versions of one start of the learner: start k numbers its weights from k * VERSION_STRIDE,
# which keeps 2**21 starts of 2**32 versions each within the messages' counter bound.
VERSION_STRIDE = 2**32


class WeightVersions:
    """Numbers and publishes the learner's SAC weights, keeping the last version for re-sends."""

    def __init__(
        self,
        learner: Learner,
        weights_out: Publisher,
        metrics: LearnerMetrics,
        incarnation: int = 0,
    ):
        self.learner = learner
        self.weights_out = weights_out
        self.metrics = metrics
        self.version = incarnation * VERSION_STRIDE - 1
        self.weights: zenoh.ZBytes | None = None  # the last version published, for re-sends
        self.wires: dict[tuple[str, ...], WeightsWire] = {}  # by the parts they carry
        self.published_at_update = 0

    def publish(self, parts: tuple[str, ...] = PARTS, republish: bool = False) -> None:
        """The current weights' ``parts`` as the next version, or (``republish``) the last
        version again, with whichever parts it had."""
        if not republish or self.weights is None:
            self.version += 1
            self.published_at_update = self.learner.sac.updates
            # As ZBytes: zenoh copies the buffer once, and a re-send copies nothing.
            self.weights = zenoh.ZBytes(self.wire(parts).payload(self.version))
            self.metrics.weight_version.set(self.version)
        self.weights_out.put(self.weights)

    def wire(self, parts: tuple[str, ...]) -> WeightsWire:
        """The writer of ``Weights`` messages carrying ``parts``, made on first use."""
        if parts not in self.wires:
            self.wires[parts] = WeightsWire(self.learner.sac, parts)
        return self.wires[parts]

    def publish_critics(self) -> int:
        """The critics as they are now, for scoring an episode just trained on; their version.

        They belong to the last version published, or, if updates came since it, go out
        with the policy as a new version.
        """
        if self.learner.sac.updates > self.published_at_update:
            self.publish()
        else:
            self.weights_out.put(self.wire(("critic",)).payload(self.version))
        return self.version

    def updates_since(self) -> int:
        """Updates since the last version was published."""
        return self.learner.sac.updates - self.published_at_update
