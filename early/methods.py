"""The methods: per method, which agent learns and where its demos come from.

:data:`METHODS` is the registry the inline trainer, the services and the CLI read
(none, up-front demos, episode queries or I-ARLD's takeovers), with what depends
on it: a method's query rule, its up-front demo starts, whether its update is
compiled, the full check of a config, and the policy of any method's checkpoint::

    validate(config)                       # settings, and settings against the method
    rule = make_query_rule(config, task)   # None for methods that never ask per episode
    policy = load_policy(torch.load(run / "policy.pt", weights_only=False), task)
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from early.agent import AgentFactory, SACAgent
from early.baselines.bc import BCAgent
from early.baselines.ddpg_lfd import DDPGLfD
from early.baselines.gail import GAILAgent
from early.config import TrainConfig
from early.envs import ACTION_DIM, OBS_DIM, NavEnv, Task
from early.query import BernoulliQuery, CurrentQuery, EarlyQuery
from early.sac import SAC, SACConfig
from early.sac_value import ValueSAC, ValueSACConfig


def _ratio(config: TrainConfig, task: Task) -> float:
    return task.r_query if config.r_query is None else config.r_query


def _rule_budget(config: TrainConfig) -> int:
    """The demos an episode query rule may ask for: the budget less the up-front ones."""
    return config.demo_budget - config.upfront_demos


def _early_rule(config: TrainConfig, task: Task) -> EarlyQuery:
    return EarlyQuery(
        history=config.history,
        ratio=_ratio(config, task),
        budget=_rule_budget(config),
        distinct=config.distinct_queries,
        threshold_rule=config.threshold_rule,
        failed_only=config.query_failed_only,
    )


def _bernoulli_rule(config: TrainConfig, task: Task) -> EarlyQuery:
    rng = np.random.default_rng([config.seed, 0xB3])
    return BernoulliQuery(
        config.history,
        _ratio(config, task),
        _rule_budget(config),
        rng,
        config.threshold_rule,
        failed_only=config.query_failed_only,
    )


def _current_rule(config: TrainConfig, task: Task) -> EarlyQuery:
    return CurrentQuery(
        config.history,
        _ratio(config, task),
        _rule_budget(config),
        threshold_rule=config.threshold_rule,
        failed_only=config.query_failed_only,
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
        # Scored on the CPU wherever it was trained: evaluation is single rows.
        settings = SACConfig(**{**checkpoint["sac_config"], "device": "cpu"})
        sac = SAC(OBS_DIM, ACTION_DIM, NavEnv(task).observation_space.high, settings)
        sac.load_state_dict(checkpoint["sac"])
        return lambda obs: sac.act_evaluated(obs, deterministic=deterministic)
    if "sac_value" in checkpoint:
        value_sac = ValueSAC(OBS_DIM, ACTION_DIM, ValueSACConfig(**checkpoint["sac_value_config"]))
        value_sac.load_state_dict(checkpoint["sac_value"])
        return lambda obs: value_sac.act(obs, deterministic=deterministic)
    restorers = {"bc": BCAgent.from_checkpoint, "ddpg_lfd": DDPGLfD.from_checkpoint}
    for key, restore in restorers.items():
        if key in checkpoint:
            agent = restore(checkpoint, task)
            return lambda obs: agent.act(obs, deterministic=True)
    raise ValueError(f"no policy in this checkpoint (method {checkpoint.get('method')})")


def discount_section(config: TrainConfig) -> str | None:
    """The config section whose ``gamma`` the method's learner discounts by: ``sac``,
    ``sac_value`` or ``ddpg_lfd``; ``None`` for behaviour cloning, which learns no values."""
    agent = METHODS[config.method].agent
    if agent == BCAgent.build:
        return None
    if agent == DDPGLfD.build:
        return "ddpg_lfd"
    return config.sac_learner_section


def upfront_demo_count(config: TrainConfig) -> int:
    """How many demos come before the first step: a demo-then-train method's whole
    budget, a query rule's ``upfront_demos``, none otherwise."""
    method = METHODS[config.method]
    if method.upfront:
        return config.demo_budget
    return config.upfront_demos if method.rule is not None else 0


def upfront_demo_starts(config: TrainConfig, task: Task) -> np.ndarray:
    """The starts of the demos before the first step (:func:`upfront_demo_count` of them):
    uniform over the task's start distribution.

    What a person or script picks without the agent's guidance; the same for a
    given seed whether the run is inline or distributed.
    """
    rng = np.random.default_rng([config.seed, 0xD3])
    return task.sample_initial_states(rng, upfront_demo_count(config))


def validate(config: TrainConfig) -> None:
    """Check ``config``'s settings on their own (:meth:`TrainConfig.validate`) and against
    its method; raises ``ValueError`` naming the first bad one."""
    if config.method not in METHODS:
        raise ValueError(f"unknown method '{config.method}'; choose one of {', '.join(METHODS)}")
    config.validate()
    method = METHODS[config.method]
    if config.learner != "sac" and method.agent != SACAgent.build:
        raise ValueError(
            f"learner is a setting of the SAC-based methods; {config.method} has its own"
        )
    if config.hindsight_goals and method.agent != SACAgent.build:
        raise ValueError(
            f"hindsight_goals relabels env rewards for the SAC-based methods; "
            f"{config.method} learns from other rewards or none"
        )
    for setting in config.sac_settings_used():
        if method.agent != SACAgent.build:
            sac_methods = [name for name, m in METHODS.items() if m.agent == SACAgent.build]
            raise ValueError(
                f"{setting} is a setting of the SAC learner ({', '.join(sac_methods)}); "
                f"{config.method} does not use it"
            )
    for name, used in (
        ("count_demo_steps", config.count_demo_steps),
        ("ask_while_random", not config.ask_while_random),
        ("query_spacing", config.query_spacing > 0),
        ("upfront_demos", config.upfront_demos > 0),
        ("threshold_rule", config.threshold_rule != "history"),
    ):
        if used and method.rule is None:
            raise ValueError(
                f"{name} is a setting of the episode query rule; {config.method} has none"
            )
