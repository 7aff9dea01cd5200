"""Learning benchmark: steps-to-converge and late success of settings on a task, in one call.

Each (method, variant, mode, seed) is one ``early train`` process, ``--inline`` or
the embedded distributed system with ``--actors 1`` (``--modes inline,distributed``);
a variant is a name and the ``early train`` options it adds (``--variant
her4="--hindsight-goals 4"``; without one, the defaults). ``--jobs`` of them run at
once, sharing the machine's cores, one torch thread each. Finished runs (a
completed ``summary.json``) are reused, so an interrupted benchmark resumes.

Per group it prints the median steps-to-converge (a run that never converges
counts as the whole budget), the mean over seeds of each run's mean success over
its last 20 evaluations, the lowest such mean and the lowest final success, under
the run's protocol and under the other one where the task has it; the last line
sets each group's median beside the baseline's (the last group), measured in the
same call::

    python bench/learning.py --task nav-1 --methods early --seeds 0,1,2,3,4
    python bench/learning.py --task nav-1 --methods early --seeds 0,1,2,3,4 \\
        --variant default= --variant her4="--hindsight-goals 4"
    python bench/learning.py --task nav-1 --methods early --modes distributed,inline
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import statistics
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

MODES = {"inline": ["--inline"], "distributed": ["--actors", "1"]}


def run_name(task: str, method: str, variant: str, mode: str, seed: int) -> str:
    parts = [Path(task).stem, method, variant, "" if mode == "inline" else mode, str(seed)]
    return "-".join(part for part in parts if part)


def run_one(
    task: str,
    method: str,
    variant: tuple[str, tuple[str, ...]],
    mode: str,
    seed: int,
    steps: int,
    out: Path,
    extra: list[str],
) -> dict:
    name, options = variant
    run_dir = out / run_name(task, method, name, mode, seed)
    summary_path = run_dir / "summary.json"
    if summary_path.is_file():
        summary = json.loads(summary_path.read_text())
        if summary.get("status") == "completed" and summary.get("env_steps") == steps:
            return summary
    env = {**os.environ, "EARLY_TORCH_THREADS": "1"}
    command = [
        sys.executable,
        "-m",
        "early",
        "train",
        *MODES[mode],
        *("--task", task, "--method", method, "--seed", str(seed), "--steps", str(steps)),
        *("--run-dir", str(run_dir)),
        *options,
        *extra,
        "--overwrite",  # a run without a completed summary of this length starts again
    ]
    run_dir.mkdir(parents=True, exist_ok=True)
    with (run_dir / "train.log").open("w") as log:
        subprocess.run(command, check=True, stdout=log, stderr=subprocess.STDOUT, env=env)
    return json.loads(summary_path.read_text())


def protocol_views(summary: dict) -> dict[str, dict]:
    """A summary's figures per evaluation protocol (older summaries: their one protocol)."""
    if "protocols" in summary:
        return summary["protocols"]
    return {summary.get("eval_protocol", "task"): summary}


def summarize_metrics(run_dir: Path) -> dict:
    """Figures of a run from its ``metrics.csv`` alone (for runs stopped before their end),
    per evaluation protocol the file has a column for."""
    from early.evaluate import steps_to_converge
    from early.run_dir import read_csv

    rows = read_csv(run_dir / "metrics.csv")
    steps = [int(r["env_step"]) for r in rows]
    summary_path = run_dir / "summary.json"
    summary = json.loads(summary_path.read_text()) if summary_path.is_file() else {}
    own = summary.get("eval_protocol", "task")
    columns = {own: "success_rate"}
    for protocol in ("task", "reference"):
        if protocol != own and rows and rows[0].get(f"{protocol}_success_rate"):
            columns[protocol] = f"{protocol}_success_rate"
    protocols = {}
    for protocol, column in columns.items():
        rates = [float(r[column]) for r in rows]
        # The oracle's level is 1.0 on nav-1 in every run here; a summary says for sure.
        expert = (
            summary.get("protocols", {})
            .get(protocol, {})
            .get("expert_success_rate", summary.get("expert_success_rate", 1.0))
        )
        protocols[protocol] = {
            "steps_to_converge": steps_to_converge(steps, rates, expert),
            "final_success_rate": rates[-1],
            "best_success_rate": max(rates),
            "last_20_mean_success": statistics.mean(rates[-20:]),
        }
    return {
        **protocols[own],
        "protocols": protocols,
        "demos_used": int(rows[-1]["demos_used"]),
        # Run data kept in docs/runs holds the success columns alone; its summary the time.
        "wall_seconds": float(rows[-1].get("wall_seconds") or summary.get("wall_seconds", "nan")),
        "env_steps": steps[-1],
    }


def report(run_dirs: list[Path], never: float) -> None:
    """Print the figures of existing run directories, complete or not, then per group
    (the runs whose names differ only in their last ``-seed`` part)."""
    print(
        f"{'run':<40} {'env steps':>9} {'converged at':>13} {'final':>6} {'last 20':>7} "
        f"{'best':>6} {'demos':>5} {'wall s':>7}"
    )
    groups: dict[str, list[dict]] = {}
    for run_dir in run_dirs:
        r = summarize_metrics(run_dir)
        groups.setdefault(run_dir.name.rpartition("-")[0], []).append(r)
        conv = "never" if r["steps_to_converge"] is None else str(r["steps_to_converge"])
        print(
            f"{run_dir.name:<40} {r['env_steps']:>9} {conv:>13} {r['final_success_rate']:>6.3f} "
            f"{r['last_20_mean_success']:>7.3f} {r['best_success_rate']:>6.3f} "
            f"{r['demos_used']:>5} {r['wall_seconds']:>7.0f}"
        )
    for name, runs in groups.items():
        print(group_line(name, runs, never))


def median_steps(runs: list[dict], never: float) -> float:
    """Median steps-to-converge, counting a run that never converged as ``never``."""
    return statistics.median(
        never if r["steps_to_converge"] is None else r["steps_to_converge"] for r in runs
    )


def group_line(label: str, runs: list[dict], never: float) -> str:
    """One group's figures per protocol: median steps, mean and lowest late level, lowest final."""
    parts = []
    for protocol in protocol_views(runs[0]):
        views = [protocol_views(r)[protocol] for r in runs]
        late = [v["last_20_mean_success"] for v in views]
        final = [v["final_success_rate"] for v in views]
        converged = sum(v["steps_to_converge"] is not None for v in views)
        parts.append(
            f"{protocol}: median steps_to_converge {median_steps(views, never):.0f} "
            f"({converged}/{len(views)} converged), last-20 success mean "
            f"{statistics.mean(late):.3f} min {min(late):.3f}, final min {min(final):.3f}"
        )
    return f"{label}: " + "; ".join(parts)


def parse_variant(text: str) -> tuple[str, tuple[str, ...]]:
    name, _, options = text.partition("=")
    return name, tuple(shlex.split(options))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="nav-1")
    parser.add_argument("--methods", default="early,sac")
    parser.add_argument("--modes", default="inline", help="inline, distributed or both")
    parser.add_argument(
        "--variant",
        action="append",
        type=parse_variant,
        help="NAME=OPTIONS: a setting to run, as `early train` options (repeatable; "
        "default: the defaults alone)",
    )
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
    parser.add_argument(
        "extra", nargs="*", help="more `early train` options for every run, after --"
    )
    args = parser.parse_args()
    if args.report:
        report(args.report, float(args.steps))
        return
    methods = args.methods.split(",")
    modes = args.modes.split(",")
    variants = args.variant or [("", ())]
    unknown = [m for m in modes if m not in MODES]
    if unknown:
        parser.error(f"unknown mode(s) {', '.join(unknown)}; choose from {', '.join(MODES)}")
    seeds = [int(s) for s in args.seeds.split(",")]
    started = time.perf_counter()
    groups = [(m, v, mode) for m in methods for v in variants for mode in modes]
    jobs = [(*g, s) for g in groups for s in seeds]
    with ThreadPoolExecutor(max_workers=args.jobs) as pool:
        futures = {
            (m, v[0], mode, s): pool.submit(
                run_one, args.task, m, v, mode, s, args.steps, args.out, args.extra
            )
            for m, v, mode, s in jobs
        }
        results = {job: future.result() for job, future in futures.items()}
    print(
        f"{'run':<40} {'converged at':>13} {'final':>6} {'last 20':>7} {'best':>6} "
        f"{'demos':>5} {'wall s':>7}"
    )
    for (method, variant, mode, seed), r in results.items():
        conv = "never" if r["steps_to_converge"] is None else str(r["steps_to_converge"])
        late = r.get("last_20_mean_success")
        print(
            f"{run_name(args.task, method, variant, mode, seed):<40} {conv:>13} "
            f"{r['final_success_rate']:>6.3f} {'-' if late is None else f'{late:.3f}':>7} "
            f"{r['best_success_rate']:>6.3f} {r['demos_used']:>5} {r['wall_seconds']:>7.0f}"
        )
    never = float(args.steps)

    def label(group: tuple[str, tuple[str, tuple[str, ...]], str]) -> str:
        method, (variant, _), mode = group
        return " ".join(part for part in (method, variant, mode if len(modes) > 1 else "") if part)

    runs = {g: [results[(g[0], g[1][0], g[2], s)] for s in seeds] for g in groups}
    for g in groups:
        print(group_line(label(g), runs[g], never))
    print(f"total wall time {time.perf_counter() - started:.0f} s")
    medians = {g: median_steps(runs[g], never) for g in groups}
    baseline = groups[-1]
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
