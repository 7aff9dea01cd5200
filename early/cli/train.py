"""``early train``: one run of a method on a task, inline or on the distributed services."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Annotated, Any

import typer
from typer._click.core import Parameter

from early.cli.progress import TrainProgress
from early.cli.shared import (
    CHECK_ONLY,
    console,
    default_run_dir,
    distributed_runner,
    fail,
    given,
    port_number,
)
from early.cli_input import (
    ConfigFileError,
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

SAC_DEFAULTS = SACConfig()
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
        fail(f"--resume {run_dir}: no run started there (no config.json)")
    if summary.is_file() and json.loads(summary.read_text()).get("status") == "completed":
        fail(f"--resume {run_dir}: the run is complete; nothing to resume")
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
            fail(f"{flag} {mine} differs from the run's {value} ({config_file})")
    return stored, launch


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
    query_failed_only: Annotated[
        bool,
        typer.Option(
            help="Variant: ask only for starts whose roll-out missed the goal.",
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
    query_spacing: Annotated[
        int,
        typer.Option(
            help="Spread the budget: the n-th query (from 0) waits until env step "
            "n x this (0: no wait).",
            parser=step_count(0),
            rich_help_panel=CORE,
        ),
    ] = 0,
    upfront_demos: Annotated[
        int,
        typer.Option(
            help="This many of the budget's demos from uniform starts before the first "
            "step (as sac-lfd takes all of them); the query rule asks for the rest.",
            parser=whole(0),
            rich_help_panel=CORE,
        ),
    ] = 0,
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
    policy_average: Annotated[
        float,
        typer.Option(
            help="Evaluate and save an exponential average of the policy's weights, "
            "moved this far towards them each update (e.g. 0.001; 0: the policy itself).",
            parser=real(least=0.0),
            rich_help_panel=SAC_PANEL,
        ),
    ] = SAC_DEFAULTS.policy_average,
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
        fail(f"--task: {error}")
    if method not in METHODS:
        fail(f"--method: unknown method '{method}'; choose one of {', '.join(METHODS)}")
    from early.evaluate import protocol_problem

    if problem := protocol_problem(eval_protocol, chosen_task, eval_episodes):
        fail(f"--eval-protocol {eval_protocol}: {problem}")
    if steps < eval_every:
        fail(
            f"--steps {steps} is shorter than one evaluation (--eval-every {eval_every}): "
            "the run would end unscored"
        )
    if METHODS[method].rule is None:
        rule_settings = (
            *("r_query", "history", "distinct_queries", "query_failed_only"),
            *("ask_while_random", "query_spacing", "upfront_demos"),
        )
        for name in rule_settings:
            if given(ctx, name):
                fail(f"{flag_of(name)} is a setting of the episode query rule; {method} has none")
    from early.agent import SACAgent
    from early.baselines.gail import GAILAgent

    # The twin-Q SAC's own settings: DDPG-LfD and BC learn otherwise, sac-value has its own.
    sac_only = ("autotune_entropy", "alpha", "target_entropy", "reward_scale")
    sac_only += ("critic_layer_norm", "actor_layer_norm", "scale_inputs", "initial_std")
    sac_only += ("mean_action_q", "policy_average", "mean_episodes_every", "device")
    uses_sac = METHODS[method].agent in (SACAgent.build, GAILAgent.build)
    if random_steps is None:
        random_steps = default_random_steps(steps) if uses_sac and learner == "sac" else 0
    for name in (n for n in sac_only if given(ctx, n)):
        if not uses_sac:
            fail(f"{flag_of(name)} is a setting of SAC; {method} does not use it")
        if learner == "sac-value":
            fail(f"{flag_of(name)} is a setting of the sac learner, not of sac-value")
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
        "policy_average": policy_average,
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
        query_failed_only=query_failed_only,
        ask_while_random=ask_while_random,
        query_spacing=query_spacing,
        upfront_demos=upfront_demos,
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
            fail(f"--gamma: {method} learns no values, so it has no discount")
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
        "--metrics-host": given(ctx, "metrics_host"),
    }
    if resume is not None:
        if run_dir is not None and run_dir.resolve() != resume.resolve():
            fail("--resume names the run directory; leave out --run-dir")
        if overwrite:
            fail("--resume and --overwrite exclude each other")
        for flag in (flag for flag, was_given in launch_given.items() if was_given):
            fail(f"{flag}: --resume goes on as the run was started ({LAUNCH_FILE})")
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
        fail(name_flags(str(error), [*fields, *sac_settings, "gamma"]))
    from early.torch_setup import resolve_device

    try:
        resolve_device(config.sac.device)
    except ValueError as error:
        fail(f"--device {config.sac.device}: {error}")
    runner = distributed_runner()
    distributed = not inline and runner is not None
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
        if not given(ctx, name):
            continue
        if inline:
            fail(f"{flag} is an option of the distributed services (no --inline)")
        if method not in DISTRIBUTED_METHODS:
            fail(
                f"{flag} is an option of the distributed services, which run "
                f"{', '.join(DISTRIBUTED_METHODS)}; {method} trains inline (--inline)"
            )
    if not inline and runner is None:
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
        fail(f"{setting} runs inline only (add --inline)")
    if demonstrator != "rrt" and not distributed:
        fail(
            f"--demonstrator {demonstrator} needs the distributed services (no --inline), "
            f"which run {', '.join(DISTRIBUTED_METHODS)}"
        )
    if demonstrator == "rrt":
        for name in ("teach_port", "teach_host", "human_timeout", "teach_rate"):
            if given(ctx, name):
                fail(f"{flag_of(name)} is an option of --demonstrator human or mixed")
    if zenoh_config is not None and zenoh_config.is_dir():
        needed = {"observer", "learner", "broker", "actor"}
        needed |= {"station"} if demonstrator != "rrt" else set()
        needed |= {"demonstrator"} if demonstrator != "human" else set()
        missing = sorted(
            f"{role}.json5" for role in needed if not (zenoh_config / f"{role}.json5").is_file()
        )
        if missing:
            fail(f"--zenoh-config {zenoh_config}: the directory lacks {', '.join(missing)}")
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
        fail(f"--task {task}: {problem}")
    run_dir = run_dir or default_run_dir(task, method, seed)
    from early.run_dir import RunDirectoryInUse, claim_run_directory

    if resume is None:
        try:
            claim_run_directory(run_dir, overwrite=overwrite)
        except RunDirectoryInUse as error:
            fail(f"{error}; --resume {run_dir} goes on with it, --overwrite replaces it")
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
                summary = runner(config, run_dir, options, progress)
            else:
                summary = run_training(config, run_dir, progress, resume=resumed)
        except CheckpointError as error:
            fail(f"cannot resume {run_dir}: {error}")
    # The summary alone on stdout, so it pipes (`| jq`); progress and notes go to stderr.
    typer.echo(json.dumps(summary, indent=2))
