"""Learning benchmark: steps-to-converge of methods on a task, several seeds, in one call.

Each (method, mode, seed) is one ``early train`` process, ``--inline`` or the
embedded distributed system with ``--actors 1`` (``--modes inline,distributed``);
``--jobs`` of them run at once, sharing the machine's cores. Finished runs (a
completed ``summary.json``) are reused, so an interrupted benchmark resumes.
The last line prints each method's median steps-to-converge and its ratio to
the baseline (the last method listed; with two modes, the last mode), measured
in the same call::

    python bench/learning.py --task nav-1 --methods early,sac --seeds 0,1,2 --steps 100000
    python bench/learning.py --task nav-1 --methods early --modes distributed,inline
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

MODES = {"inline": ["--inline"], "distributed": ["--actors", "1"]}


def run_name(task: str, method: str, mode: str, seed: int) -> str:
    middle = method if mode == "inline" else f"{method}-{mode}"
    return f"{Path(task).stem}-{middle}-{seed}"


def run_one(
    task: str,
    method: str,
    mode: str,
    seed: int,
    steps: int,
    out: Path,
    threads: int,
    extra: list[str],
) -> dict:
    run_dir = out / run_name(task, method, mode, seed)
    summary_path = run_dir / "summary.json"
    if summary_path.is_file():
        summary = json.loads(summary_path.read_text())
        if summary.get("status") == "completed" and summary.get("env_steps") == steps:
            return summary
    env = {**os.environ, "EARLY_TORCH_THREADS": str(threads)}
    command = [
        sys.executable,
        "-m",
        "early",
        "train",
        *MODES[mode],
        "--task",
        task,
        "--method",
        method,
        "--seed",
        str(seed),
        "--steps",
        str(steps),
        "--run-dir",
        str(run_dir),
        *extra,
    ]
    run_dir.mkdir(parents=True, exist_ok=True)
    with (run_dir / "train.log").open("w") as log:
        subprocess.run(command, check=True, stdout=log, stderr=subprocess.STDOUT, env=env)
    return json.loads(summary_path.read_text())


def summarize_metrics(run_dir: Path) -> dict:
    """Figures of a run from its ``metrics.csv`` alone (for runs stopped before their end)."""
    from early.evaluate import steps_to_converge
    from early.run_dir import read_csv

    rows = read_csv(run_dir / "metrics.csv")
    steps = [int(r["env_step"]) for r in rows]
    rates = [float(r["success_rate"]) for r in rows]
    summary_path = run_dir / "summary.json"
    expert = 1.0  # the oracle's level on nav-1 in every run here; a summary says for sure
    if summary_path.is_file():
        expert = json.loads(summary_path.read_text())["expert_success_rate"]
    return {
        "steps_to_converge": steps_to_converge(steps, rates, expert),
        "final_success_rate": rates[-1],
        "best_success_rate": max(rates),
        "demos_used": int(rows[-1]["demos_used"]),
        "wall_seconds": float(rows[-1]["wall_seconds"]),
        "env_steps": steps[-1],
    }


def report(run_dirs: list[Path]) -> None:
    """Print the figures of existing run directories, complete or not."""
    print(
        f"{'run':<32} {'env steps':>9} {'converged at':>13} {'final':>6} {'best':>6} "
        f"{'demos':>5} {'wall s':>7}"
    )
    for run_dir in run_dirs:
        r = summarize_metrics(run_dir)
        conv = "never" if r["steps_to_converge"] is None else str(r["steps_to_converge"])
        print(
            f"{run_dir.name:<32} {r['env_steps']:>9} {conv:>13} {r['final_success_rate']:>6.3f} "
            f"{r['best_success_rate']:>6.3f} {r['demos_used']:>5} {r['wall_seconds']:>7.0f}"
        )


def median_steps(runs: list[dict], never: float) -> float:
    """Median steps-to-converge, counting a run that never converged as ``never``."""
    return statistics.median(
        never if r["steps_to_converge"] is None else r["steps_to_converge"] for r in runs
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="nav-1")
    parser.add_argument("--methods", default="early,sac")
    parser.add_argument("--modes", default="inline", help="inline, distributed or both")
    parser.add_argument("--seeds", default="0,1,2")
    parser.add_argument("--steps", type=int, default=100_000)
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--out", type=Path, default=Path("bench/out/learning"))
    parser.add_argument(
        "--report",
        type=Path,
        nargs="+",
        help="only print the figures of these existing run directories",
    )
    parser.add_argument("extra", nargs="*", help="more `early train` options, after --")
    args = parser.parse_args()
    if args.report:
        report(args.report)
        return
    methods = args.methods.split(",")
    modes = args.modes.split(",")
    unknown = [m for m in modes if m not in MODES]
    if unknown:
        parser.error(f"unknown mode(s) {', '.join(unknown)}; choose from {', '.join(MODES)}")
    seeds = [int(s) for s in args.seeds.split(",")]
    threads = max(1, (os.cpu_count() or 1) // args.jobs)
    started = time.perf_counter()
    jobs = [(m, mode, s) for m in methods for mode in modes for s in seeds]
    with ThreadPoolExecutor(max_workers=args.jobs) as pool:
        futures = {
            job: pool.submit(run_one, args.task, *job, args.steps, args.out, threads, args.extra)
            for job in jobs
        }
        results = {job: future.result() for job, future in futures.items()}
    print(
        f"{'method':<10} {'mode':<11} {'seed':>4} {'converged at':>13} {'final':>6} "
        f"{'best':>6} {'demos':>5} {'wall s':>7}"
    )
    for (method, mode, seed), r in results.items():
        conv = "never" if r["steps_to_converge"] is None else str(r["steps_to_converge"])
        print(
            f"{method:<10} {mode:<11} {seed:>4} {conv:>13} {r['final_success_rate']:>6.3f} "
            f"{r['best_success_rate']:>6.3f} {r['demos_used']:>5} {r['wall_seconds']:>7.0f}"
        )
    never = float(args.steps)  # a run that never converges counts as the whole budget
    groups = [(m, mode) for m in methods for mode in modes]
    medians = {g: median_steps([results[(*g, s)] for s in seeds], never) for g in groups}
    baseline = groups[-1]
    print(f"total wall time {time.perf_counter() - started:.0f} s")

    def label(group: tuple[str, str]) -> str:
        return group[0] if len(modes) == 1 else f"{group[0]} {group[1]}"

    print(
        "; ".join(
            f"{label(g)} median steps_to_converge {medians[g]:.0f}"
            + (
                ""
                if g == baseline
                else f" ({medians[g] / medians[baseline]:.2f}x {label(baseline)})"
            )
            for g in groups
        )
        + f" [never converged counted as {never:.0f}]"
    )


if __name__ == "__main__":
    main()
