"""The learner service's Prometheus metrics, one object shared by its parts.

Each part of the service counts what it does on the same registry as the service::

    metrics = LearnerMetrics(runtime.registry)
    metrics.updates.inc(32)
    metrics.success_rate.set(0.91)
"""

from __future__ import annotations

import math

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram


class LearnerMetrics:
    """The learner's Prometheus metrics, on the service's own registry."""

    def __init__(self, registry: CollectorRegistry):
        def gauge(name: str, doc: str) -> Gauge:
            return Gauge(name, doc, registry=registry)

        def counter(name: str, doc: str) -> Counter:
            return Counter(name, doc, registry=registry)

        self.env_steps = counter("early_learner_env_steps", "Env steps received and learned from")
        self.updates = counter("early_learner_updates", "SAC gradient updates")
        self.agent_size = gauge("early_learner_replay_agent_size", "Agent buffer transitions")
        self.demo_size = gauge("early_learner_replay_demo_size", "Demo buffer transitions")
        self.demos = counter("early_learner_demos", "Demos in the replay (stored, then learned)")
        self.duplicates = counter(
            "early_learner_demos_duplicate", "Demos received again under a stored query id"
        )
        self.store_seconds = Histogram(
            "early_learner_demo_store_seconds",
            "Time to store a demo durably before acking it",
            buckets=(0.001, 0.003, 0.01, 0.03, 0.1, 0.3, 1.0, 3.0),
            registry=registry,
        )
        self.weight_version = gauge("early_learner_weight_version", "Last published weights")
        self.success_rate = gauge("early_learner_success_rate", "Last evaluation's success rate")
        self.backlog = gauge("early_learner_update_backlog", "Updates owed for data received")
        self.lost = counter(
            "early_learner_transition_batches_lost", "Transition batches missing from seq gaps"
        )
        self.consumed = gauge(
            "early_learner_consumed_steps",
            "Env steps received and trained on (what credit follows)",
        )
        self.actors = gauge("early_learner_actors", "Live actors")
        self.success_rate.set(math.nan)
