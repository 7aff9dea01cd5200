"""``early eval``: score a saved policy again on the task's test starts."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

from early.cli.shared import console, fail
from early.cli_input import choice, whole
from early.config import PROTOCOLS as PROTOCOL_NAMES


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
        fail("give the run directory once: RUN_DIR or --run-dir")
    run_dir = run_dir or run_dir_option
    if run_dir is None:
        fail("RUN_DIR is missing: early eval RUN_DIR")
    import torch

    from early.envs import parse_task
    from early.evaluate import Evaluator, ProtocolError, samples_actions
    from early.methods import load_agent_policy
    from early.run_dir import RunDirectory

    run = RunDirectory(run_dir) if run_dir.is_dir() else None
    name = "policy_best.pt" if best else "policy.pt"
    if run is None:
        fail(f"{run_dir} is not a run directory")
    path = run.best_checkpoint_path if best else run.checkpoint_path
    if not path.is_file():
        fail(f"{run_dir} holds no {name} checkpoint")
    checkpoint = torch.load(path, weights_only=False)
    task = parse_task(checkpoint["task"], where=str(path))
    config = run.read_json("config.json")["config"] if (run.path / "config.json").is_file() else {}
    if episodes is None:
        episodes = int(config.get("eval_episodes", 1000))
    protocol = eval_protocol or config.get("eval_protocol", "task")
    try:
        evaluator = Evaluator(task, episodes=episodes, protocol=protocol)
    except ProtocolError as error:
        fail(f"--eval-protocol: {error}")
    try:
        policy = load_agent_policy(checkpoint, task, deterministic=not samples_actions(protocol))
    except ValueError as error:
        fail(f"{path}: {error}")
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
