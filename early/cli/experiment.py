"""``early experiment``: a grid of runs (tasks x methods x seeds), resumable, then its report."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer

# typer vendors its own click: its exceptions are not the click package's.
from typer._click import exceptions as click_errors

from early.cli.progress import ExperimentProgress
from early.cli.shared import CHECK_ONLY, FAILING_FOR, app, comma_list, command_line, console, fail
from early.cli_input import step_count, whole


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
            token = FAILING_FOR.set(where)
            try:
                with train_command.make_context("early train", [*args, "--run-dir", "-"]) as ctx:
                    ctx.meta[CHECK_ONLY] = True
                    train_command.invoke(ctx)
            except click_errors.ClickException as error:
                fail(error.format_message())
            finally:
                FAILING_FOR.reset(token)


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
        seed_list = [int(s) for s in comma_list(seeds)]
    except ValueError:
        fail(f"--seeds must be integers separated by commas, got {seeds!r}")
    config = ExperimentConfig(
        tasks=comma_list(tasks),
        methods=comma_list(methods),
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
        fail(str(error))
    check_train_args(config)
    command = command_line()
    count = len(config.grid())
    console.print(f"experiment: [bold]{out}[/bold], {count} run{'' if count == 1 else 's'}")
    try:
        with ExperimentProgress() as progress:
            result = run_experiment(config, on_status=progress, command=command)
    except ExperimentError as error:
        fail(str(error))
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
