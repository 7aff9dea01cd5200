"""A run's settings: :class:`TrainConfig`, with a section per part it configures.

Every learner's and baseline's settings are defined here (the oracle's next to it,
in :class:`early.demonstrator.OracleConfig`), so that a ``TrainConfig`` and the CLI
that fills it need none of the learners' code, nor torch.
:meth:`TrainConfig.validate` checks each setting on its own;
:func:`early.methods.validate` checks them against the method too::

    config = TrainConfig(task="nav-1", method="early", steps=100_000, seed=0)
    again = TrainConfig.from_dict(json.loads((run_dir / "config.json").read_text()))
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

from early.demonstrator import OracleConfig
from early.query import THRESHOLD_RULES, ratio_problem

DEFAULT_CHECKPOINT_EVERY = 5000  # env steps; what it costs is in docs/performance.md
PROTOCOLS = ("task", "reference")
"""The evaluation protocols: which test starts, and whether the policy samples."""
DEVICES = ("auto", "cpu", "cuda")
LEARNERS = ("sac", "sac-value")
# `early train`'s uniform random actions before a run on the sac learner acts: its
# critics then have seen every direction, standing still included, wherever the
# first episodes went. Without them nav-1's policy held in 3 of 5 seeds, with them in
# 5 of 5 (docs/results.md).
SAC_RANDOM_STEPS = 5000


def default_random_steps(steps: int) -> int:
    """The random actions a run of ``steps`` on the sac learner starts with by default: a
    twentieth of the run, at most :data:`SAC_RANDOM_STEPS` (what a 1e5-step run had)."""
    return min(SAC_RANDOM_STEPS, steps // 20)


"""SAC-based methods' learner: ``sac`` (twin Q with target critics, :class:`early.sac.SAC`)
or ``sac-value`` (the paper's code: a state-value network, :class:`early.sac_value.ValueSAC`)."""


@dataclass
class SACConfig:
    """SAC hyper-parameters.

    Network sizes, learning rate, batch and target rate are the reference code's,
    the discount is shorter (0.95 against its 0.99); rewards are learned on their raw
    +-1000 scale with a tuned temperature,
    the networks see raw map coordinates, as the reference's do, and the critics'
    hidden layers are layer-normalised. Without layer norm the critics over-estimated
    actions they had not seen and the policy collapsed again and again on nav-1;
    with coordinates scaled to [0, 1] it converged at a median of 20 000 steps
    against 7 000 raw (docs/results.md). At 0.99 a critic valued standing still near a
    wall by its own value, each backup lowering it by 1 %, less than its error there,
    and policies that stood still held nav-2 and nav-3 below the expert level.
    """

    hidden: int = 256
    learning_rate: float = 3e-4
    gamma: float = 0.95
    tau: float = 0.01  # soft target update rate
    batch_size: int = 128
    reward_scale: float = 1.0  # rewards are multiplied by this before learning (Haarnoja 2018)
    autotune_entropy: bool = True  # learn the temperature alpha towards target_entropy
    alpha: float = 0.2  # the fixed temperature, or the starting one when autotuned
    target_entropy: float | None = None  # None: -action_dim
    initial_std: float | None = None  # the untrained policy's std; None: exp(-1.5) = 0.22
    critic_layer_norm: bool = True  # layer norm in the critics' hidden layers
    # Divide observations by the map size before the networks (inputs in [0, 1]). Off,
    # the networks see raw map coordinates (0-20), as the paper's code feeds them: the
    # first layers then start out 20 times steeper along the map.
    scale_inputs: bool = False
    # Layer norm in the policy's hidden layers too. Where the default policy fell back
    # after converging, most of its second layer's units were inactive on the whole map
    # and its mean had a fixed point below the gap; normalised layers keep units alive.
    actor_layer_norm: bool = False
    # Weight of a second policy term, -mean_action_q * min Q(s, tanh(mean)): evaluation
    # acts with the mean, and where the sampled actions' good directions part (left or
    # right round a wall) their mean can be an action the critics rate poorly. 0: off.
    mean_action_q: float = 0.0
    # The policy a run evaluates and saves is an exponential average of the actor's
    # weights, moved this far towards them after every update (0: the actor itself). A
    # policy that swings between good and poor evaluations averages into a steadier
    # one, while the roll-outs still act with the actor being trained.
    policy_average: float = 0.0
    # Keep the entropy bonus in the critics' target (soft Q, as in Haarnoja 2018). Without
    # it the critics value rewards alone and the entropy only shapes the actor's loss:
    # with a negative target entropy the bonus is a cost of about alpha * |H| per step,
    # which over an episode rivals the collision penalty and so weakens it.
    backup_entropy: bool = True
    # Q-filtered behaviour cloning on demo rows (Nair et al. 2018): the actor's loss adds
    # demo_bc * mean|Q| * |a~ - a_demo|^2 where the critics rate the demo's action above
    # the policy's. The mean|Q| factor keeps the term's weight against the Q term the
    # same on the raw +-1000 rewards as on scaled ones (as TD3+BC normalises). 0: off.
    demo_bc: float = 0.0
    # Bootstrap after n steps' rewards (early/n_step.py); 1 is textbook SAC. The replay
    # builds the n-step rows, so the update is the same either way. An n-step return of
    # off-policy steps is not corrected for the policy having changed, and the entropy
    # bonus of the steps in between is left out.
    n_step: int = 1
    # Compile the whole update with torch.compile (inductor's C++ backend): the work
    # between the matmuls fused into a few loops, the same numbers as eager (the noise
    # is drawn by eager's generator). It costs a compile of 10-80 s at the first update,
    # so it pays on long runs (docs/performance.md).
    compile: bool = False
    # Where the networks live and the update runs: cpu, cuda, or auto (cuda when there
    # is one). Roll-outs and checkpoints stay on the CPU either way.
    device: str = "cpu"


@dataclass
class ValueSACConfig:
    """The reference code's settings, which are this learner's defaults.

    ``alpha`` weighs the log-probability averaged over the action's dimensions: the
    reference subtracts the per-dimension log-probabilities from a per-sample value,
    and the mean squared error and mean over the broadcast (B, 2) result weigh each
    dimension by a half (0.5 on the summed log-probability in 2-D).
    """

    hidden: int = 256
    learning_rate: float = 3e-4
    gamma: float = 0.99
    tau: float = 0.01  # V's target trails V at this rate
    batch_size: int = 128
    alpha: float = 1.0
    last_layer_init: float = 3e-3  # the last layers start uniform in [-this, this]
    log_std_min: float = -20.0
    log_std_max: float = 2.0


@dataclass
class DDPGLfDConfig:
    """DDPGfD settings. Sizes, rates, discount and batch are SAC's, for a like-for-like test."""

    hidden: int = 256
    actor_learning_rate: float = 3e-4
    critic_learning_rate: float = 3e-4
    gamma: float = SACConfig.gamma
    tau: float = 0.01
    batch_size: int = 128
    n_step: int = 10
    n_step_weight: float = 1.0  # lambda_1: the n-step loss next to the 1-step one
    l2: float = 1e-5  # lambda_2: weight decay of actor and critic
    priority_alpha: float = 0.3  # how strongly priorities skew sampling (0: uniform)
    priority_beta: float = 1.0  # importance-weight correction (1: full)
    priority_epsilon: float = 1e-3  # every transition keeps a chance
    demo_bonus: float = 1.0  # epsilon_D, added to demo transitions' priorities
    action_gradient_weight: float = 1.0  # lambda_3: |grad_a Q|^2 in the priority
    exploration_std: float = 0.2  # Gaussian action noise of roll-outs
    # The +-1000 rewards scaled to +-10 keep TD errors, and so priorities, on the scale of
    # epsilon and the demo bonus.
    reward_scale: float = 0.01


@dataclass
class IARLDConfig:
    """I-ARLD's query settings (SPEC section 6)."""

    history: int = 5000  # states whose uncertainty the threshold is taken over
    ratio: float = 0.1  # the fraction of the history above the threshold
    takeover_steps: int = 10  # most teacher steps per query
    step_budget: int = 1500  # teacher steps for the whole run


@dataclass
class GAILConfig:
    """Discriminator settings; the generator is SAC with ``TrainConfig.sac``."""

    hidden: int = 256
    learning_rate: float = 3e-4
    discriminator_every: int = 1  # policy updates per discriminator update


@dataclass
class BCConfig:
    """Behaviour-cloning settings (hidden size is SAC's, ``TrainConfig.sac.hidden``)."""

    learning_rate: float = 3e-4
    batch_size: int = 128
    weight_decay: float = 0.0


# The baselines' own config sections, by the method that reads each: no other method
# does, so a run of another method is not told apart by them.
BASELINE_SECTIONS = {"ddpg_lfd": "ddpg-lfd", "i_arld": "i-arld", "gail": "gail", "bc": "bc"}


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
    query_failed_only: bool = False  # a variant of the rule: see EarlyQuery(failed_only=True)
    buffer_capacity: int = 1_000_000
    random_steps: int = 0  # uniform random actions before the policy takes over
    # Whether the query rule may ask after a roll-out of those random steps. Off, their
    # roll-outs enter its history but only the policy's own trigger a query: the budget
    # goes on where the policy is unsure, not where random actions led.
    ask_while_random: bool = True
    # The n-th episode query (from 0) waits until env step n * query_spacing (0: no
    # wait), so the budget is spread over the run instead of spent in its first
    # roll-outs: later demos start where the later policy is unsure.
    query_spacing: int = 0
    # Methods with an episode query rule: this many of the budget's demos come from
    # uniform starts before the first step, as a demo-then-train method's do, and the
    # rule asks for the rest; the rule then starts from a policy the demos have shaped.
    upfront_demos: int = 0
    # Every this many training episodes, one acts with the policy's mean action, as the
    # task protocol evaluates it (0: never). Sampled actions leave the critics no data
    # on where the mean action goes, so a point where the mean stands still can stay
    # over-rated (docs/results.md).
    mean_episodes_every: int = 0
    # Which test starts and policy score the run (early.evaluate.PROTOCOLS); every
    # protocol defined for the task is evaluated and logged, this one is the run's.
    eval_protocol: str = "task"
    # The SAC-based methods' learner (LEARNERS): "sac" trains `sac`,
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
        """Check each setting on its own (:func:`early.methods.validate` also checks them
        against the method); raises ``ValueError`` naming the first bad one."""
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
        for section in (self.sac, self.sac_value, self.ddpg_lfd):
            if not 0.0 < section.gamma <= 1.0:
                raise ValueError(f"gamma must be in (0, 1], got {section.gamma}")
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
        if self.sac.device not in DEVICES:
            raise ValueError(
                f"unknown device '{self.sac.device}'; choose one of {', '.join(DEVICES)}"
            )
        if not 0.0 <= self.sac.policy_average < 1.0:
            raise ValueError(
                f"policy_average must be in [0, 1) (0: off), got {self.sac.policy_average}"
            )
        for name in ("demo_bc", "mean_action_q"):
            weight = getattr(self.sac, name)
            if not (math.isfinite(weight) and weight >= 0):
                raise ValueError(f"{name} must be a finite weight >= 0, got {weight}")
        if self.mean_episodes_every < 0:
            raise ValueError(
                f"mean_episodes_every must not be negative, got {self.mean_episodes_every}"
            )
        if not 0 <= self.upfront_demos <= self.demo_budget:
            raise ValueError(
                f"upfront_demos must be between 0 and the demo budget ({self.demo_budget}), "
                f"got {self.upfront_demos}"
            )
        if self.query_spacing < 0:
            raise ValueError(f"query_spacing must not be negative, got {self.query_spacing}")
        if self.hindsight_goals < 0:
            raise ValueError(f"hindsight_goals must not be negative, got {self.hindsight_goals}")
        if self.hindsight_goals and self.sac.n_step > 1:
            raise ValueError("hindsight_goals takes 1-step transitions (n_step 1)")
        for setting in self.sac_settings_used():
            if self.learner == "sac-value":
                raise ValueError(f"{setting} is a setting of the sac learner, not of sac-value")

    @property
    def sac_learner_section(self) -> str:
        """The section whose settings the SAC-based methods' learner takes (LEARNERS):
        ``sac``, or ``sac_value`` for the paper's state-value SAC."""
        return "sac_value" if self.learner == "sac-value" else "sac"

    def may_ask_after(self, env_step: int, asked: int = 0) -> bool:
        """Whether a roll-out that ended at learner env step ``env_step`` may trigger a
        query once ``asked`` episode queries were made, inline and in the broker alike:
        any, or with ``ask_while_random`` off only those past the random steps, and
        with ``query_spacing`` only from env step ``asked * query_spacing`` on."""
        past_random = self.ask_while_random or env_step >= self.random_steps
        return past_random and env_step >= asked * self.query_spacing

    def mean_episode(self, episode: int) -> bool:
        """Whether training episode ``episode`` (from 0) acts with the policy's mean action:
        the last of every ``mean_episodes_every``, inline and on every actor alike."""
        every = self.mean_episodes_every
        return every > 0 and episode % every == every - 1

    def sac_settings_used(self) -> list[str]:
        """The settings of the SAC learner alone that this config sets off their default."""
        names = ("n_step", "compile", "backup_entropy", "demo_bc", "scale_inputs")
        names += ("actor_layer_norm", "mean_action_q", "policy_average", "device")
        defaults = SACConfig()
        return [n for n in names if getattr(self.sac, n) != getattr(defaults, n)]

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
