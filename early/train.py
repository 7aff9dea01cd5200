"""The inline trainer: the whole loop of every method in one process, top to bottom.

Each environment step feeds the agent's buffer and triggers one update, which
also draws the next step's action; each finished roll-out is scored for
uncertainty and shown to the method's query rule (EARLY and its ablations), which
may ask the demonstrator for a whole episode; every ``eval_every`` steps the
deterministic policy is evaluated on the fixed test starts.
:data:`early.methods.METHODS` says, per method, which agent learns and where its
demos come from (none, up front, episode queries or I-ARLD's takeovers)::

    summary = train(TrainConfig(task="nav-1", method="early", steps=100_000, seed=0),
                    run_dir=Path("runs/nav-1-early-0"))
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np

from early.baselines.i_arld import IARLDTeacher, Takeover
from early.checkpoint import CheckpointSchedule
from early.config import TrainConfig
from early.envs import NavEnv, random_action
from early.learner import Learner, ProgressCallback
from early.methods import METHODS, make_query_rule, upfront_demo_starts, validate
from early.oracle import RRTStarOracle
from early.query import query_id
from early.run_dir import QueryRow, RunDirectory
from early.trajectory import EpisodeRecorder, Trajectory

__all__ = ["train"]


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
    validate(config)
    method = METHODS[config.method]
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
    schedule = CheckpointSchedule(
        config.checkpoint_every if learner.resumable else 0, learner.env_steps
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
        start, step = demo.initial_state, learner.env_steps
        run.add_query(QueryRow.at(query_id, start, step, demo_length=demo.length, **why))

    status = "completed"
    if learner.resumed is None:
        for i, feature in enumerate(upfront_demo_starts(config, task)):
            record_query(query_id("u", i), take_demo(query_id("u", i), feature))
        obs, _ = env.reset(seed=config.seed)
        # The policy's next action: each step's update hands over the one after it.
        policy_action = agent.act(obs)
        recorder = EpisodeRecorder(obs)
    else:
        saved = learner.resumed
        action_rng, env, rule = saved["action_rng"], saved["env"], saved["rule"]
        obs, policy_action, recorder = saved["obs"], saved["policy_action"], saved["recorder"]

    takeover: Takeover | None = None  # I-ARLD: the oracle is driving
    shown = EpisodeRecorder(obs)  # ...and the steps it has shown so far
    if learner.resumed is not None and teacher is not None:
        teacher.restore(learner.resumed["teacher"])
        takeover, shown = learner.resumed["takeover"], learner.resumed["shown"]

    def loop_state() -> dict[str, Any]:
        """The loop's own part of a checkpoint, at the end of an iteration (which may fall
        inside an I-ARLD takeover: its planned actions and the steps shown go with it)."""
        return {
            "action_rng": action_rng,
            "env": env,
            "rule": rule,
            "obs": obs,
            "policy_action": policy_action,
            "recorder": recorder,
            "teacher": None if teacher is None else teacher.state(),
            "takeover": takeover,
            "shown": shown,
        }

    try:
        while learner.env_steps < config.steps:
            if teacher is not None and takeover is None:
                takeover = teacher.consider(obs)
                shown = EpisodeRecorder(obs)
            if takeover is not None:
                action = takeover.actions[len(shown.actions)]
            elif learner.env_steps < config.random_steps:
                action = random_action(action_rng)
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
                    takeover_id = query_id("t", teacher.takeovers)
                    learner.add_demo(takeover_id, segment, source="rrt-takeover")
                    teacher.finish(takeover, segment.length)
                    u, threshold = takeover.uncertainty, takeover.threshold
                    record_query(
                        takeover_id,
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
                if rule is None:
                    learner.record_episode(float(rollout.rewards.sum()))
                else:
                    u = learner.uncertainty(rollout)
                    may_ask = config.threshold_rule != "reference" or learner.can_update()
                    may_ask &= config.may_ask_after(learner.env_steps, rule.used)
                    decision = rule.decide(rollout.initial_state, u, may_ask, rollout.success)
                    learner.record_episode(float(rollout.rewards.sum()), u, decision.threshold)
                    if decision.feature is not None:
                        assert decision.query_id is not None
                        demo = take_demo(decision.query_id, decision.feature)
                        record_query(
                            decision.query_id,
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
            if config.mean_episode(learner.episodes):
                policy_action = learner.agent.act(obs, deterministic=True)
            learner.maybe_evaluate()
            if schedule.due(learner.env_steps):
                learner.save_checkpoint(loop_state())
                schedule.taken(learner.env_steps)
    except KeyboardInterrupt:
        # Mid-step the loop's state is not whole: a resume starts from the last checkpoint.
        status = "interrupted"
    if status == "completed" and learner.resumable:
        learner.save_checkpoint(loop_state())
    return learner.finish(status)
