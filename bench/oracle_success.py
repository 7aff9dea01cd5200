"""Benchmark the RRT* oracle: success rate, speed and demo length on random starts.

For each task, draws ``--episodes`` initial states with
``task.sample_initial_states(np.random.default_rng(seed), N)`` and asks the oracle for a
demo from each::

    .venv/bin/python bench/oracle_success.py --tasks nav-1,nav-2,nav-3 --episodes 1000 --seed 0

Prints one line per task and, last, a one-line summary of all of them. A demo counts as a
success if the oracle returns it and its replay reaches the goal; an :class:`OracleError`
counts as a failure. Planning time is the wall time of the whole ``demonstrate`` call
(planning, shortcuts, walk and replay).
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

from early.envs import load_task
from early.oracle import OracleConfig, OracleError, RRTStarOracle


def run_task(
    name: str, episodes: int, seed: int, progress: Progress, config: OracleConfig
) -> dict[str, float | int | str]:
    """Demonstrate ``episodes`` random starts of task ``name``; return its figures."""
    task = load_task(name)
    oracle = RRTStarOracle(task, config)
    states = task.sample_initial_states(np.random.default_rng(seed), episodes)
    bar = progress.add_task(name, total=episodes)
    times, lengths, failures = [], [], 0
    for state in states:
        begin = time.perf_counter()
        try:
            demo = oracle.demonstrate(state)
        except OracleError:
            demo = None
        times.append(time.perf_counter() - begin)
        if demo is not None and demo.success:
            lengths.append(demo.length)
        else:
            failures += 1
        progress.advance(bar)
    return {
        "task": name,
        "episodes": episodes,
        "success": (episodes - failures) / episodes,
        "failures": failures,
        "demos_per_s": episodes / sum(times),
        "mean_ms": 1000 * statistics.fmean(times),
        "median_ms": 1000 * statistics.median(times),
        "mean_len": statistics.fmean(lengths) if lengths else float("nan"),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", default="nav-1,nav-2,nav-3", help="comma-separated tasks")
    parser.add_argument("--episodes", type=int, default=1000, help="random starts per task")
    parser.add_argument("--seed", type=int, default=0, help="seed of the starts and the oracle")
    args = parser.parse_args()
    console = Console()
    config = OracleConfig(seed=args.seed)
    results = []
    with Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeRemainingColumn(),
        console=console,
    ) as progress:
        for name in args.tasks.split(","):
            figures = run_task(name.strip(), args.episodes, args.seed, progress, config)
            results.append(figures)
            progress.console.print(
                f"{figures['task']}: success {figures['success']:.2%} "
                f"({figures['failures']} failed of {figures['episodes']}), "
                f"{figures['demos_per_s']:.1f} demos/s, planning mean "
                f"{figures['mean_ms']:.1f} ms / median {figures['median_ms']:.1f} ms, "
                f"mean demo length {figures['mean_len']:.2f} steps",
                soft_wrap=True,
            )
    console.print(
        "summary: "
        + "; ".join(
            f"{r['task']} success={r['success']:.2%} demos/s={r['demos_per_s']:.1f} "
            f"mean_ms={r['mean_ms']:.1f} median_ms={r['median_ms']:.1f} "
            f"mean_len={r['mean_len']:.2f}"
            for r in results
        ),
        soft_wrap=True,  # one line, however narrow the terminal: it is the figure to grep
    )


if __name__ == "__main__":
    main()
