"""Distributed-system benchmark: throughput with 1, 2 and 4 actors against inline, and demo latency.

Every configuration trains EARLY on nav-1 for ``--steps`` env steps at the same
update-to-data ratio (1), one after another in this one call. The steady-state
rate is measured between the first and the last evaluation row of each run's
``metrics.csv`` (so process start-up is left out), and each distributed rate is
printed as a ratio to the inline rate of the same call. From the distributed
runs' ``queries.csv`` it also reports the time from an uncertain episode's end
to its demo being stored by the learner::

    python bench/distributed.py --steps 4000 --actors 1,2,4
    python bench/distributed.py --steps 3000 --windows 1,16   # also actors 16 steps ahead
    python bench/distributed.py --steps 3000 --actors 1 --train-ahead 0,1   # learner ahead
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

from learner_settings import learner_settings


def train(run_dir: Path, steps: int, extra: list[str]) -> float:
    """Run one training job; return its wall time (whole command)."""
    command = [
        sys.executable,
        "-m",
        "services",
        "train",
        "--task",
        "nav-1",
        "--steps",
        str(steps),
        "--eval-every",
        "500",
        "--eval-episodes",
        "100",
        "--run-dir",
        str(run_dir),
        *extra,
    ]
    started = time.perf_counter()
    with (run_dir.parent / f"{run_dir.name}.log").open("w") as log:
        subprocess.run(
            command,
            check=True,
            stdout=log,
            stderr=subprocess.STDOUT,
            env={**os.environ, "EARLY_TORCH_THREADS": "1"},
        )
    return time.perf_counter() - started


def steady_rate(run_dir: Path) -> tuple[float, float]:
    """(env steps per second, updates per second) between the first and last evaluation."""
    rows = list(csv.DictReader((run_dir / "metrics.csv").open()))
    first, last = rows[0], rows[-1]
    seconds = float(last["wall_seconds"]) - float(first["wall_seconds"])
    steps = int(last["env_step"]) - int(first["env_step"])
    updates = int(last["updates"]) - int(first["updates"])
    return steps / seconds, updates / seconds


def demo_latencies(run_dir: Path) -> list[float]:
    rows = list(csv.DictReader((run_dir / "queries.csv").open()))
    return [float(r["episode_to_demo_seconds"]) for r in rows if r.get("episode_to_demo_seconds")]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=4000)
    parser.add_argument("--actors", default="1,2,4")
    parser.add_argument(
        "--windows",
        default="",
        help="flow-control windows to run each actor count at (default: the learner's)",
    )
    parser.add_argument(
        "--train-ahead",
        default="",
        help="learner --train-ahead values to run each window at (default: the learner's)",
    )
    parser.add_argument("--out", type=Path, default=Path("bench/out/distributed"))
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    results: dict[str, dict] = {}
    configs = [("inline", ["--inline"])]
    for tags, settings in learner_settings(args.windows, args.train_ahead):
        for k in args.actors.split(","):
            name = " ".join([f"{k} actor(s)", *tags])
            configs.append((name, ["--actors", k, *settings]))
    for name, extra in configs:
        run_dir = args.out / name.replace(" ", "-").replace("(", "").replace(")", "")
        if run_dir.exists():
            subprocess.run(["rm", "-rf", str(run_dir)], check=True)
        wall = train(run_dir, args.steps, extra)
        env_rate, update_rate = steady_rate(run_dir)
        summary = json.loads((run_dir / "summary.json").read_text())
        results[name] = {
            "env_rate": env_rate,
            "update_rate": update_rate,
            "wall": wall,
            "latency": demo_latencies(run_dir),
            "summary": summary,
        }
    base = results["inline"]["env_rate"]
    print(
        f"{'run':<16} {'env steps/s':>11} {'updates/s':>9} {'vs inline':>9} {'wall s':>7} "
        f"{'demos':>5} {'episode->demo median s':>22}"
    )
    for name, r in results.items():
        latency = f"{statistics.median(r['latency']):.3f}" if r["latency"] else "-"
        print(
            f"{name:<16} {r['env_rate']:>11.1f} {r['update_rate']:>9.1f} "
            f"{r['env_rate'] / base:>9.2f} {r['wall']:>7.1f} {r['summary']['demos_used']:>5} "
            f"{latency:>22}"
        )
    latencies = [x for name, r in results.items() if name != "inline" for x in r["latency"]]
    print(
        "; ".join(
            f"{name}: {r['env_rate'] / base:.2f}x inline"
            for name, r in results.items()
            if name != "inline"
        )
        + (
            f"; episode end -> demo stored: median {statistics.median(latencies):.3f} s, "
            f"max {max(latencies):.3f} s over {len(latencies)} demos"
            if latencies
            else ""
        )
    )


if __name__ == "__main__":
    main()
