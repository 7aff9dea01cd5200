"""The ``early`` command line: one typer app for training, evaluation and services."""

from __future__ import annotations

import contextvars
import dataclasses
import json
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer
from rich.console import Console
from rich.progress import BarColumn, Progress, TaskProgressColumn, TextColumn, TimeRemainingColumn

# typer vendors its own click: its parameter sources are not the click package's.
from typer._click import exceptions as click_errors
from typer._click.core import Parameter, ParameterSource

from early import __version__
from early.cli_input import (
    ConfigFileError,
    UsageErrorsOnOneLine,
    choice,
    flag_of,
    name_flags,
    read_train_file,
    real,
    step_count,
    unsolvable_task_problem,
    whole,
    zenoh_endpoint,
)
from early.config import (
    DEFAULT_CHECKPOINT_EVERY,
    SAC_RANDOM_STEPS,
    SACConfig,
    default_random_steps,
)
from early.config import PROTOCOLS as PROTOCOL_NAMES
from early.interrupts import sigterm_as_interrupt
from early.run_dir import LAUNCH_FILE

if TYPE_CHECKING:
    from early.learner import Progress as LearnerProgress

app = typer.Typer(
    cls=UsageErrorsOnOneLine,
    help="EARLY: episodic active reinforcement learning from demonstrations.",
    no_args_is_help=True,
    context_settings={"help_option_names": ["-h", "--help"]},
)
console = Console(stderr=True)
SAC_DEFAULTS = SACConfig()


def _show_version(value: bool) -> None:
    if value:
        typer.echo(f"early {__version__}")
        raise typer.Exit()


@app.callback()
def _main(
    version: Annotated[
        bool,
        typer.Option(
            "--version",
            help="Print the version and exit.",
            callback=_show_version,
            is_eager=True,
        ),
    ] = False,
) -> None:
    """EARLY: episodic active reinforcement learning from demonstrations."""


def port_number(text: str) -> int:
    """A TCP port, 0 for one the system picks."""
    value = whole(0)(text)
    if value > 65535:
        raise ValueError(f"not a port: {value}")
    return value


# How `early train` runs without --inline. The library cannot import the services
# (early/ never imports services/), so the services' CLI registers the launcher here.
DistributedRunner = Callable[[Any, Path, dict[str, Any], Callable[[Any], None]], dict[str, Any]]
DISTRIBUTED_RUNNER: DistributedRunner | None = None


def default_run_dir(task: str, method: str, seed: int) -> Path:
    stamp = time.strftime("%Y%m%d-%H%M%S")
    return Path("runs") / f"{Path(task).stem}-{method}-{seed}-{stamp}"


def _duration(seconds: float) -> str:
    """``1h02m``, ``3m05s`` or ``42s``: an ETA that reads at a glance."""
    seconds = max(0, round(seconds))
    hours, rest = divmod(seconds, 3600)
    minutes, secs = divmod(rest, 60)
    if hours:
        return f"{hours}h{minutes:02d}m"
    return f"{minutes}m{secs:02d}s" if minutes else f"{secs}s"


class TrainProgress:
    """The learner's :class:`early.learner.Progress` reports, for a person or a log.

    On a terminal, rich bars: the expert level's counts the test starts planned,
    training's the environment steps. Elsewhere (a pipe, a file, a batch job) one
    plain line per evaluation, which a log keeps and ``grep`` reads.
    """

    def __init__(self, eval_every: int = 1, plain: bool | None = None) -> None:
        self.plain = not console.is_terminal if plain is None else plain
        self.eval_every = max(1, eval_every)
        self.last_line: int | None = None  # the evaluation the last plain line reported
        self.note = ""  # the last note a plain line said
        self.expert_started = False
        self.bar = Progress(
            TextColumn("[bold]{task.description}"),
            BarColumn(),
            TaskProgressColumn(),
            TextColumn("{task.completed:>7.0f}/{task.total:.0f} {task.fields[unit]}"),
            TextColumn("{task.fields[detail]}"),
            TimeRemainingColumn(),
            console=console,
            disable=self.plain,
        )
        self.expert = self.bar.add_task(
            "expert level", total=1, visible=False, unit="starts planned", detail=""
        )
        self.job = self.bar.add_task("training", total=1, visible=False, unit="steps", detail="")

    def __enter__(self) -> TrainProgress:
        self.bar.__enter__()
        return self

    def __exit__(self, *exc: object) -> None:
        self.bar.__exit__(*exc)

    def __call__(self, report: LearnerProgress) -> None:
        if report.phase == "expert":
            if self.plain and not self.expert_started:
                console.print(
                    f"expert level: planning the demonstrator's paths from "
                    f"{report.total_steps} test starts (cached afterwards)",
                    soft_wrap=True,
                )
            self.expert_started = True
            self.bar.update(
                self.expert, visible=True, total=report.total_steps, completed=report.env_step
            )
            return
        success = "-" if report.success_rate is None else f"{report.success_rate:.3f}"
        demos = f"{report.demos_used}/{report.demo_budget}"
        speed = f"{report.steps_per_second:.0f}"
        self.bar.update(
            self.job,
            visible=True,
            total=report.total_steps,
            completed=report.env_step,
            detail=f"success {success}  demos {demos}  {speed} steps/s"
            + (f"  [red]{report.note}[/red]" if report.note else ""),
        )
        if self.plain:
            self._line(report, success, demos)
            if report.note and not self.note:  # at once: a stuck run has no evaluations
                console.print(f"step {report.env_step}: {report.note}", soft_wrap=True)
            self.note = report.note

    def _line(self, report: LearnerProgress, success: str, demos: str) -> None:
        """One line per evaluation: distributed runs report more often than they evaluate."""
        evaluation = report.env_step // self.eval_every
        if report.success_rate is None or evaluation == self.last_line:
            return
        self.last_line = evaluation
        left = report.total_steps - report.env_step
        eta = _duration(left / report.steps_per_second) if report.steps_per_second > 0 else "?"
        console.print(
            f"step {report.env_step}/{report.total_steps}  success {success}  demos {demos}  "
            f"{report.steps_per_second:.0f} steps/s  ETA {eta}",
            soft_wrap=True,
            highlight=False,
        )


# What a usage error is about when `early train`'s checks run for another command (an
# experiment's --train-args of one method): the message says so before naming the flag.
_FAILING_FOR: contextvars.ContextVar[str | None] = contextvars.ContextVar(
    "failing_for", default=None
)
# The ctx.meta key that makes `early train` return once every option is checked.
CHECK_ONLY = "early.train.check_only"


def _fail(message: str) -> None:
    """A usage error: one line naming the option, exit code 2, before anything is written."""
    if (where := _FAILING_FOR.get()) is not None:
        message = f"{where}: {message}"
    console.print(f"[red]error:[/red] {message}", soft_wrap=True, markup=True, highlight=False)
    raise typer.Exit(code=2)


CORE = "Core"
SAC_PANEL = "SAC"
DISTRIBUTED = "Distributed (without --inline)"
TEACHING = "Teaching (--demonstrator human or mixed)"

# The nested settings `early train --config FILE` takes as TOML tables ([sac], [gail], ...),
# besides the options themselves.
CONFIG_SECTIONS = ("sac", "sac_value", "oracle", "ddpg_lfd", "i_arld", "gail", "bc")
# TrainConfig settings with no flag, which a config file may set at its top level.
FILE_ONLY_SETTINGS = {"buffer_capacity": 1}
CONFIG_META = "early.train_file"  # where --config leaves the file's tables for the command


def _section_classes() -> dict[str, type]:
    from early.config import TrainConfig

    fields = {f.name: f for f in dataclasses.fields(TrainConfig)}
    return {name: fields[name].default_factory().__class__ for name in CONFIG_SECTIONS}  # type: ignore[misc]


def _read_config_file(ctx: typer.Context, param: Parameter, path: Path | None) -> Path | None:
    """Eager: the file's options become the command's defaults, so flags given override them."""
    if path is None:
        return None
    flags = {p.name for p in ctx.command.params if p.name and p.name != "config"}
    try:
        options, nested = read_train_file(path, flags | set(FILE_ONLY_SETTINGS), _section_classes())
    except ConfigFileError as err:
        raise typer.BadParameter(str(err), param_hint="--config") from None
    extra = {name: options.pop(name) for name in FILE_ONLY_SETTINGS if name in options}
    for name, value in extra.items():
        try:
            extra[name] = whole(FILE_ONLY_SETTINGS[name])(value)
        except ValueError as err:
            raise typer.BadParameter(f"{path}: {name}: {err}", param_hint="--config") from None
    ctx.default_map = {**(ctx.default_map or {}), **options}
    ctx.meta[CONFIG_META] = (nested, extra)
    return path


def _given(ctx: typer.Context, name: str) -> bool:
    """Whether the user set option ``name``, on the command line or in the --config file."""
    source = ctx.get_parameter_source(name)
    return source in (ParameterSource.COMMANDLINE, ParameterSource.DEFAULT_MAP)


# `early train` options that may differ on --resume: they shape no learning.
RESUME_MAY_CHANGE = {"checkpoint_every"}
# The command-line names of TrainConfig fields that are not spelled alike.
OPTION_OF_FIELD = {"sac.compile": "compile_updates"}


def _resumed_config(ctx: typer.Context, run_dir: Path, given: Any) -> tuple[Any, dict[str, Any]]:
    """The configuration and launch options of the run in ``run_dir``, checked against the
    options given on this command line (an option given must agree with the run's)."""
    from early.config import TrainConfig

    summary, config_file = run_dir / "summary.json", run_dir / "config.json"
    if not config_file.is_file():
        _fail(f"--resume {run_dir}: no run started there (no config.json)")
    if summary.is_file() and json.loads(summary.read_text()).get("status") == "completed":
        _fail(f"--resume {run_dir}: the run is complete; nothing to resume")
    recorded = json.loads(config_file.read_text())
    stored = TrainConfig.from_dict(recorded["config"])
    launch_file = run_dir / LAUNCH_FILE
    if launch_file.is_file():
        launch = json.loads(launch_file.read_text())
    else:  # a run the library's train() started
        launch = {"inline": recorded.get("mode") == "inline", "options": {}}
    ours, theirs = given.to_dict(), stored.to_dict()
    for section, fields in theirs.items():
        pairs = fields.items() if isinstance(fields, dict) else [(None, fields)]
        for name, value in pairs:
            key = section if name is None else f"{section}.{name}"
            mine = ours[section] if name is None else ours[section][name]
            option = OPTION_OF_FIELD.get(key, key.split(".")[-1])
            source = ctx.get_parameter_source(option)
            # By name: typer carries its own copy of click's ParameterSource.
            if getattr(source, "name", None) != "COMMANDLINE" or mine == value:
                continue
            if key in RESUME_MAY_CHANGE:
                setattr(stored, key, mine)
                continue
            flag = "--" + option.replace("_", "-")
            _fail(f"{flag} {mine} differs from the run's {value} ({config_file})")
    return stored, launch


@app.command(epilog="Step counts may be written 100000, 100_000 or 1e5.")
def train(
    ctx: typer.Context,
    config_file: Annotated[
        Path | None,
        typer.Option(
            "--config",
            help="A TOML file of train options (eval_every = 500), and the settings with no "
            "flag in tables (\\[sac], \\[gail], \\[bc], ...); flags given override it.",
            is_eager=True,
            callback=_read_config_file,
            rich_help_panel=CORE,
            show_default=False,
        ),
    ] = None,
    task: Annotated[
        str,
        typer.Option(
            help="Built-in task (nav-1, nav-2, nav-3) or a task TOML file.", rich_help_panel=CORE
        ),
    ] = "nav-1",
    method: Annotated[
        str,
        typer.Option(
            help="Learning method: early, sac, sac-lfd, ddpg-lfd, i-arld, gail, bc,"
            " early-bernoulli or early-current (docs/methods.md).",
            rich_help_panel=CORE,
        ),
    ] = "early",
    steps: Annotated[
        int,
        typer.Option(
            help="Environment steps to train for.", parser=step_count(1), rich_help_panel=CORE
        ),
    ] = 100_000,
    seed: Annotated[
        int,
        typer.Option(
            help="Seed of the run (policy, env and demonstrator).",
            parser=whole(0),
            rich_help_panel=CORE,
        ),
    ] = 0,
    run_dir: Annotated[
        Path | None,
        typer.Option(
            help="Where the run is written; default runs/<task>-<method>-<seed>-<time>/.",
            rich_help_panel=CORE,
            show_default=False,
        ),
    ] = None,
    overwrite: Annotated[
        bool,
        typer.Option(
            "--overwrite",
            help="Delete the run already in --run-dir and start a new one there.",
            rich_help_panel=CORE,
        ),
    ] = False,
    resume: Annotated[
        Path | None,
        typer.Option(
            help="Go on with the run in this directory from its last checkpoint, with the "
            "options it was started with.",
            show_default=False,
            rich_help_panel=CORE,
        ),
    ] = None,
    checkpoint_every: Annotated[
        int,
        typer.Option(
            help="Env steps between resumable checkpoints (0: only at the end).",
            parser=step_count(0),
            rich_help_panel=CORE,
        ),
    ] = DEFAULT_CHECKPOINT_EVERY,
    inline: Annotated[
        bool,
        typer.Option("--inline", help="Run every piece in this one process.", rich_help_panel=CORE),
    ] = False,
    eval_every: Annotated[
        int,
        typer.Option(
            help="Evaluate every this many environment steps.",
            parser=step_count(1),
            rich_help_panel=CORE,
        ),
    ] = 1000,
    eval_episodes: Annotated[
        int,
        typer.Option(help="Test episodes per evaluation.", parser=whole(1), rich_help_panel=CORE),
    ] = 1000,
    eval_protocol: Annotated[
        str,
        typer.Option(
            help="What scores the run: task (the task's own starts, the policy's mean "
            "action) or reference (the paper's code's test starts, sampled actions; "
            "nav-1/2/3). Both are logged where the task has both.",
            parser=choice(PROTOCOL_NAMES),
            rich_help_panel=CORE,
        ),
    ] = "task",
    demo_budget: Annotated[
        int,
        typer.Option(help="Most demos the run may ask for.", parser=whole(0), rich_help_panel=CORE),
    ] = 60,
    r_query: Annotated[
        float | None,
        typer.Option(
            help="Query ratio; default: the task's.",
            parser=real(least=0.0),
            rich_help_panel=CORE,
            show_default=False,
        ),
    ] = None,
    history: Annotated[
        int,
        typer.Option(
            help="Roll-outs the query rule's shifting history holds.",
            parser=whole(1),
            rich_help_panel=CORE,
        ),
    ] = 20,
    distinct_queries: Annotated[
        bool,
        typer.Option(
            help="Variant: a queried start leaves the history (never asked twice).",
            rich_help_panel=CORE,
        ),
    ] = False,
    threshold_rule: Annotated[
        str,
        typer.Option(
            help="The query threshold: history (among the history and this roll-out) or "
            "reference (the paper's code: among the roll-outs before it).",
            parser=choice(("history", "reference")),
            rich_help_panel=CORE,
        ),
    ] = "history",
    ask_while_random: Annotated[
        bool,
        typer.Option(
            help="The query rule may ask after roll-outs of the random steps; "
            "--no-ask-while-random: only the policy's own roll-outs trigger a query.",
            rich_help_panel=CORE,
        ),
    ] = True,
    count_demo_steps: Annotated[
        bool,
        typer.Option(
            help="A queried demo's steps count as env steps, each with an update "
            "(the paper's code; inline only).",
            rich_help_panel=CORE,
        ),
    ] = False,
    random_steps: Annotated[
        int | None,
        typer.Option(
            help="Uniform random actions first; default: a twentieth of --steps, at most "
            f"{SAC_RANDOM_STEPS}, for methods on the sac learner, 0 for the others.",
            parser=step_count(0),
            rich_help_panel=CORE,
        ),
    ] = None,
    mean_episodes_every: Annotated[
        int,
        typer.Option(
            help="SAC-based methods: every this many training episodes, one acts with the "
            "policy's mean action, as the task protocol scores it (0: never).",
            parser=whole(0),
            rich_help_panel=SAC_PANEL,
        ),
    ] = 0,
    learner: Annotated[
        str,
        typer.Option(
            help="SAC-based methods' learner: sac (twin Q, tuned temperature) or sac-value "
            "(the paper's code: a state-value network, temperature 1; inline only).",
            parser=choice(("sac", "sac-value")),
            rich_help_panel=SAC_PANEL,
        ),
    ] = "sac",
    autotune_entropy: Annotated[
        bool, typer.Option(help="Learn SAC's temperature.", rich_help_panel=SAC_PANEL)
    ] = SAC_DEFAULTS.autotune_entropy,
    gamma: Annotated[
        float | None,
        typer.Option(
            help="The discount of the method's learner (SAC's, sac-value's or DDPG-LfD's); "
            "default: that learner's.",
            parser=real(positive=True),
            rich_help_panel=SAC_PANEL,
            show_default=False,
        ),
    ] = None,
    alpha: Annotated[
        float,
        typer.Option(
            help="SAC temperature (the start value if learned).",
            parser=real(positive=True),
            rich_help_panel=SAC_PANEL,
        ),
    ] = SAC_DEFAULTS.alpha,
    target_entropy: Annotated[
        float | None,
        typer.Option(
            help="Entropy the tuned temperature aims for; default -2.",
            parser=real(),
            rich_help_panel=SAC_PANEL,
            show_default=False,
        ),
    ] = None,
    reward_scale: Annotated[
        float,
        typer.Option(
            help="Multiply rewards by this for learning.",
            parser=real(positive=True),
            rich_help_panel=SAC_PANEL,
        ),
    ] = SAC_DEFAULTS.reward_scale,
    hindsight_goals: Annotated[
        int,
        typer.Option(
            help="SAC-based methods: each roll-out step is also stored with this many goals "
            "it reached later in its episode (hindsight relabelling; 0: off).",
            parser=whole(0),
            rich_help_panel=SAC_PANEL,
        ),
    ] = 0,
    critic_layer_norm: Annotated[
        bool,
        typer.Option(help="Layer norm in the critics' hidden layers.", rich_help_panel=SAC_PANEL),
    ] = SAC_DEFAULTS.critic_layer_norm,
    scale_inputs: Annotated[
        bool,
        typer.Option(
            help="Divide observations by the map size before SAC's networks; "
            "--no-scale-inputs: raw map coordinates, as the paper's code.",
            rich_help_panel=SAC_PANEL,
        ),
    ] = SAC_DEFAULTS.scale_inputs,
    actor_layer_norm: Annotated[
        bool,
        typer.Option(help="Layer norm in the policy's hidden layers.", rich_help_panel=SAC_PANEL),
    ] = SAC_DEFAULTS.actor_layer_norm,
    mean_action_q: Annotated[
        float,
        typer.Option(
            help="Weight of the policy's mean action's Q in its loss, beside its sampled "
            "actions' (0: off).",
            parser=real(least=0.0),
            rich_help_panel=SAC_PANEL,
        ),
    ] = SAC_DEFAULTS.mean_action_q,
    backup_entropy: Annotated[
        bool,
        typer.Option(
            help="Keep the entropy bonus in the critics' target (soft Q); "
            "--no-backup-entropy: the critics value rewards alone.",
            rich_help_panel=SAC_PANEL,
        ),
    ] = SAC_DEFAULTS.backup_entropy,
    demo_bc: Annotated[
        float,
        typer.Option(
            help="Weight of Q-filtered behaviour cloning on demo rows in the policy's loss "
            "(0: off; 0.4 is TD3+BC's weight).",
            parser=real(least=0.0),
            rich_help_panel=SAC_PANEL,
        ),
    ] = SAC_DEFAULTS.demo_bc,
    initial_std: Annotated[
        float | None,
        typer.Option(
            help="The untrained policy's action std.",
            parser=real(positive=True),
            rich_help_panel=SAC_PANEL,
        ),
    ] = SAC_DEFAULTS.initial_std,
    n_step: Annotated[
        int,
        typer.Option(
            help="SAC bootstraps after this many steps' rewards (1: textbook).",
            parser=whole(1),
            rich_help_panel=SAC_PANEL,
        ),
    ] = SAC_DEFAULTS.n_step,
    compile_updates: Annotated[
        bool | None,
        typer.Option(
            "--compile/--no-compile",
            help="torch.compile SAC's update: about 1.7x faster updates after a compile "
            "of 10-80 s at the first one. Default: on from 20 000 steps (SAC methods).",
            show_default=False,
            rich_help_panel=SAC_PANEL,
        ),
    ] = None,
    device: Annotated[
        str,
        typer.Option(
            help="Where SAC's networks and updates run: cpu, cuda, or auto (cuda when torch "
            "sees a GPU). The learner's only; actors roll out on the CPU.",
            parser=choice(("auto", "cpu", "cuda")),
            rich_help_panel=SAC_PANEL,
        ),
    ] = SAC_DEFAULTS.device,
    actors: Annotated[
        int | None,
        typer.Option(
            help="Actor processes (default 2).",
            parser=whole(1),
            rich_help_panel=DISTRIBUTED,
            show_default=False,
        ),
    ] = None,
    oracle_workers: Annotated[
        int | None,
        typer.Option(
            help="RRT* demonstrator processes (default 1).",
            parser=whole(1),
            rich_help_panel=DISTRIBUTED,
            show_default=False,
        ),
    ] = None,
    ray: Annotated[
        bool,
        typer.Option(
            "--ray",
            help="Actors and RRT* workers as Ray actors (local Ray).",
            rich_help_panel=DISTRIBUTED,
        ),
    ] = False,
    ray_address: Annotated[
        str | None,
        typer.Option(
            help="An existing Ray cluster, HOST:PORT (implies --ray).",
            rich_help_panel=DISTRIBUTED,
            show_default=False,
        ),
    ] = None,
    listen: Annotated[
        list[str] | None,
        typer.Option(
            metavar="ENDPOINT",
            help="Endpoints the run's hub listens on (repeat), e.g. tcp/0.0.0.0:7447 for "
            "services on other machines (default: a free loopback port).",
            parser=zenoh_endpoint,
            rich_help_panel=DISTRIBUTED,
            show_default=False,
        ),
    ] = None,
    connect: Annotated[
        list[str] | None,
        typer.Option(
            metavar="ENDPOINT",
            help="A zenoh router (or another hub) to join, e.g. tls/10.0.0.1:7448 (repeat); "
            "without --listen every service is a client of it.",
            parser=zenoh_endpoint,
            rich_help_panel=DISTRIBUTED,
            show_default=False,
        ),
    ] = None,
    zenoh_config: Annotated[
        Path | None,
        typer.Option(
            help="A zenoh JSON5 config for the hub and every service (TLS, timeouts), or a "
            "directory of one per role (learner.json5, broker.json5, actor.json5, "
            "demonstrator.json5, station.json5; observer.json5 for the hub), as "
            "deploy/zenoh-client-tls/ holds.",
            exists=True,
            rich_help_panel=DISTRIBUTED,
            show_default=False,
        ),
    ] = None,
    metrics_host: Annotated[
        str,
        typer.Option(
            help="Address of the services' /metrics pages (0.0.0.0 for a Prometheus elsewhere).",
            rich_help_panel=DISTRIBUTED,
        ),
    ] = "127.0.0.1",
    window: Annotated[
        int | None,
        typer.Option(
            help="Env steps an actor may run ahead of what the learner trained on "
            "(default: the learner's, 1: in lockstep, as inline).",
            parser=whole(1),
            rich_help_panel=DISTRIBUTED,
            show_default=False,
        ),
    ] = None,
    publish_every: Annotated[
        int | None,
        typer.Option(
            help="Learner updates between weights messages (default 1).",
            parser=whole(1),
            rich_help_panel=DISTRIBUTED,
            show_default=False,
        ),
    ] = None,
    train_ahead: Annotated[
        int | None,
        typer.Option(
            help="Updates the learner may run for steps an actor was granted and has not "
            "sent yet, so it trains while the actor steps (default: the learner's).",
            parser=whole(0),
            rich_help_panel=DISTRIBUTED,
            show_default=False,
        ),
    ] = None,
    demonstrator: Annotated[
        str,
        typer.Option(
            help="Who answers queries (distributed runs): rrt (the oracle), human (a teaching "
            "station; prints its URL) or mixed (people first, the oracle as fallback).",
            parser=choice(("rrt", "human", "mixed")),
            rich_help_panel=TEACHING,
        ),
    ] = "rrt",
    teach_port: Annotated[
        int,
        typer.Option(
            help="The teaching station's web port; 0 picks one.",
            parser=port_number,
            rich_help_panel=TEACHING,
        ),
    ] = 0,
    teach_host: Annotated[
        str,
        typer.Option(
            help="The teaching station's address (0.0.0.0 for people at other machines).",
            rich_help_panel=TEACHING,
        ),
    ] = "127.0.0.1",
    human_timeout: Annotated[
        float,
        typer.Option(
            help="Seconds a person has per request; in mixed runs also how long a query waits "
            "for a person before the oracle takes it.",
            parser=real(positive=True),
            rich_help_panel=TEACHING,
        ),
    ] = 600.0,
    teach_rate: Annotated[
        float,
        typer.Option(
            help="Env steps per second while a person drives.",
            parser=real(positive=True),
            rich_help_panel=TEACHING,
        ),
    ] = 10.0,
) -> None:
    """Train an agent and write its run directory."""
    from early.config import TrainConfig
    from early.envs import TaskError, load_task
    from early.methods import (
        DISTRIBUTED_METHODS,
        METHODS,
        compiles_by_default,
        discount_section,
        validate,
    )
    from early.torch_setup import threads_from_environment
    from early.train import train as run_training

    # Every option is checked before the run directory is named or anything is started.
    try:
        chosen_task = load_task(task)
    except TaskError as error:
        _fail(f"--task: {error}")
    if method not in METHODS:
        _fail(f"--method: unknown method '{method}'; choose one of {', '.join(METHODS)}")
    from early.evaluate import protocol_problem

    if problem := protocol_problem(eval_protocol, chosen_task, eval_episodes):
        _fail(f"--eval-protocol {eval_protocol}: {problem}")
    if steps < eval_every:
        _fail(
            f"--steps {steps} is shorter than one evaluation (--eval-every {eval_every}): "
            "the run would end unscored"
        )
    if METHODS[method].rule is None:
        for name in ("r_query", "history", "distinct_queries", "ask_while_random"):
            if _given(ctx, name):
                _fail(f"{flag_of(name)} is a setting of the episode query rule; {method} has none")
    from early.agent import SACAgent
    from early.baselines.gail import GAILAgent

    # The twin-Q SAC's own settings: DDPG-LfD and BC learn otherwise, sac-value has its own.
    sac_only = ("autotune_entropy", "alpha", "target_entropy", "reward_scale")
    sac_only += ("critic_layer_norm", "actor_layer_norm", "scale_inputs", "initial_std")
    sac_only += ("mean_action_q", "mean_episodes_every", "device")
    uses_sac = METHODS[method].agent in (SACAgent.build, GAILAgent.build)
    if random_steps is None:
        random_steps = default_random_steps(steps) if uses_sac and learner == "sac" else 0
    for name in (n for n in sac_only if _given(ctx, n)):
        if not uses_sac:
            _fail(f"{flag_of(name)} is a setting of SAC; {method} does not use it")
        if learner == "sac-value":
            _fail(f"{flag_of(name)} is a setting of the sac learner, not of sac-value")
    nested, file_settings = ctx.meta.get(CONFIG_META, ({}, {}))
    if compile_updates is None:
        compile_updates = compiles_by_default(method, steps) and learner == "sac"
    sections = _section_classes()
    sac_settings = {
        "autotune_entropy": autotune_entropy,
        "alpha": alpha,
        "reward_scale": reward_scale,
        "target_entropy": target_entropy,
        "initial_std": initial_std,
        "critic_layer_norm": critic_layer_norm,
        "scale_inputs": scale_inputs,
        "actor_layer_norm": actor_layer_norm,
        "mean_action_q": mean_action_q,
        "backup_entropy": backup_entropy,
        "demo_bc": demo_bc,
        "n_step": n_step,
        "compile": compile_updates,
        "device": device,
    }
    config = TrainConfig(
        task=task,
        method=method,
        steps=steps,
        seed=seed,
        eval_every=eval_every,
        eval_episodes=eval_episodes,
        demo_budget=demo_budget,
        r_query=r_query,
        history=history,
        distinct_queries=distinct_queries,
        ask_while_random=ask_while_random,
        random_steps=random_steps,
        mean_episodes_every=mean_episodes_every,
        eval_protocol=eval_protocol,
        learner=learner,
        count_demo_steps=count_demo_steps,
        threshold_rule=threshold_rule,
        hindsight_goals=hindsight_goals,
        **file_settings,
        checkpoint_every=checkpoint_every,
        sac=SACConfig(**(nested.get("sac", {}) | sac_settings)),
        **{name: sections[name](**settings) for name, settings in nested.items() if name != "sac"},
    )
    if gamma is not None:
        if (section := discount_section(config)) is None:
            _fail(f"--gamma: {method} learns no values, so it has no discount")
        learner_settings = dataclasses.replace(getattr(config, section), gamma=gamma)
        config = dataclasses.replace(config, **{section: learner_settings})
    launch_given = {
        "--inline": inline,
        "--actors": actors is not None,
        "--oracle-workers": oracle_workers is not None,
        "--ray": ray,
        "--ray-address": ray_address is not None,
        "--demonstrator": demonstrator != "rrt",
        "--window": window is not None,
        "--publish-every": publish_every is not None,
        "--train-ahead": train_ahead is not None,
        "--listen": bool(listen),
        "--connect": bool(connect),
        "--zenoh-config": zenoh_config is not None,
        "--metrics-host": _given(ctx, "metrics_host"),
    }
    if resume is not None:
        if run_dir is not None and run_dir.resolve() != resume.resolve():
            _fail("--resume names the run directory; leave out --run-dir")
        if overwrite:
            _fail("--resume and --overwrite exclude each other")
        for flag in (flag for flag, given in launch_given.items() if given):
            _fail(f"{flag}: --resume goes on as the run was started ({LAUNCH_FILE})")
        config, launch = _resumed_config(ctx, resume, config)
        task, method, steps = config.task, config.method, config.steps
        compile_updates = config.sac.compile
        inline = launch["inline"]
        launch_options = launch["options"]
        run_dir = resume
    try:
        validate(config)
        threads_from_environment()
    except ValueError as error:
        fields = [f.name for f in dataclasses.fields(TrainConfig) if f.name not in CONFIG_SECTIONS]
        _fail(name_flags(str(error), [*fields, *sac_settings, "gamma"]))
    from early.torch_setup import resolve_device

    try:
        resolve_device(config.sac.device)
    except ValueError as error:
        _fail(f"--device {config.sac.device}: {error}")
    distributed = not inline and DISTRIBUTED_RUNNER is not None
    service_flags = {
        "--actors": "actors",
        "--oracle-workers": "oracle_workers",
        "--ray": "ray",
        "--ray-address": "ray_address",
        "--window": "window",
        "--publish-every": "publish_every",
        "--train-ahead": "train_ahead",
        "--listen": "listen",
        "--connect": "connect",
        "--zenoh-config": "zenoh_config",
        "--metrics-host": "metrics_host",
    }
    for flag, name in service_flags.items():
        if not _given(ctx, name):
            continue
        if inline:
            _fail(f"{flag} is an option of the distributed services (no --inline)")
        if method not in DISTRIBUTED_METHODS:
            _fail(
                f"{flag} is an option of the distributed services, which run "
                f"{', '.join(DISTRIBUTED_METHODS)}; {method} trains inline (--inline)"
            )
    if not inline and DISTRIBUTED_RUNNER is None:
        console.print("note: the distributed services are not installed here; running inline")
    if distributed and method not in DISTRIBUTED_METHODS:
        console.print(
            f"note: the distributed services run {', '.join(DISTRIBUTED_METHODS)} only;"
            f" running {method} inline"
        )
        distributed = False
    inline_settings = {
        "--learner sac-value": learner == "sac-value",
        "--count-demo-steps": count_demo_steps,
    }
    for setting in (name for name, used in inline_settings.items() if used and distributed):
        _fail(f"{setting} runs inline only (add --inline)")
    if demonstrator != "rrt" and not distributed:
        _fail(
            f"--demonstrator {demonstrator} needs the distributed services (no --inline), "
            f"which run {', '.join(DISTRIBUTED_METHODS)}"
        )
    if demonstrator == "rrt":
        for name in ("teach_port", "teach_host", "human_timeout", "teach_rate"):
            if _given(ctx, name):
                _fail(f"{flag_of(name)} is an option of --demonstrator human or mixed")
    if zenoh_config is not None and zenoh_config.is_dir():
        needed = {"observer", "learner", "broker", "actor"}
        needed |= {"station"} if demonstrator != "rrt" else set()
        needed |= {"demonstrator"} if demonstrator != "human" else set()
        missing = sorted(
            f"{role}.json5" for role in needed if not (zenoh_config / f"{role}.json5").is_file()
        )
        if missing:
            _fail(f"--zenoh-config {zenoh_config}: the directory lacks {', '.join(missing)}")
    learner_args: list[str] = []
    for flag, value in (
        ("--window", window),
        ("--publish-every", publish_every),
        ("--train-ahead", train_ahead),
    ):
        if value is not None:
            learner_args += [flag, str(value)]
    if ctx.meta.get(CHECK_ONLY):
        return  # the task's solvability is the experiment's to check once per task
    if demonstrator != "human" and (problem := unsolvable_task_problem(chosen_task)):
        _fail(f"--task {task}: {problem}")
    run_dir = run_dir or default_run_dir(task, method, seed)
    from early.run_dir import RunDirectoryInUse, claim_run_directory

    if resume is None:
        try:
            claim_run_directory(run_dir, overwrite=overwrite)
        except RunDirectoryInUse as error:
            _fail(f"{error}; --resume {run_dir} goes on with it, --overwrite replaces it")
    console.print(f"run directory: [bold]{run_dir}[/bold]")
    if compile_updates:
        console.print(
            "SAC's update is compiled (torch.compile): the first update waits for a compile "
            "of 10-80 s, a few seconds once cached (--no-compile to skip)"
        )
    options: dict[str, Any] = {
        "ray": ray or ray_address is not None,
        "ray_address": ray_address,
        "demonstrator": demonstrator,
        "teach_port": teach_port,
        "teach_host": teach_host,
        "human_timeout": human_timeout,
        "teach_rate": teach_rate,
        "learner_args": learner_args,
        "listen": list(listen or []),
        "connect": list(connect or []),
        "zenoh_config": None if zenoh_config is None else str(zenoh_config.resolve()),
        "metrics_host": metrics_host,
    }
    # Counts not given take the services' own defaults (EmbeddedOptions).
    for name, count in (("actors", actors), ("oracle_workers", oracle_workers)):
        if count is not None:
            options[name] = count
    resumed = resume is not None
    if resumed:
        options = launch_options
    else:
        Path(run_dir).mkdir(parents=True, exist_ok=True)
        launch = {"inline": not distributed, "options": options if distributed else {}}
        (Path(run_dir) / LAUNCH_FILE).write_text(json.dumps(launch, indent=2) + "\n")
    # A SIGTERM (kill, a batch scheduler) stops the run as Ctrl-C does: services stopped,
    # an "interrupted" summary written.
    from early.checkpoint import CheckpointError
    from early.provenance import command_for_children

    with (
        sigterm_as_interrupt(),
        command_for_children(),
        TrainProgress(config.eval_every) as progress,
    ):
        try:
            if distributed:
                options = options | {"resume": resumed}
                summary = DISTRIBUTED_RUNNER(config, run_dir, options, progress)
            else:
                summary = run_training(config, run_dir, progress, resume=resumed)
        except CheckpointError as error:
            _fail(f"cannot resume {run_dir}: {error}")
    # The summary alone on stdout, so it pipes (`| jq`); progress and notes go to stderr.
    typer.echo(json.dumps(summary, indent=2))


@app.command("eval")
def evaluate(
    run_dir: Annotated[
        Path | None,
        typer.Argument(help="A run directory with a policy.pt checkpoint.", show_default=False),
    ] = None,
    run_dir_option: Annotated[
        Path | None, typer.Option("--run-dir", hidden=True, help="The same as RUN_DIR.")
    ] = None,
    episodes: Annotated[
        int | None,
        typer.Option(help="Test episodes; default: the run's.", parser=whole(1)),
    ] = None,
    eval_protocol: Annotated[
        str | None,
        typer.Option(
            help="task (the task's starts, mean action) or reference (the paper's code's "
            "starts, sampled actions); default: the run's.",
            parser=choice(PROTOCOL_NAMES),
        ),
    ] = None,
    best: Annotated[
        bool, typer.Option("--best", help="Score policy_best.pt (the best evaluation's policy).")
    ] = False,
    plot: Annotated[
        bool,
        typer.Option(
            "--plot", help="Also draw where it fails: eval_outcomes.png in the run directory."
        ),
    ] = False,
) -> None:
    """Re-evaluate a saved policy on the task's fixed test starts.

    Writes eval.json (the success rate, and how many episodes reached the goal,
    crashed or ran out of time) and with --plot a map of the failures.
    """
    # RUN_DIR is positional, as for `early report`; --run-dir stays for older scripts.
    if run_dir is not None and run_dir_option is not None:
        _fail("give the run directory once: RUN_DIR or --run-dir")
    run_dir = run_dir or run_dir_option
    if run_dir is None:
        _fail("RUN_DIR is missing: early eval RUN_DIR")
    import torch

    from early.envs import parse_task
    from early.evaluate import Evaluator, ProtocolError, samples_actions
    from early.methods import load_agent_policy
    from early.run_dir import RunDirectory

    run = RunDirectory(run_dir) if run_dir.is_dir() else None
    name = "policy_best.pt" if best else "policy.pt"
    if run is None:
        _fail(f"{run_dir} is not a run directory")
    path = run.best_checkpoint_path if best else run.checkpoint_path
    if not path.is_file():
        _fail(f"{run_dir} holds no {name} checkpoint")
    checkpoint = torch.load(path, weights_only=False)
    task = parse_task(checkpoint["task"], where=str(path))
    config = run.read_json("config.json")["config"] if (run.path / "config.json").is_file() else {}
    if episodes is None:
        episodes = int(config.get("eval_episodes", 1000))
    protocol = eval_protocol or config.get("eval_protocol", "task")
    try:
        evaluator = Evaluator(task, episodes=episodes, protocol=protocol)
    except ProtocolError as error:
        _fail(f"--eval-protocol: {error}")
    try:
        policy = load_agent_policy(checkpoint, task, deterministic=not samples_actions(protocol))
    except ValueError as error:
        _fail(f"{path}: {error}")
    result = evaluator.evaluate(policy, record_paths=plot)
    record = {
        "task": task.name,
        "checkpoint": name,
        "eval_protocol": protocol,
        "episodes": episodes,
        "env_step": checkpoint["env_step"],
        "success_rate": result.success_rate,
        "mean_return": result.mean_return,
        "mean_length": result.mean_length,
        "outcomes": result.outcome_counts(),
    }
    run.write_json("eval.json", record)
    typer.echo(json.dumps(record, indent=2))
    if plot:
        from early.plots import plot_eval_outcomes

        title = f"{task.name}, {config.get('method', '?')} seed {config.get('seed', '?')}"
        title += f", env step {checkpoint['env_step']}"
        path = plot_eval_outcomes(result, task, run.path / "eval_outcomes.png", title=title)
        console.print(f"failures drawn in {path}")


# --- experiments and reports (`early experiment`, `early report`) -----------------------


class ExperimentProgress:
    """The grid's progress bar, plus one bar per run in flight (its last evaluation)."""

    def __init__(self) -> None:
        self.bar = Progress(
            TextColumn("[bold]{task.description:<28}"),
            BarColumn(),
            TaskProgressColumn(),
            TextColumn("{task.fields[detail]}"),
            TimeRemainingColumn(),
            console=console,
        )
        self.grid = self.bar.add_task("grid", total=1, detail="")
        self.rows: dict[str, Any] = {}

    def __enter__(self) -> ExperimentProgress:
        self.bar.__enter__()
        return self

    def __exit__(self, *exc: object) -> None:
        self.bar.__exit__(*exc)

    def __call__(self, status: Any) -> None:
        failed = f", [red]{status.failed} failed[/red]" if status.failed else ""
        # Runs in flight count by their share of steps, so the grid's time left moves too.
        partial = sum((step or 0) / status.steps for step in status.running.values())
        self.bar.update(
            self.grid,
            total=status.total,
            completed=status.done + partial,
            detail=f"{status.done}/{status.total} runs{failed}",
        )
        for run in status.ended:  # a line per run, kept in logs where no bar is drawn
            word = "done" if run.completed else "[red]failed[/red]"
            self.bar.console.print(f"{word} {run.name}: {run.outcome}", soft_wrap=True)
        for name in [n for n in self.rows if n not in status.running]:
            self.bar.remove_task(self.rows.pop(name))
        for name, step in status.running.items():
            if name not in self.rows:
                self.rows[name] = self.bar.add_task(name, total=status.steps, detail="starting")
            detail = "starting" if step is None else f"{step}/{status.steps} steps"
            self.bar.update(self.rows[name], completed=step or 0, detail=detail)


def check_train_args(config: Any) -> None:
    """Every run's ``early train`` arguments of an experiment (an ``ExperimentConfig``)
    through train's own checks, one (task, method) at a time, before any run starts: an
    option that does not apply to a method, or a bad value, fails naming both."""
    from early.experiment import GridRun

    train_command = typer.main.get_command(app).get_command(None, "train")  # type: ignore[attr-defined]
    for task in config.tasks:
        for method in config.methods:
            where = f"--train-args for {method}" + (f" on {task}" if len(config.tasks) > 1 else "")
            args = config.train_args_of(GridRun(task, method, config.seeds[0]))
            token = _FAILING_FOR.set(where)
            try:
                with train_command.make_context("early train", [*args, "--run-dir", "-"]) as ctx:
                    ctx.meta[CHECK_ONLY] = True
                    train_command.invoke(ctx)
            except click_errors.ClickException as error:
                _fail(error.format_message())
            finally:
                _FAILING_FOR.reset(token)


def _split(text: str) -> list[str]:
    return [part.strip() for part in text.split(",") if part.strip()]


@app.command()
def experiment(
    out: Annotated[Path, typer.Option(help="The experiment's folder (runs/, report.md, ...).")],
    tasks: Annotated[str, typer.Option(help="Tasks, comma-separated.")] = "nav-1,nav-2,nav-3",
    methods: Annotated[
        str, typer.Option(help="Methods, comma-separated (any of `early train --method`).")
    ] = "early,sac-lfd,ddpg-lfd,i-arld,gail,bc",
    seeds: Annotated[str, typer.Option(help="Seeds, comma-separated.")] = "0,1,2,3,4",
    steps: Annotated[
        int, typer.Option(help="Environment steps per run.", parser=step_count(1))
    ] = 100_000,
    jobs: Annotated[
        int, typer.Option(help="Runs at once (processes, or Ray tasks).", parser=whole(1))
    ] = 1,
    ray_address: Annotated[
        str | None,
        typer.Option(help="Run each run as a Ray task on this cluster (HOST:PORT, or 'local')."),
    ] = None,
    eval_every: Annotated[
        int, typer.Option(help="Evaluate every this many env steps.", parser=step_count(1))
    ] = 1000,
    eval_episodes: Annotated[
        int, typer.Option(help="Test episodes per evaluation.", parser=whole(1))
    ] = 1000,
    demo_budget: Annotated[
        int, typer.Option(help="Most demos a run may use.", parser=whole(0))
    ] = 60,
    torch_threads: Annotated[
        int | None,
        typer.Option(help="Torch threads per run; default: the machine's split between jobs."),
    ] = None,
    train_args: Annotated[
        str, typer.Option(help="More `early train` options for every run, e.g. '--alpha 0.1'.")
    ] = "",
) -> None:
    """Train every (task, method, seed) of a grid, resuming what is done, then report it."""
    import shlex

    from early.experiment import (
        ExperimentConfig,
        ExperimentError,
        ExperimentInterrupted,
        run_experiment,
    )

    try:
        seed_list = [int(s) for s in _split(seeds)]
    except ValueError:
        _fail(f"--seeds must be integers separated by commas, got {seeds!r}")
    config = ExperimentConfig(
        tasks=_split(tasks),
        methods=_split(methods),
        seeds=seed_list,
        steps=steps,
        out=out,
        jobs=jobs,
        ray_address=ray_address,
        eval_every=eval_every,
        eval_episodes=eval_episodes,
        demo_budget=demo_budget,
        train_args=shlex.split(train_args),
        torch_threads=torch_threads,
    )
    try:
        config.validate()
    except ExperimentError as error:
        _fail(str(error))
    check_train_args(config)
    command = "early " + " ".join(shlex.quote(a) for a in sys.argv[1:])
    count = len(config.grid())
    console.print(f"experiment: [bold]{out}[/bold], {count} run{'' if count == 1 else 's'}")
    try:
        with ExperimentProgress() as progress:
            result = run_experiment(config, on_status=progress, command=command)
    except ExperimentError as error:
        _fail(str(error))
    except ExperimentInterrupted as stopped:
        console.print(f"[yellow]interrupted:[/yellow] {stopped}; run the same command to resume")
        raise typer.Exit(code=130) from None
    console.print(
        f"{len(result.completed)} trained, {len(result.skipped)} already complete, "
        f"{len(result.failed)} failed"
    )
    for run in result.failed:
        console.print(f"[red]failed:[/red] {out / 'runs' / run.name / 'train.log'}")
    if result.report is not None:
        console.print(f"report: [bold]{result.report.report}[/bold]")
    if result.failed:
        raise typer.Exit(code=1)


@app.command()
def report(
    run_dirs: Annotated[
        list[Path],
        typer.Argument(help="Run directories, or folders holding run directories (runs/)."),
    ],
    out: Annotated[Path, typer.Option(help="Where report.md, summary.csv, figures/ go.")] = Path(
        "report"
    ),
    title: Annotated[str, typer.Option(help="The report's heading.")] = "EARLY: results",
    methods: Annotated[
        str, typer.Option(help="Order of methods in tables and figures, comma-separated.")
    ] = "",
) -> None:
    """Tables and figures (the paper's Figures 3 and 5, steps-to-converge) for any runs."""
    import shlex

    from early.report import ReportConfig, write_report

    paths: list[Path] = []
    for path in run_dirs:
        if not path.is_dir():
            _fail(f"RUN_DIR {path} is not a directory")
        if (path / "config.json").is_file():
            paths.append(path)
            continue
        # A folder of runs, such as an experiment's runs/.
        found = sorted(p for p in path.iterdir() if (p / "config.json").is_file())
        if not found:
            _fail(
                f"RUN_DIR {path} is not a run directory (no config.json) and holds none; "
                "give run directories or folders of them, such as an experiment's runs/"
            )
        paths.extend(found)
    command = "early " + " ".join(shlex.quote(a) for a in sys.argv[1:])
    config = ReportConfig(out=out, title=title, methods=_split(methods), command=command)
    try:
        files = write_report(paths, config)
    except ValueError as error:
        _fail(str(error))
    for warning in files.warnings:
        console.print(f"[yellow]skipped:[/yellow] {warning}", soft_wrap=True)
    console.print(f"report: [bold]{files.report}[/bold], {len(files.figures)} figures")


# --- end of experiments and reports ------------------------------------------------------


def main() -> None:
    app()
