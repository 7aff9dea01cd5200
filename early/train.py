"""The inline trainer: the whole loop of every method in one process, top to bottom.

Each environment step feeds the agent's buffer and triggers one update, which
also draws the next step's action; each finished roll-out is scored for
uncertainty and shown to the method's query rule (EARLY and its ablations), which
may ask the demonstrator for a whole episode; every ``eval_every`` steps the
deterministic policy is evaluated on the fixed test starts. :data:`METHODS` says,
per method, which agent learns and where its demos come from (none, up front,
episode queries or I-ARLD's takeovers)::

    summary = train(TrainConfig(task="nav-1", method="early", steps=100_000, seed=0),
                    run_dir=Path("runs/nav-1-early-0"))
"""

from __future__ import annotations

import dataclasses
import math
import os
import shutil
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from early.agent import LEARNERS, SACAgent
from early.baselines.bc import BCAgent, BCConfig
from early.baselines.ddpg_lfd import DDPGLfD, DDPGLfDConfig
from early.baselines.gail import GAILAgent, GAILConfig
from early.baselines.i_arld import IARLDConfig, IARLDTeacher, Takeover
from early.checkpoint import DEFAULT_CHECKPOINT_EVERY, CheckpointError, CheckpointSchedule
from early.envs import NavEnv, Task
from early.evaluate import PROTOCOLS
from early.learner import AgentFactory, Learner, Progress, ProgressCallback
from early.oracle import OracleConfig, RRTStarOracle
from early.query import THRESHOLD_RULES, BernoulliQuery, CurrentQuery, EarlyQuery, ratio_problem
from early.run_dir import RunDirectory
from early.sac import SAC, SACConfig
from early.sac_value import ValueSAC, ValueSACConfig
from early.trajectory import Trajectory

__all__ = ["METHODS", "Method", "Progress", "TrainConfig", "train"]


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
    # Which test starts and policy score the run (early.evaluate.PROTOCOLS); every
    # protocol defined for the task is evaluated and logged, this one is the run's.
    eval_protocol: str = "task"
    # The SAC-based methods' learner (early.agent.LEARNERS): "sac" trains `sac`,
    # "sac-value" the paper's state-value SAC with the settings in `sac_value`.
    learner: str = "sac"
    # A queried demo's steps count as environment steps, each followed by an update
    # and, on a multiple of eval_every, an evaluation (as the paper's code does).
    count_demo_steps: bool = False
    threshold_rule: str = "history"  # the query rule's threshold (early.query.THRESHOLD_RULES)
    # SAC-based methods: each roll-out step also enters the agent buffer with this many
    # goals reached later in its episode (early/hindsight.py); 0 is off.
    hindsight_goals: int = 0
    # env steps between resumable checkpoints (checkpoint.pt; 0: only at the end)
    checkpoint_every: int = DEFAULT_CHECKPOINT_EVERY
    sac: SACConfig = field(default_factory=SACConfig)
    sac_value: ValueSACConfig = field(default_factory=ValueSACConfig)
    oracle: OracleConfig = field(default_factory=OracleConfig)
    # The baselines' own settings (each used by its method only).
    ddpg_lfd: DDPGLfDConfig = field(default_factory=DDPGLfDConfig)
    i_arld: IARLDConfig = field(default_factory=IARLDConfig)
    gail: GAILConfig = field(default_factory=GAILConfig)
    bc: BCConfig = field(default_factory=BCConfig)

    def validate(self) -> None:
        if self.method not in METHODS:
            raise ValueError(f"unknown method '{self.method}'; choose one of {', '.join(METHODS)}")
        for name in ("steps", "eval_every", "eval_episodes", "history", "buffer_capacity"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be at least 1, got {getattr(self, name)}")
        if self.r_query is not None and (problem := ratio_problem(self.r_query)):
            raise ValueError(f"r_query {problem}")
        if self.checkpoint_every < 0:
            raise ValueError(f"checkpoint_every must not be negative, got {self.checkpoint_every}")
        if self.demo_budget < 0:
            raise ValueError(f"demo_budget must not be negative, got {self.demo_budget}")
        if self.sac.n_step < 1:
            raise ValueError(f"n_step must be at least 1, got {self.sac.n_step}")
        choices = {
            "eval_protocol": PROTOCOLS,
            "learner": LEARNERS,
            "threshold_rule": THRESHOLD_RULES,
        }
        for name, allowed in choices.items():
            if getattr(self, name) not in allowed:
                raise ValueError(
                    f"unknown {name} '{getattr(self, name)}'; choose one of {', '.join(allowed)}"
                )
        method = METHODS[self.method]
        if self.learner != "sac" and method.agent != SACAgent.build:
            raise ValueError(
                f"learner is a setting of the SAC-based methods; {self.method} has its own"
            )
        if not (math.isfinite(self.sac.demo_bc) and self.sac.demo_bc >= 0):
            raise ValueError(f"demo_bc must be a finite weight >= 0, got {self.sac.demo_bc}")
        if self.hindsight_goals < 0:
            raise ValueError(f"hindsight_goals must not be negative, got {self.hindsight_goals}")
        if self.hindsight_goals and method.agent != SACAgent.build:
            raise ValueError(
                f"hindsight_goals relabels env rewards for the SAC-based methods; "
                f"{self.method} learns from other rewards or none"
            )
        if self.hindsight_goals and self.sac.n_step > 1:
            raise ValueError("hindsight_goals takes 1-step transitions (n_step 1)")
        sac_settings = {
            "n_step": self.sac.n_step > 1,
            "compile": self.sac.compile,
            "backup_entropy": not self.sac.backup_entropy,
            "demo_bc": self.sac.demo_bc != 0,
        }
        for setting in (name for name, used in sac_settings.items() if used):
            if method.agent != SACAgent.build:
                sac_methods = [name for name, m in METHODS.items() if m.agent == SACAgent.build]
                raise ValueError(
                    f"{setting} is a setting of the SAC learner ({', '.join(sac_methods)}); "
                    f"{self.method} does not use it"
                )
            if self.learner == "sac-value":
                raise ValueError(f"{setting} is a setting of the sac learner, not of sac-value")
        for name, used in (
            ("count_demo_steps", self.count_demo_steps),
            ("threshold_rule", self.threshold_rule != "history"),
        ):
            if used and method.rule is None:
                raise ValueError(
                    f"{name} is a setting of the episode query rule; {self.method} has none"
                )

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TrainConfig:
        """The inverse of :meth:`to_dict` (as read back from ``config.json``)."""
        data = dict(data)
        sections = {
            "sac": SACConfig,
            "sac_value": ValueSACConfig,
            "oracle": OracleConfig,
            "ddpg_lfd": DDPGLfDConfig,
            "i_arld": IARLDConfig,
            "gail": GAILConfig,
            "bc": BCConfig,
        }
        nested = {}
        for name, section in sections.items():
            fields = dict(data.pop(name, {}))  # older config.json files lack new sections
            if name == "oracle" and "margins" in fields:
                fields["margins"] = tuple(fields["margins"])
            nested[name] = section(**fields)
        return cls(**data, **nested)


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


def _ratio(config: TrainConfig, task: Task) -> float:
    return task.r_query if config.r_query is None else config.r_query


def _early_rule(config: TrainConfig, task: Task) -> EarlyQuery:
    return EarlyQuery(
        history=config.history,
        ratio=_ratio(config, task),
        budget=config.demo_budget,
        distinct=config.distinct_queries,
        threshold_rule=config.threshold_rule,
    )


def _bernoulli_rule(config: TrainConfig, task: Task) -> EarlyQuery:
    rng = np.random.default_rng([config.seed, 0xB3])
    return BernoulliQuery(
        config.history, _ratio(config, task), config.demo_budget, rng, config.threshold_rule
    )


def _current_rule(config: TrainConfig, task: Task) -> EarlyQuery:
    return CurrentQuery(
        config.history,
        _ratio(config, task),
        config.demo_budget,
        threshold_rule=config.threshold_rule,
    )


@dataclass(frozen=True)
class Method:
    """How a method trains: which agent learns, and where its demos come from.

    ``upfront``: the whole budget as demos from uniform starts before the first step;
    ``rule``: an episode query rule shown every roll-out (EARLY and its ablations);
    ``takeover``: I-ARLD's per-state oracle takeovers. ``distributed``: the services
    (``early train`` without ``--inline``) can run it.
    """

    summary: str
    agent: AgentFactory = SACAgent.build
    upfront: bool = False
    rule: Callable[[TrainConfig, Task], EarlyQuery] | None = None
    takeover: bool = False
    distributed: bool = False


METHODS: dict[str, Method] = {
    "early": Method(
        "EARLY: SAC, episode queries by TD uncertainty", rule=_early_rule, distributed=True
    ),
    "sac": Method("SAC without demos", distributed=True),
    "sac-lfd": Method("SAC on 60 up-front uniform demos", upfront=True, distributed=True),
    "ddpg-lfd": Method("DDPGfD on 60 up-front uniform demos", agent=DDPGLfD.build, upfront=True),
    "i-arld": Method("SAC with short oracle takeovers at uncertain states", takeover=True),
    "gail": Method(
        "GAIL from 60 uniform demos, no env reward", agent=GAILAgent.build, upfront=True
    ),
    "bc": Method("behaviour cloning on 60 uniform demos", agent=BCAgent.build, upfront=True),
    "early-bernoulli": Method("ablation: ask with probability r_query", rule=_bernoulli_rule),
    "early-current": Method("ablation: ask for the roll-out's own start", rule=_current_rule),
}
# Demo-then-train methods: the whole budget before the first step (the broker's business).
UPFRONT_METHODS = tuple(name for name, method in METHODS.items() if method.upfront)
DISTRIBUTED_METHODS = tuple(name for name, method in METHODS.items() if method.distributed)


# A compiled update is about 1.7x faster than an eager one (docs/performance.md) after a
# compile of 10-80 s at the first update: from about this many steps it saves more than
# it costs, so `early train` compiles SAC's update by default from here on.
COMPILE_FROM_STEPS = 20_000


def compiles_by_default(method: str, steps: int) -> bool:
    """Whether `early train` compiles the update when told neither way.

    Inductor builds C++: without a compiler on the machine the run stays eager
    rather than failing at its first update.
    """
    if METHODS[method].agent != SACAgent.build or steps < COMPILE_FROM_STEPS:
        return False
    return any(
        shutil.which(name) for name in (os.environ.get("CXX", ""), "g++", "c++", "clang++") if name
    )


def make_query_rule(config: TrainConfig, task: Task) -> EarlyQuery | None:
    """The method's episode query rule; ``None`` for methods that never ask per episode."""
    make = METHODS[config.method].rule
    return None if make is None else make(config, task)


def load_policy(checkpoint: dict[str, Any], task: Task) -> Callable[[np.ndarray], np.ndarray]:
    """The deterministic policy of a ``policy.pt``, whichever method wrote it.

    SAC-based methods (GAIL too) store SAC's state; BC and DDPG-LfD their own::

        policy = load_policy(torch.load(run / "policy.pt", weights_only=False), task)
        Evaluator(task).evaluate(policy)
    """
    return load_agent_policy(checkpoint, task, deterministic=True)


def load_agent_policy(
    checkpoint: dict[str, Any], task: Task, deterministic: bool
) -> Callable[[np.ndarray], np.ndarray]:
    """:func:`load_policy`, or with ``deterministic=False`` the policy's sampled actions
    (a deterministic policy stays deterministic: BC, DDPG-LfD)."""
    if "sac" in checkpoint:
        sac = SAC(4, 2, NavEnv(task).observation_space.high, SACConfig(**checkpoint["sac_config"]))
        sac.load_state_dict(checkpoint["sac"])
        return lambda obs: sac.act(obs, deterministic=deterministic)
    if "sac_value" in checkpoint:
        value_sac = ValueSAC(4, 2, ValueSACConfig(**checkpoint["sac_value_config"]))
        value_sac.load_state_dict(checkpoint["sac_value"])
        return lambda obs: value_sac.act(obs, deterministic=deterministic)
    restorers = {"bc": BCAgent.restore, "ddpg_lfd": DDPGLfD.restore}
    for key, restore in restorers.items():
        if key in checkpoint:
            agent = restore(checkpoint, task)
            return lambda obs: agent.act(obs, deterministic=True)
    raise ValueError(f"no policy in this checkpoint (method {checkpoint.get('method')})")


def upfront_demo_starts(config: TrainConfig, task: Task) -> np.ndarray:
    """The demo starts of demo-then-train methods: uniform over the task's start distribution.

    What a person or script picks without the agent's guidance; the same for a
    given seed whether the run is inline or distributed.
    """
    rng = np.random.default_rng([config.seed, 0xD3])
    return task.sample_initial_states(rng, config.demo_budget)


def train(
    config: TrainConfig,
    run_dir: Path,
    progress: ProgressCallback | None = None,
    resume: bool = False,
) -> dict[str, Any]:
    """Run one training job inline and return its summary (also written to the run dir).

    Every ``config.checkpoint_every`` env steps the whole loop is checkpointed
    (``checkpoint.pt``); ``resume=True`` goes on from there after a kill, and takes
    the demos asked for after it from ``demos.sqlite`` rather than the oracle::

        train(config, Path("runs/a"))               # killed at some step
        train(config, Path("runs/a"), resume=True)  # the same run, to its end
    """
    config.validate()
    method = METHODS[config.method]
    if resume and method.takeover:
        raise CheckpointError(f"method {config.method} cannot be resumed")
    learner = Learner(
        config,
        RunDirectory(run_dir),
        mode="inline",
        progress=progress,
        make_agent=method.agent,
        resume=resume,
    )
    task, run, agent = learner.task, learner.run, learner.agent
    action_rng = np.random.default_rng(config.seed)
    env = NavEnv(task)
    oracle = RRTStarOracle(task, dataclasses.replace(config.oracle, seed=config.seed))
    rule = make_query_rule(config, task)
    teacher = IARLDTeacher(config.i_arld, oracle, learner.sac.actor) if method.takeover else None
    # I-ARLD's takeovers span steps in ways the checkpoint does not hold.
    schedule = CheckpointSchedule(
        config.checkpoint_every if learner.resumable and teacher is None else 0,
        learner.env_steps,
    )

    def take_demo(query_id: str, feature: np.ndarray) -> Trajectory:
        """Ask the oracle (unless a resumed run stored it already); the learner stores the
        demo durably, then learns from it."""
        demo = learner.stored_demo(query_id)
        if demo is None:
            demo = oracle.demonstrate(feature)
        learner.add_demo(query_id, demo, source="rrt")
        return demo

    def record_query(query_id: str, demo: Trajectory, **why: float | None) -> None:
        """A row of queries.csv: where the demo started (and, if a rule asked, why)."""
        x, y, xg, yg = (float(v) for v in demo.initial_state)
        run.queries.append(
            {"env_step": learner.env_steps, "query_id": query_id, "x": x, "y": y}
            | {"x_goal": xg, "y_goal": yg, **why, "demo_length": demo.length}
        )

    status = "completed"
    if learner.resumed is None:
        if method.upfront:
            for i, feature in enumerate(upfront_demo_starts(config, task)):
                record_query(f"u{i:04d}", take_demo(f"u{i:04d}", feature))
        obs, _ = env.reset(seed=config.seed)
        # The policy's next action: each step's update hands over the one after it.
        policy_action = agent.act(obs)
        recorder = EpisodeRecorder(obs)
    else:
        saved = learner.resumed
        action_rng, env, rule = saved["action_rng"], saved["env"], saved["rule"]
        obs, policy_action, recorder = saved["obs"], saved["policy_action"], saved["recorder"]

    def loop_state() -> dict[str, Any]:
        """The loop's own part of a checkpoint, at the end of an iteration."""
        return {
            "action_rng": action_rng,
            "env": env,
            "rule": rule,
            "obs": obs,
            "policy_action": policy_action,
            "recorder": recorder,
        }

    takeover: Takeover | None = None  # I-ARLD: the oracle is driving
    shown = EpisodeRecorder(obs)  # ...and the steps it has shown so far
    try:
        while learner.env_steps < config.steps:
            if teacher is not None and takeover is None:
                takeover = teacher.consider(obs)
                shown = EpisodeRecorder(obs)
            if takeover is not None:
                action = takeover.actions[len(shown.actions)]
            elif learner.env_steps < config.random_steps:
                action = action_rng.uniform(-1.0, 1.0, size=2).astype(np.float32)
            else:
                action = policy_action
            next_obs, reward, terminated, truncated, _ = env.step(action)
            ended = terminated or truncated
            if takeover is None:
                learner.add_transitions(
                    obs[None],
                    action[None],
                    np.array([reward]),
                    next_obs[None],
                    np.array([float(terminated)]),
                    ended=np.array([ended]),
                )
            else:
                # The oracle's steps are environment steps, learned as one short demo.
                learner.count_teacher_steps(1)
                shown.record(action, reward, next_obs)
                over = ended or len(shown.actions) == len(takeover.actions)
                if over or learner.env_steps >= config.steps:
                    assert teacher is not None
                    segment = shown.finish(terminated, truncated)
                    query_id = f"t{teacher.takeovers:04d}"
                    learner.add_demo(query_id, segment, source="rrt-takeover")
                    teacher.finish(takeover, segment.length)
                    u, threshold = takeover.uncertainty, takeover.threshold
                    record_query(
                        query_id,
                        segment,
                        uncertainty=u,
                        threshold=threshold,
                        trigger_uncertainty=u,
                    )
                    takeover = None
            recorder.record(action, reward, next_obs)
            obs = next_obs

            if ended:
                rollout = recorder.finish(terminated, truncated)
                learner.end_episode(rollout.success)
                if rule is not None:
                    u = learner.uncertainty(rollout)
                    may_ask = config.threshold_rule != "reference" or learner.can_update()
                    decision = rule.decide(rollout.initial_state, u, may_ask)
                    if decision.feature is not None:
                        query_id = f"q{rule.used:04d}"
                        demo = take_demo(query_id, decision.feature)
                        record_query(
                            query_id,
                            demo,
                            uncertainty=decision.feature_uncertainty,
                            threshold=decision.threshold,
                            trigger_uncertainty=u,
                        )
                        if config.count_demo_steps:
                            # Each demo step is an env step with its update, as the
                            # paper's code replays a demo; the roll-out's own comes below.
                            for _ in range(min(demo.length, config.steps - learner.env_steps)):
                                learner.count_teacher_steps(1)
                                learner.update()
                                learner.maybe_evaluate()
                obs, _ = env.reset()
                recorder = EpisodeRecorder(obs)
            # One update, then the next step's action from the updated policy: for SAC
            # one compiled call, which saves most of what that action cost drawn on its
            # own after the update (docs/performance.md).
            policy_action = learner.update_and_act(obs)
            learner.maybe_evaluate()
            if schedule.due(learner.env_steps):
                learner.save_checkpoint(loop_state())
                schedule.taken(learner.env_steps)
    except KeyboardInterrupt:
        # Mid-step the loop's state is not whole: a resume starts from the last checkpoint.
        status = "interrupted"
    if status == "completed" and learner.resumable and teacher is None:
        learner.save_checkpoint(loop_state())
    return learner.finish(status)
