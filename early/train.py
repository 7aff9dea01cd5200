"""The inline trainer: the whole EARLY loop in one process, top to bottom.

Each environment step feeds the agent buffer and triggers one SAC update; each
finished roll-out is scored for uncertainty and shown to the query rule, which
may ask the demonstrator for a whole episode; every ``eval_every`` steps the
deterministic policy is evaluated on the fixed test starts::

    summary = train(TrainConfig(task="nav-1", method="early", steps=100_000, seed=0),
                    run_dir=Path("runs/nav-1-early-0"))
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from early.envs import NavEnv, Task
from early.learner import Learner, Progress, ProgressCallback
from early.oracle import OracleConfig, RRTStarOracle
from early.query import EarlyQuery
from early.run_dir import RunDirectory
from early.sac import SACConfig
from early.trajectory import Trajectory

__all__ = ["METHODS", "Progress", "TrainConfig", "train"]

METHODS = ("early", "sac", "sac-lfd")
UPFRONT_METHODS = ("sac-lfd",)  # demo-then-train: the whole budget before the first step


@dataclass
class TrainConfig:
    """One training run. ``r_query`` of ``None`` takes the task's own ratio."""

    task: str = "nav-1"
    method: str = "early"
    steps: int = 100_000
    seed: int = 0
    eval_every: int = 1000
    eval_episodes: int = 1000
    demo_budget: int = 60
    history: int = 20
    r_query: float | None = None
    distinct_queries: bool = False  # a variant of the rule: see EarlyQuery(distinct=True)
    buffer_capacity: int = 1_000_000
    random_steps: int = 0  # uniform random actions before the policy takes over
    sac: SACConfig = field(default_factory=SACConfig)
    oracle: OracleConfig = field(default_factory=OracleConfig)

    def validate(self) -> None:
        if self.method not in METHODS:
            raise ValueError(f"unknown method '{self.method}'; choose one of {', '.join(METHODS)}")
        for name in ("steps", "eval_every", "eval_episodes", "history", "buffer_capacity"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be at least 1, got {getattr(self, name)}")
        if self.demo_budget < 0:
            raise ValueError(f"demo_budget must not be negative, got {self.demo_budget}")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TrainConfig:
        """The inverse of :meth:`to_dict` (as read back from ``config.json``)."""
        data = dict(data)
        sac = SACConfig(**data.pop("sac", {}))
        oracle_fields = dict(data.pop("oracle", {}))
        if "margins" in oracle_fields:
            oracle_fields["margins"] = tuple(oracle_fields["margins"])
        return cls(**data, sac=sac, oracle=OracleConfig(**oracle_fields))


class EpisodeRecorder:
    """Collects one roll-out step by step into a :class:`Trajectory`."""

    def __init__(self, first_observation: np.ndarray):
        self.observations = [first_observation]
        self.actions: list[np.ndarray] = []
        self.rewards: list[float] = []

    def record(self, action: np.ndarray, reward: float, next_observation: np.ndarray) -> None:
        self.actions.append(action)
        self.rewards.append(reward)
        self.observations.append(next_observation)

    def finish(self, terminated: bool, truncated: bool) -> Trajectory:
        return Trajectory(
            observations=np.asarray(self.observations, dtype=np.float32),
            actions=np.asarray(self.actions, dtype=np.float32),
            rewards=np.asarray(self.rewards, dtype=np.float32),
            terminated=terminated,
            truncated=truncated,
        )


def make_query_rule(config: TrainConfig, task: Task) -> EarlyQuery | None:
    """The method's query rule; ``None`` for methods that never ask."""
    if config.method not in ("early",):
        return None
    ratio = task.r_query if config.r_query is None else config.r_query
    return EarlyQuery(
        history=config.history,
        ratio=ratio,
        budget=config.demo_budget,
        distinct=config.distinct_queries,
    )


def upfront_demo_starts(config: TrainConfig, task: Task) -> np.ndarray:
    """The demo starts of demo-then-train methods: uniform over the task's start distribution.

    What a person or script picks without the agent's guidance; the same for a
    given seed whether the run is inline or distributed.
    """
    rng = np.random.default_rng([config.seed, 0xD3])
    return task.sample_initial_states(rng, config.demo_budget)


def train(
    config: TrainConfig, run_dir: Path, progress: ProgressCallback | None = None
) -> dict[str, Any]:
    """Run one training job inline and return its summary (also written to the run dir)."""
    learner = Learner(config, RunDirectory(run_dir), mode="inline", progress=progress)
    task, run = learner.task, learner.run
    action_rng = np.random.default_rng(config.seed)
    env = NavEnv(task)
    oracle = RRTStarOracle(task, dataclasses.replace(config.oracle, seed=config.seed))
    rule = make_query_rule(config, task)

    def take_demo(query_id: str, feature: np.ndarray) -> Trajectory:
        """Ask the oracle; the learner stores the demo durably, then learns from it."""
        demo = oracle.demonstrate(feature)
        learner.add_demo(query_id, demo, source="rrt")
        return demo

    if config.method in UPFRONT_METHODS:
        for i, feature in enumerate(upfront_demo_starts(config, task)):
            take_demo(f"u{i:04d}", feature)

    status = "completed"
    obs, _ = env.reset(seed=config.seed)
    recorder = EpisodeRecorder(obs)
    try:
        while learner.env_steps < config.steps:
            if learner.env_steps < config.random_steps:
                action = action_rng.uniform(-1.0, 1.0, size=2).astype(np.float32)
            else:
                action = learner.sac.act(obs)
            next_obs, reward, terminated, truncated, _ = env.step(action)
            learner.add_transitions(
                obs[None],
                action[None],
                np.array([reward]),
                next_obs[None],
                np.array([float(terminated)]),
            )
            recorder.record(action, reward, next_obs)
            learner.update()
            obs = next_obs

            if terminated or truncated:
                rollout = recorder.finish(terminated, truncated)
                learner.end_episode(rollout.success)
                if rule is not None:
                    u = learner.uncertainty(rollout)
                    decision = rule.decide(rollout.initial_state, u)
                    if decision.feature is not None:
                        query_id = f"q{rule.used:04d}"
                        demo = take_demo(query_id, decision.feature)
                        x, y, xg, yg = (float(v) for v in decision.feature)
                        run.queries.append(
                            {
                                "env_step": learner.env_steps,
                                "query_id": query_id,
                                "x": x,
                                "y": y,
                                "x_goal": xg,
                                "y_goal": yg,
                                "uncertainty": decision.feature_uncertainty,
                                "threshold": decision.threshold,
                                "trigger_uncertainty": u,
                                "demo_length": demo.length,
                            }
                        )
                obs, _ = env.reset()
                recorder = EpisodeRecorder(obs)
            learner.maybe_evaluate()
    except KeyboardInterrupt:
        status = "interrupted"
    return learner.finish(status)
