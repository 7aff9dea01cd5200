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
import hashlib
import json
import platform
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from early.demo_store import DemoStore
from early.envs import NavEnv, Task, load_task
from early.evaluate import Evaluator, expert_success_rate, steps_to_converge
from early.oracle import OracleConfig, RRTStarOracle
from early.query import EarlyQuery
from early.replay import DualReplay
from early.run_dir import RunDirectory
from early.sac import SAC, SACConfig
from early.torch_setup import configure_torch
from early.trajectory import Trajectory
from early.uncertainty import trajectory_uncertainty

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


@dataclass
class Progress:
    """What the trainer reports after each evaluation (and for the progress bar)."""

    env_step: int
    total_steps: int
    success_rate: float | None
    demos_used: int
    demo_budget: int
    steps_per_second: float
    phase: str = "train"


ProgressCallback = Callable[[Progress], None]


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
    return EarlyQuery(history=config.history, ratio=ratio, budget=config.demo_budget)


def expert_level(
    task: Task,
    oracle: RRTStarOracle,
    evaluator: Evaluator,
    config: TrainConfig,
    progress: ProgressCallback | None,
) -> float:
    """The oracle's success rate on the evaluation starts (cached per machine)."""
    settings = json.dumps(dataclasses.asdict(config.oracle), sort_keys=True)
    key = "rrt-" + hashlib.sha256(settings.encode()).hexdigest()[:12]

    def report(done: int, total: int) -> None:
        if progress is not None:
            progress(Progress(done, total, None, 0, config.demo_budget, 0.0, phase="expert"))

    return expert_success_rate(task, oracle.demonstrate, evaluator.starts, key, report)


def train(
    config: TrainConfig, run_dir: Path, progress: ProgressCallback | None = None
) -> dict[str, Any]:
    """Run one training job inline and return its summary (also written to the run dir)."""
    config.validate()
    configure_torch()
    task = load_task(config.task)
    run = RunDirectory(run_dir)
    run.write_json(
        "config.json",
        {
            "config": config.to_dict(),
            "task": task.to_dict(),
            "mode": "inline",
            "host": platform.node(),
        },
    )
    torch.manual_seed(config.seed)
    sample_generator = torch.Generator().manual_seed(config.seed)
    action_rng = np.random.default_rng(config.seed)

    env = NavEnv(task)
    oracle = RRTStarOracle(task, dataclasses.replace(config.oracle, seed=config.seed))
    evaluator = Evaluator(task, episodes=config.eval_episodes)
    expert = expert_level(task, oracle, evaluator, config, progress)
    sac = SAC(4, 2, env.observation_space.high, config.sac)
    replay = DualReplay(4, 2, config.buffer_capacity)
    store = DemoStore(run.demos_path)
    rule = make_query_rule(config, task)

    started = time.perf_counter()
    env_steps, episodes, losses = 0, 0, None
    history: list[tuple[int, float]] = []
    best = 0.0
    status = "completed"
    obs, _ = env.reset(seed=config.seed)
    recorder = EpisodeRecorder(obs)

    replay_demo_ids: list[str] = []
    recent_success: list[bool] = []

    def take_demo(query_id: str, feature: np.ndarray) -> Trajectory:
        """Ask the oracle, store the demo durably, then give it to the learner."""
        demo = oracle.demonstrate(feature)
        store.add(query_id, demo, env_step=env_steps, source="rrt")
        replay.add_demo(demo)
        replay_demo_ids.append(query_id)
        return demo

    if config.method in UPFRONT_METHODS:
        # Demo starts drawn uniformly from the task's start distribution, as a person
        # or script would pick them without the agent's guidance.
        upfront_rng = np.random.default_rng([config.seed, 0xD3])
        for i, feature in enumerate(task.sample_initial_states(upfront_rng, config.demo_budget)):
            take_demo(f"u{i:04d}", feature)

    def evaluate_now() -> None:
        nonlocal best
        result = evaluator.evaluate(lambda o: sac.act(o, deterministic=True))
        history.append((env_steps, result.success_rate))
        best = max(best, result.success_rate)
        elapsed = time.perf_counter() - started
        run.metrics.append(
            {
                "env_step": env_steps,
                "success_rate": result.success_rate,
                "mean_return": result.mean_return,
                "mean_length": result.mean_length,
                "demos_used": len(replay_demo_ids),
                "episodes": episodes,
                "train_success_rate": float(np.mean(recent_success)) if recent_success else None,
                "updates": sac.updates,
                "critic_loss": None if losses is None else losses.critic,
                "actor_loss": None if losses is None else losses.actor,
                "alpha": None if losses is None else losses.alpha,
                "wall_seconds": elapsed,
            }
        )
        if progress is not None:
            progress(
                Progress(
                    env_steps,
                    config.steps,
                    result.success_rate,
                    len(replay_demo_ids),
                    config.demo_budget,
                    env_steps / max(elapsed, 1e-9),
                )
            )

    try:
        while env_steps < config.steps:
            if env_steps < config.random_steps:
                action = action_rng.uniform(-1.0, 1.0, size=2).astype(np.float32)
            else:
                action = sac.act(obs)
            next_obs, reward, terminated, truncated, _ = env.step(action)
            replay.add_agent(
                obs[None],
                action[None],
                np.array([reward]),
                next_obs[None],
                np.array([float(terminated)]),
            )
            recorder.record(action, reward, next_obs)
            env_steps += 1
            if replay.ready(config.sac.batch_size):
                losses = sac.update(replay.sample(config.sac.batch_size, sample_generator))
            obs = next_obs

            if terminated or truncated:
                episodes += 1
                rollout = recorder.finish(terminated, truncated)
                recent_success = [*recent_success[-99:], rollout.success]
                if rule is not None:
                    u = trajectory_uncertainty(
                        rollout, sac.critic, sac.actor, config.sac.gamma, config.sac.reward_scale
                    )
                    decision = rule.decide(rollout.initial_state, u)
                    if decision.feature is not None:
                        query_id = f"q{rule.used:04d}"
                        demo = take_demo(query_id, decision.feature)
                        x, y, xg, yg = (float(v) for v in decision.feature)
                        run.queries.append(
                            {
                                "env_step": env_steps,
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

            if env_steps % config.eval_every == 0:
                evaluate_now()
    except KeyboardInterrupt:
        status = "interrupted"

    wall = time.perf_counter() - started
    torch.save(
        {
            "sac": sac.state_dict(),
            "sac_config": dataclasses.asdict(config.sac),
            "task": task.to_dict(),
            "env_step": env_steps,
        },
        run.checkpoint_path,
    )
    steps_list = [s for s, _ in history]
    rates = [r for _, r in history]
    summary = {
        "task": task.name,
        "method": config.method,
        "seed": config.seed,
        "mode": "inline",
        "status": status,
        "env_steps": env_steps,
        "episodes": episodes,
        "updates": sac.updates,
        "demos_used": len(replay_demo_ids),
        "demo_budget": config.demo_budget,
        "expert_success_rate": expert,
        "final_success_rate": rates[-1] if rates else None,
        "best_success_rate": best if rates else None,
        "steps_to_converge": steps_to_converge(steps_list, rates, expert),
        "wall_seconds": wall,
        "steps_per_second": env_steps / max(wall, 1e-9),
    }
    run.write_json("summary.json", summary)
    run.close()
    store.close()
    from early.plots import plot_learning_curve

    plot_learning_curve(run.path)
    return summary
