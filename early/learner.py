"""The learner: SAC on the merged agent and demo buffers, with its evaluation and run directory.

One class serves both the inline trainer and the learner service, so both learn,
evaluate, store demos and write the run directory in exactly the same way::

    learner = Learner(config, run, mode="inline")
    learner.add_transitions(obs, actions, rewards, next_obs, terminated)
    learner.update()                       # one SAC step, once a batch is there
    learner.add_demo("q0001", demo, source="rrt")
    learner.maybe_evaluate()               # every config.eval_every env steps
    summary = learner.finish()
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import platform
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from early.demo_store import DemoStore
from early.envs import NavEnv, load_task
from early.evaluate import EvalResult, Evaluator, expert_success_rate, steps_to_converge
from early.oracle import RRTStarOracle
from early.replay import DualReplay
from early.run_dir import RunDirectory
from early.sac import SAC, Losses
from early.torch_setup import configure_torch
from early.trajectory import Trajectory
from early.uncertainty import trajectory_uncertainty

if TYPE_CHECKING:
    from early.train import TrainConfig


@dataclass
class Progress:
    """What the learner reports after each evaluation (and for the progress bar)."""

    env_step: int
    total_steps: int
    success_rate: float | None
    demos_used: int
    demo_budget: int
    steps_per_second: float
    phase: str = "train"


ProgressCallback = Callable[[Progress], None]


def expert_level(
    config: TrainConfig, evaluator: Evaluator, progress: ProgressCallback | None = None
) -> float:
    """The RRT* oracle's success rate on the evaluation starts (cached per machine)."""
    task = evaluator.task
    oracle = RRTStarOracle(task, dataclasses.replace(config.oracle, seed=0))
    settings = json.dumps(dataclasses.asdict(config.oracle) | {"seed": 0}, sort_keys=True)
    key = "rrt-" + hashlib.sha256(settings.encode()).hexdigest()[:12]

    def report(done: int, total: int) -> None:
        if progress is not None:
            progress(Progress(done, total, None, 0, config.demo_budget, 0.0, phase="expert"))

    return expert_success_rate(task, oracle.demonstrate, evaluator.starts, key, report)


class Learner:
    """SAC, the dual replay, the demo store, the evaluator and the run directory's writers."""

    def __init__(
        self,
        config: TrainConfig,
        run: RunDirectory,
        mode: str,
        progress: ProgressCallback | None = None,
    ):
        config.validate()
        configure_torch()
        self.config = config
        self.task = load_task(config.task)
        self.run = run
        self.mode = mode
        self.progress = progress
        run.write_json(
            "config.json",
            {
                "config": config.to_dict(),
                "task": self.task.to_dict(),
                "mode": mode,
                "host": platform.node(),
            },
        )
        torch.manual_seed(config.seed)
        self.sample_generator = torch.Generator().manual_seed(config.seed)
        self.evaluator = Evaluator(self.task, episodes=config.eval_episodes)
        self.expert = expert_level(config, self.evaluator, progress)
        self.sac = SAC(4, 2, NavEnv(self.task).observation_space.high, config.sac)
        self.replay = DualReplay(4, 2, config.buffer_capacity)
        self.store = DemoStore(run.demos_path)
        run.create_logs()  # queries.csv exists, header only, even if no demo is ever asked for
        # A restarted learner gets every stored demo back before it learns again.
        for stored in self.store.load():
            self.replay.add_demo(stored.trajectory)
        self.env_steps = 0
        self.episodes = 0
        self.losses: Losses | None = None
        self.history: list[tuple[int, float]] = []
        self.recent_success: list[bool] = []
        self.next_eval = config.eval_every
        self.started = time.perf_counter()

    @property
    def demos_used(self) -> int:
        return self.replay.demo_episodes

    def add_transitions(
        self,
        observations: np.ndarray,
        actions: np.ndarray,
        rewards: np.ndarray,
        next_observations: np.ndarray,
        terminated: np.ndarray,
    ) -> None:
        """Roll-out steps into the agent buffer; they count as environment steps."""
        self.replay.add_agent(observations, actions, rewards, next_observations, terminated)
        self.env_steps += len(rewards)

    def end_episode(self, success: bool) -> None:
        self.episodes += 1
        self.recent_success = [*self.recent_success[-99:], success]

    def add_demo(
        self, query_id: str, demo: Trajectory, source: str, meta: dict[str, Any] | None = None
    ) -> bool:
        """Store a demo durably, then learn from it; ``False`` if this id was stored already."""
        fresh = self.store_demo(query_id, demo, source, meta)
        if fresh:
            self.learn_demo(demo)
        return fresh

    def store_demo(
        self, query_id: str, demo: Trajectory, source: str, meta: dict[str, Any] | None = None
    ) -> bool:
        """The durable half of :meth:`add_demo`; ``False`` if this id was stored already.

        It touches only the demo store, so a service may call it from the thread that
        receives demos (to ack them at once) while another thread trains.
        """
        return self.store.add(query_id, demo, env_step=self.env_steps, source=source, meta=meta)

    def learn_demo(self, demo: Trajectory) -> None:
        """The learning half of :meth:`add_demo`: the demo joins the demo buffer."""
        self.replay.add_demo(demo)

    def update(self) -> Losses | None:
        """One SAC gradient step on a half-agent, half-demo batch, once a batch is there."""
        if not self.replay.ready(self.config.sac.batch_size):
            return None
        batch = self.replay.sample(self.config.sac.batch_size, self.sample_generator)
        self.losses = self.sac.update(batch)
        return self.losses

    def uncertainty(self, rollout: Trajectory) -> float:
        """The roll-out's trajectory TD uncertainty under the current critics."""
        sac = self.config.sac
        return trajectory_uncertainty(
            rollout, self.sac.critic, self.sac.actor, sac.gamma, sac.reward_scale
        )

    def maybe_evaluate(self) -> EvalResult | None:
        """Evaluate once ``env_steps`` reaches the next multiple of ``eval_every``."""
        if self.env_steps < self.next_eval:
            return None
        while self.next_eval <= self.env_steps:
            self.next_eval += self.config.eval_every
        return self.evaluate()

    def evaluate(self) -> EvalResult:
        result = self.evaluator.evaluate(lambda o: self.sac.act(o, deterministic=True))
        self.history.append((self.env_steps, result.success_rate))
        elapsed = time.perf_counter() - self.started
        losses = self.losses
        self.run.metrics.append(
            {
                "env_step": self.env_steps,
                "success_rate": result.success_rate,
                "mean_return": result.mean_return,
                "mean_length": result.mean_length,
                "demos_used": self.demos_used,
                "episodes": self.episodes,
                "train_success_rate": (
                    float(np.mean(self.recent_success)) if self.recent_success else None
                ),
                "updates": self.sac.updates,
                "critic_loss": None if losses is None else losses.critic,
                "actor_loss": None if losses is None else losses.actor,
                "alpha": None if losses is None else losses.alpha,
                "wall_seconds": elapsed,
            }
        )
        if self.progress is not None:
            self.progress(
                Progress(
                    self.env_steps,
                    self.config.steps,
                    result.success_rate,
                    self.demos_used,
                    self.config.demo_budget,
                    self.env_steps / max(elapsed, 1e-9),
                )
            )
        return result

    @property
    def last_success_rate(self) -> float | None:
        return self.history[-1][1] if self.history else None

    def checkpoint(self) -> None:
        torch.save(
            {
                "sac": self.sac.state_dict(),
                "sac_config": dataclasses.asdict(self.config.sac),
                "task": self.task.to_dict(),
                "env_step": self.env_steps,
            },
            self.run.checkpoint_path,
        )

    def finish(self, status: str = "completed") -> dict[str, Any]:
        """Write the checkpoint, ``summary.json`` and the learning curve; return the summary."""
        wall = time.perf_counter() - self.started
        self.checkpoint()
        steps = [s for s, _ in self.history]
        rates = [r for _, r in self.history]
        summary = {
            "task": self.task.name,
            "method": self.config.method,
            "seed": self.config.seed,
            "mode": self.mode,
            "status": status,
            "env_steps": self.env_steps,
            "episodes": self.episodes,
            "updates": self.sac.updates,
            "demos_used": self.demos_used,
            "demo_budget": self.config.demo_budget,
            "expert_success_rate": self.expert,
            "final_success_rate": rates[-1] if rates else None,
            "best_success_rate": max(rates) if rates else None,
            "steps_to_converge": steps_to_converge(steps, rates, self.expert),
            "wall_seconds": wall,
            "steps_per_second": self.env_steps / max(wall, 1e-9),
        }
        self.run.write_json("summary.json", summary)
        self.run.close()
        self.store.close()
        from early.plots import plot_learning_curve

        plot_learning_curve(self.run.path)
        return summary
