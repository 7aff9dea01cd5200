"""The ``early`` command line: one typer app for training, evaluation and services."""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.console import Console
from rich.progress import BarColumn, Progress, TaskProgressColumn, TextColumn, TimeRemainingColumn

from early.learner import Progress as LearnerProgress
from early.sac import SACConfig

app = typer.Typer(
    help="EARLY: episodic active reinforcement learning from demonstrations.",
    no_args_is_help=True,
    add_completion=False,
)
console = Console(stderr=True)
SAC_DEFAULTS = SACConfig()


# How `early train` runs without --inline. The library cannot import the services
# (early/ never imports services/), so the services' CLI registers the launcher here.
DistributedRunner = Callable[[Any, Path, dict[str, Any], Callable[[Any], None]], dict[str, Any]]
DISTRIBUTED_RUNNER: DistributedRunner | None = None


def default_run_dir(task: str, method: str, seed: int) -> Path:
    stamp = time.strftime("%Y%m%d-%H%M%S")
    return Path("runs") / f"{Path(task).stem}-{method}-{seed}-{stamp}"


class TrainProgress:
    """A rich progress bar fed by the learner's :class:`early.learner.Progress` reports."""

    def __init__(self) -> None:
        self.bar = Progress(
            TextColumn("[bold]{task.description}"),
            BarColumn(),
            TaskProgressColumn(),
            TextColumn("{task.completed:>7.0f}/{task.total:.0f} steps"),
            TextColumn("success {task.fields[success]}"),
            TextColumn("demos {task.fields[demos]}"),
            TextColumn("{task.fields[speed]} steps/s"),
            TimeRemainingColumn(),
            console=console,
        )
        self.expert = self.bar.add_task(
            "expert level", total=1, visible=False, success="-", demos="-", speed="-"
        )
        self.job = self.bar.add_task(
            "training", total=1, visible=False, success="-", demos="-", speed="-"
        )

    def __enter__(self) -> TrainProgress:
        self.bar.__enter__()
        return self

    def __exit__(self, *exc: object) -> None:
        self.bar.__exit__(*exc)

    def __call__(self, report: LearnerProgress) -> None:
        if report.phase == "expert":
            self.bar.update(
                self.expert, visible=True, total=report.total_steps, completed=report.env_step
            )
            return
        success = "-" if report.success_rate is None else f"{report.success_rate:.3f}"
        self.bar.update(
            self.job,
            visible=True,
            total=report.total_steps,
            completed=report.env_step,
            success=success,
            demos=f"{report.demos_used}/{report.demo_budget}",
            speed=f"{report.steps_per_second:.0f}",
        )


def _fail(message: str) -> None:
    console.print(f"[red]error:[/red] {message}", soft_wrap=True)
    raise typer.Exit(code=2)


@app.command()
def train(
    task: Annotated[
        str, typer.Option(help="Built-in task (nav-1, nav-2, nav-3) or a task TOML file.")
    ] = "nav-1",
    method: Annotated[str, typer.Option(help="Learning method: early, sac or sac-lfd.")] = "early",
    steps: Annotated[int, typer.Option(help="Environment steps to train for.")] = 100_000,
    seed: Annotated[int, typer.Option(help="Seed of the run (policy, env and demonstrator).")] = 0,
    run_dir: Annotated[
        Path | None,
        typer.Option(help="Where the run is written; default runs/<task>-<method>-<seed>-<time>/."),
    ] = None,
    inline: Annotated[
        bool, typer.Option("--inline", help="Run every piece in this one process.")
    ] = False,
    eval_every: Annotated[
        int, typer.Option(help="Evaluate every this many environment steps.")
    ] = 1000,
    eval_episodes: Annotated[int, typer.Option(help="Test episodes per evaluation.")] = 1000,
    demo_budget: Annotated[int, typer.Option(help="Most demos the run may ask for.")] = 60,
    r_query: Annotated[float | None, typer.Option(help="Query ratio; default: the task's.")] = None,
    distinct_queries: Annotated[
        bool,
        typer.Option(help="Variant: a queried start leaves the history (never asked twice)."),
    ] = False,
    autotune_entropy: Annotated[
        bool, typer.Option(help="Learn SAC's temperature.")
    ] = SAC_DEFAULTS.autotune_entropy,
    alpha: Annotated[
        float, typer.Option(help="SAC temperature (the start value if learned).")
    ] = SAC_DEFAULTS.alpha,
    target_entropy: Annotated[
        float | None, typer.Option(help="Entropy the tuned temperature aims for; default -2.")
    ] = None,
    random_steps: Annotated[int, typer.Option(help="Uniform random actions first.")] = 0,
    critic_layer_norm: Annotated[
        bool, typer.Option(help="Layer norm in the critics' hidden layers.")
    ] = SAC_DEFAULTS.critic_layer_norm,
    initial_std: Annotated[
        float | None, typer.Option(help="The untrained policy's action std.")
    ] = SAC_DEFAULTS.initial_std,
    actors: Annotated[int, typer.Option(help="Actor processes (distributed runs).")] = 2,
    oracle_workers: Annotated[
        int, typer.Option(help="RRT* demonstrator processes (distributed runs).")
    ] = 1,
    ray: Annotated[
        bool, typer.Option("--ray", help="Actors and RRT* workers as Ray actors (local Ray).")
    ] = False,
    ray_address: Annotated[
        str | None, typer.Option(help="An existing Ray cluster, HOST:PORT (implies --ray).")
    ] = None,
    reward_scale: Annotated[
        float, typer.Option(help="Multiply rewards by this for learning.")
    ] = SAC_DEFAULTS.reward_scale,
) -> None:
    """Train an agent and write its run directory."""
    from early.envs import TaskError, load_task
    from early.train import METHODS, TrainConfig
    from early.train import train as run_training

    try:
        load_task(task)
    except TaskError as error:
        _fail(str(error))
    if method not in METHODS:
        _fail(f"unknown method '{method}'; choose one of {', '.join(METHODS)}")
    config = TrainConfig(
        task=task,
        method=method,
        steps=steps,
        seed=seed,
        eval_every=eval_every,
        eval_episodes=eval_episodes,
        demo_budget=demo_budget,
        r_query=r_query,
        distinct_queries=distinct_queries,
        random_steps=random_steps,
        sac=SACConfig(
            autotune_entropy=autotune_entropy,
            alpha=alpha,
            reward_scale=reward_scale,
            target_entropy=target_entropy,
            initial_std=initial_std,
            critic_layer_norm=critic_layer_norm,
        ),
    )
    try:
        config.validate()
    except ValueError as error:
        _fail(str(error))
    if actors < 1:
        _fail(f"--actors must be at least 1, got {actors}")
    run_dir = run_dir or default_run_dir(task, method, seed)
    console.print(f"run directory: [bold]{run_dir}[/bold]")
    distributed = not inline and DISTRIBUTED_RUNNER is not None
    with TrainProgress() as progress:
        if distributed:
            options = {
                "actors": actors,
                "oracle_workers": oracle_workers,
                "ray": ray or ray_address is not None,
                "ray_address": ray_address,
            }
            summary = DISTRIBUTED_RUNNER(config, run_dir, options, progress)
        else:
            summary = run_training(config, run_dir, progress)
    console.print_json(json.dumps(summary))


@app.command("eval")
def evaluate(
    run_dir: Annotated[Path, typer.Option(help="A run directory with a policy.pt checkpoint.")],
    episodes: Annotated[int | None, typer.Option(help="Test episodes; default: the run's.")] = None,
) -> None:
    """Re-evaluate a saved policy on the task's fixed test starts."""
    import torch

    from early.envs import NavEnv, parse_task
    from early.evaluate import Evaluator
    from early.run_dir import RunDirectory
    from early.sac import SAC, SACConfig

    run = RunDirectory(run_dir) if run_dir.is_dir() else None
    if run is None or not run.checkpoint_path.is_file():
        _fail(f"{run_dir} holds no policy.pt checkpoint")
    checkpoint = torch.load(run.checkpoint_path, weights_only=False)
    task = parse_task(checkpoint["task"], where=str(run.checkpoint_path))
    config = run.read_json("config.json")["config"] if (run.path / "config.json").is_file() else {}
    episodes = episodes or int(config.get("eval_episodes", 1000))
    sac = SAC(4, 2, NavEnv(task).observation_space.high, SACConfig(**checkpoint["sac_config"]))
    sac.load_state_dict(checkpoint["sac"])
    result = Evaluator(task, episodes=episodes).evaluate(lambda o: sac.act(o, deterministic=True))
    record = {
        "task": task.name,
        "episodes": episodes,
        "env_step": checkpoint["env_step"],
        "success_rate": result.success_rate,
        "mean_return": result.mean_return,
        "mean_length": result.mean_length,
    }
    run.write_json("eval.json", record)
    console.print_json(json.dumps(record))


def main() -> None:
    app()
