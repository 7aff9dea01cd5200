"""The learner: an agent (SAC by default) with the run's demo store, evaluation and run directory.

One class serves both the inline trainer and the learner service, so both learn,
evaluate, store demos and write the run directory in exactly the same way. The
learning itself is the :class:`early.agent.Agent`'s: SAC on the dual replay for
EARLY and its SAC baselines, another agent for the other baselines
(``Learner(config, run, mode, make_agent=BCAgent.build)``)::

    learner = Learner(config, run, mode="inline")
    learner.add_transitions(obs, actions, rewards, next_obs, terminated)
    learner.update()                       # one SAC step, once a batch is there
    action = learner.update_and_act(obs)   # ...and the next roll-out action (inline)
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
from pathlib import Path
from typing import Any

import numpy as np
import torch

from early.agent import Agent, AgentFactory, SACAgent
from early.checkpoint import (
    CHECKPOINT_FILE,
    CheckpointError,
    load_checkpoint,
    random_states,
    restore_random_states,
    save_atomically,
    truncate_csv,
)
from early.config import TrainConfig
from early.demo_store import DemoStore
from early.envs import load_task
from early.evaluate import (
    PROTOCOLS,
    EvalResult,
    Evaluator,
    ProtocolError,
    expert_success_rate,
    protocol_problem,
    samples_actions,
    steps_to_converge,
)
from early.events import EventLog
from early.oracle import RRTStarOracle
from early.provenance import provenance
from early.run_dir import RunDirectory
from early.sac import SAC, Losses
from early.sac_value import ValueSAC
from early.thread_tuner import ThreadTuner, candidate_threads
from early.torch_setup import configure_torch, torch_threads, tunes_threads, usable_cores
from early.trajectory import Trajectory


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
    note: str = ""  # what keeps the run from going as it should, e.g. no demonstrator alive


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


LAST_EVALUATIONS = 20  # a run's late level: its mean success over this many last evaluations


def protocol_figures(history: list[tuple[int, float]], expert: float) -> dict[str, Any]:
    """A run's figures from its ``(env step, success)`` evaluations under one protocol."""
    steps = [s for s, _ in history]
    rates = [r for _, r in history]
    late = rates[-LAST_EVALUATIONS:]
    return {
        "expert_success_rate": expert,
        "final_success_rate": rates[-1] if rates else None,
        "best_success_rate": max(rates) if rates else None,
        "last_20_mean_success": float(np.mean(late)) if late else None,
        "steps_to_converge": steps_to_converge(steps, rates, expert),
    }


class Learner:
    """The agent, the demo store, the evaluator and the run directory's writers.

    ``make_agent`` builds the agent once the seeds are set; the default is SAC on the
    dual replay (:meth:`early.agent.SACAgent.build`).
    """

    def __init__(
        self,
        config: TrainConfig,
        run: RunDirectory,
        mode: str,
        progress: ProgressCallback | None = None,
        make_agent: AgentFactory | None = None,
        resume: bool = False,
    ):
        config.validate()
        configure_torch(torch_threads("learner"))
        self.thread_tuner = (
            ThreadTuner(candidate_threads(usable_cores()))
            if tunes_threads("learner", compiled=config.sac.compile)
            else None
        )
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
                "provenance": provenance(),
            },
        )
        torch.manual_seed(config.seed)
        self.sample_generator = torch.Generator().manual_seed(config.seed)
        episodes = config.eval_episodes
        if problem := protocol_problem(config.eval_protocol, self.task, episodes):
            raise ProtocolError(problem)
        # Every protocol that can score the task is scored; the run's own decides convergence.
        protocols = [config.eval_protocol] + [
            p
            for p in PROTOCOLS
            if p != config.eval_protocol and not protocol_problem(p, self.task, episodes)
        ]
        self.evaluators = {
            p: Evaluator(self.task, episodes=config.eval_episodes, protocol=p) for p in protocols
        }
        self.evaluator = self.evaluators[config.eval_protocol]
        self.experts = {p: expert_level(config, e, progress) for p, e in self.evaluators.items()}
        self.expert = self.experts[config.eval_protocol]
        self.agent: Agent = (make_agent or SACAgent.build)(config, self.task)
        self.store = DemoStore(run.demos_path)
        # A run killed before its first checkpoint resumes from its first step.
        saved = self._load_checkpoint() if resume and self.checkpoint_path.is_file() else None
        if resume:
            # Rows past the checkpoint are written again as the run goes on from it.
            kept = -1 if saved is None else saved["env_step"]
            truncate_csv(run.path / "metrics.csv", kept)
            if mode == "inline":  # a distributed run's queries.csv is the broker's
                truncate_csv(run.path / "queries.csv", kept)
        replayed = 0 if saved is None else saved["demos_used"]  # demos learned by the checkpoint
        run.create_logs()  # queries.csv exists, header only, even if no demo is ever asked for
        self.demos_used = 0  # demos learned from (for I-ARLD: takeovers)
        self.demo_steps = 0  # their transitions
        # Demos stored after the checkpoint an inline run resumes from: it asks for them
        # again as it replays those steps, and takes them from here, not the demonstrator.
        self.unlearned: dict[str, Trajectory] = {}
        # A restarted learner gets every stored demo back before it learns again.
        for stored in self.store.load():
            if resume and mode == "inline" and self.demos_used >= replayed:
                self.unlearned[stored.query_id] = stored.trajectory
            else:
                self.learn_demo(stored.trajectory)
        self.env_steps = 0
        self.episodes = 0
        self.losses: Losses | None = None
        self.history: list[tuple[int, float]] = []
        self.histories: dict[str, list[tuple[int, float]]] = {p: [] for p in self.evaluators}
        self.best: tuple[int, float] | None = None  # (env step, success) of policy_best.pt
        self.recent_success: list[bool] = []
        self.next_eval = config.eval_every
        self.events = EventLog(run.path)
        self.started = time.perf_counter()
        self.incarnation = 0  # how many times this run's learner was resumed
        # What the learner's driver saved beside the learner (the inline loop's env, rule...).
        self.resumed: dict[str, Any] | None = None
        if saved is not None:
            self._restore(saved)

    @property
    def resumable(self) -> bool:
        """Whether this learner's agent can be checkpointed for a resume (SAC-based ones)."""
        return hasattr(self.agent, "state")

    @property
    def checkpoint_path(self) -> Path:
        """``checkpoint.pt``: the whole state a resumed run starts from."""
        return self.run.path / CHECKPOINT_FILE

    def _load_checkpoint(self) -> dict[str, Any]:
        if not self.resumable:
            raise CheckpointError(f"method {self.config.method} cannot be resumed")
        saved = load_checkpoint(self.checkpoint_path)
        ours, theirs = self.config.to_dict(), dict(saved["config"])
        ours.pop("checkpoint_every", None), theirs.pop("checkpoint_every", None)
        if ours != theirs:
            raise CheckpointError(f"{self.checkpoint_path} is of a run with other options")
        return saved

    def _restore(self, saved: dict[str, Any]) -> None:
        """Continue from a checkpoint: the agent, the counters, the history and the CSVs."""
        self.agent.restore(saved["agent"])  # type: ignore[attr-defined]
        self.env_steps = saved["env_step"]
        self.episodes = saved["episodes"]
        if self.mode == "inline":  # else every stored demo was learned again above
            self.demos_used, self.demo_steps = saved["demos_used"], saved["demo_steps"]
        self.losses = None if saved["losses"] is None else Losses(*saved["losses"])
        self.history = [tuple(h) for h in saved["history"]]
        self.histories = {p: [tuple(h) for h in hs] for p, hs in saved["histories"].items()}
        self.best = None if saved["best"] is None else tuple(saved["best"])
        self.recent_success = list(saved["recent_success"])
        self.next_eval = saved["next_eval"]
        self.started = time.perf_counter() - saved["wall_seconds"]
        self.incarnation = saved["incarnation"] + 1
        self.sample_generator.set_state(saved["sample_generator"])
        restore_random_states(saved["random"])
        self.resumed = saved["driver"]

    def state(self, driver: dict[str, Any] | None = None) -> dict[str, Any]:
        """Everything :class:`Learner` ``(..., resume=True)`` continues from, and ``driver``'s
        own state (handed back as :attr:`resumed`)."""
        return {
            "config": self.config.to_dict(),
            "agent": self.agent.state(),  # type: ignore[attr-defined]
            "env_step": self.env_steps,
            "episodes": self.episodes,
            "updates": self.agent.updates,
            "demos_used": self.demos_used,
            "demo_steps": self.demo_steps,
            "losses": None if self.losses is None else tuple(self.losses),
            "history": self.history,
            "histories": self.histories,
            "best": self.best,
            "recent_success": self.recent_success,
            "next_eval": self.next_eval,
            "wall_seconds": time.perf_counter() - self.started,
            "incarnation": self.incarnation,
            "sample_generator": self.sample_generator.get_state(),
            "random": random_states(),
            "driver": driver,
        }

    def save_checkpoint(self, driver: dict[str, Any] | None = None) -> float:
        """:meth:`state` into ``checkpoint.pt``, atomically; the seconds it took."""
        start = time.perf_counter()
        save_atomically(self.state(driver), self.checkpoint_path)
        return time.perf_counter() - start

    def stored_demo(self, query_id: str) -> Trajectory | None:
        """A demo stored under ``query_id`` and not yet learned (a resumed inline run's)."""
        return self.unlearned.get(query_id)

    @property
    def sac(self) -> SAC | ValueSAC:
        """The SAC of a SAC-based agent (EARLY, its ablations, sac, sac-lfd, gail, i-arld)."""
        return self.agent.sac  # type: ignore[attr-defined]

    @property
    def replay(self) -> Any:
        """The agent's replay (a :class:`early.replay.DualReplay` for SAC-based agents)."""
        return self.agent.replay  # type: ignore[attr-defined]

    def add_transitions(
        self,
        observations: np.ndarray,
        actions: np.ndarray,
        rewards: np.ndarray,
        next_observations: np.ndarray,
        terminated: np.ndarray,
        ended: np.ndarray | None = None,
        stream: str = "",
    ) -> None:
        """Roll-out steps into the agent's replay; they count as environment steps.

        ``ended`` marks each episode's last step (terminated or truncated) and ``stream``
        whose steps they are (an actor's id); agents that chain steps into n-step
        returns need both, the others ignore them.
        """
        self.agent.add_transitions(
            observations, actions, rewards, next_observations, terminated, ended, stream
        )
        self.env_steps += len(rewards)

    def count_teacher_steps(self, steps: int) -> None:
        """Environment steps a teacher took (an I-ARLD takeover): counted, learned as a demo."""
        self.env_steps += steps

    def end_episode(self, success: bool) -> None:
        self.episodes += 1
        self.recent_success = [*self.recent_success[-99:], success]

    def record_episode(
        self,
        episode_return: float,
        uncertainty: float | None = None,
        threshold: float | None = None,
    ) -> None:
        """A finished roll-out's return (and the query rule's view of it) for TensorBoard."""
        self.events.episode(self.env_steps, episode_return, uncertainty, threshold)

    def add_demo(
        self, query_id: str, demo: Trajectory, source: str, meta: dict[str, Any] | None = None
    ) -> bool:
        """Store a demo durably, then learn from it; ``False`` if this id was stored already."""
        if self.unlearned.pop(query_id, None) is not None:
            self.learn_demo(demo)  # stored before the checkpoint this run resumed from
            return True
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
        fresh = self.store.add(query_id, demo, env_step=self.env_steps, source=source, meta=meta)
        if fresh and meta and "human_seconds" in meta:  # a person's demo: their time counts
            self.run.human_demos.append(
                {
                    "query_id": query_id,
                    "station_id": source,
                    "seconds": float(meta["human_seconds"]),
                    "retries": int(meta.get("human_retries", 0)),
                }
            )
        return fresh

    def has_demo(self, query_id: str) -> bool:
        """Whether a demo of ``query_id`` is stored (by this start or an earlier one)."""
        return query_id in self.store

    def add_task_load(self, row: dict[str, Any]) -> None:
        """One teaching session's NASA-TLX form into ``task_load.csv``.

        ``row`` has the columns of :data:`early.run_dir.TASK_LOAD_FIELDS`.
        """
        self.run.task_load.append(row)

    def learn_demo(self, demo: Trajectory) -> None:
        """The learning half of :meth:`add_demo`: the demo joins the agent's demo buffer."""
        self.agent.add_demo(demo)
        self.demos_used += 1
        self.demo_steps += demo.length

    def update(self) -> Losses | None:
        """One gradient step of the agent (for SAC: on a half-agent, half-demo batch)."""
        started = time.perf_counter()
        return self._took(self.agent.update(self.sample_generator), started)

    def update_and_act(self, obs: np.ndarray) -> np.ndarray:
        """:meth:`update`, then the agent's roll-out action at ``obs`` from the updated
        policy: the inline loop's step, one call for SAC (:meth:`Agent.update_and_act`)."""
        started = time.perf_counter()
        losses, action = self.agent.update_and_act(self.sample_generator, obs)
        self._took(losses, started)
        return action

    def _took(self, losses: Losses | None, started: float) -> Losses | None:
        if losses is not None:
            self.losses = losses
            if self.thread_tuner is not None:
                self.thread_tuner.record(time.perf_counter() - started)
        return losses

    def threads_state(self) -> dict[str, Any]:
        """How torch's threads were set: fixed, or what the tuner chose (summary.json)."""
        if self.thread_tuner is None:
            return {"tuned": False, "threads": torch.get_num_threads()}
        return self.thread_tuner.state()

    def can_update(self) -> bool:
        """Whether the agent's buffers hold enough for an update."""
        return self.agent.next_batch(self.sample_generator) is not None  # type: ignore[attr-defined]

    def uncertainty(self, rollout: Trajectory) -> float:
        """The roll-out's trajectory TD uncertainty, ``mean_t |delta_t|``, under the
        current critics (:mod:`early.uncertainty`)."""
        return float(np.mean(np.abs(self.agent.td_errors(rollout))))  # type: ignore[attr-defined]

    def maybe_evaluate(self) -> EvalResult | None:
        """Evaluate once ``env_steps`` reaches the next multiple of ``eval_every``."""
        if self.env_steps < self.next_eval:
            return None
        while self.next_eval <= self.env_steps:
            self.next_eval += self.config.eval_every
        return self.evaluate()

    def evaluate(self) -> EvalResult:
        """Score the policy under every protocol; the run's own is the result."""
        results = {}
        for protocol, evaluator in self.evaluators.items():
            deterministic = not (samples_actions(protocol) and self.agent.stochastic)
            results[protocol] = evaluator.evaluate(
                lambda o, d=deterministic: self.agent.act_evaluated(o, deterministic=d)
            )
            self.histories[protocol].append((self.env_steps, results[protocol].success_rate))
        result = results[self.config.eval_protocol]
        self.history.append((self.env_steps, result.success_rate))
        if self.best is None or result.success_rate > self.best[1]:
            self.best = (self.env_steps, result.success_rate)
            self.checkpoint(self.run.best_checkpoint_path)
        elapsed = time.perf_counter() - self.started
        losses = self.losses
        row = {
            **{f"{p}_success_rate": r.success_rate for p, r in results.items()},
            "env_step": self.env_steps,
            "success_rate": result.success_rate,
            "mean_return": result.mean_return,
            "mean_length": result.mean_length,
            "demos_used": self.demos_used,
            "episodes": self.episodes,
            "train_success_rate": (
                float(np.mean(self.recent_success)) if self.recent_success else None
            ),
            "updates": self.agent.updates,
            "critic_loss": None if losses is None else losses.critic,
            "actor_loss": None if losses is None else losses.actor,
            "alpha": None if losses is None else losses.alpha,
            "wall_seconds": elapsed,
        }
        self.run.metrics.append(row)
        self.events.evaluation(
            self.env_steps,
            {f"eval/{name}": row[name] for name in ("success_rate", "mean_return", "mean_length")}
            | {f"eval/{p}_success_rate": r.success_rate for p, r in results.items()}
            | {
                "train/success_rate": row["train_success_rate"],
                "train/episodes": self.episodes,
                "train/updates": row["updates"],
                "train/steps_per_second": self.env_steps / max(elapsed, 1e-9),
                "demos/used": self.demos_used,
                "demos/steps": self.demo_steps,
                "loss/critic": row["critic_loss"],
                "loss/actor": row["actor_loss"],
                "sac/temperature": row["alpha"],
            },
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

    def checkpoint(self, path: Path | None = None) -> None:
        """The agent's policy now into ``policy.pt`` (or ``path``), written atomically."""
        target = path or self.run.checkpoint_path
        tmp = target.with_suffix(target.suffix + ".tmp")
        torch.save(
            {
                **self.agent.checkpoint(),
                "method": self.config.method,
                "task": self.task.to_dict(),
                "env_step": self.env_steps,
            },
            tmp,
        )
        tmp.replace(target)

    def finish(
        self, status: str = "completed", extra: dict[str, Any] | None = None
    ) -> dict[str, Any]:
        """Write the checkpoint, ``summary.json`` (with ``extra``, a service's own figures)
        and the learning curve; return the summary."""
        wall = time.perf_counter() - self.started
        self.checkpoint()
        summary = {
            "task": self.task.name,
            "method": self.config.method,
            "seed": self.config.seed,
            "mode": self.mode,
            "status": status,
            "env_steps": self.env_steps,
            "episodes": self.episodes,
            "updates": self.agent.updates,
            "demos_used": self.demos_used,
            "demo_steps": self.demo_steps,
            "demo_budget": self.config.demo_budget,
            "eval_protocol": self.config.eval_protocol,
            **protocol_figures(self.history, self.expert),
            "best_step": None if self.best is None else self.best[0],
            "wall_seconds": wall,
            "steps_per_second": self.env_steps / max(wall, 1e-9),
            "torch_threads": self.threads_state(),
            "protocols": {
                p: protocol_figures(h, self.experts[p]) for p, h in self.histories.items()
            },
            **(extra or {}),
        }
        self.run.write_json("summary.json", summary)
        self.events.close()
        self.run.close()
        self.store.close()
        from early.plots import plot_learning_curve

        plot_learning_curve(self.run.path)
        return summary
