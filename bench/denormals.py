"""Denormal floats: a DDPG-LfD run with the CPU's denormals flushed to zero, and without.

``early.torch_setup.configure_torch`` turns on ``torch.set_flush_denormal``. This
benchmark shows what that buys: two ``early train --inline --method ddpg-lfd`` runs
on nav-1, started together in this one call so they share whatever else loads the
machine, one as the product runs and one with the setting left off (this file's
child role makes ``set_flush_denormal`` a no-op before the CLI starts). Both have
the same seed and settings. It then counts the denormal numbers in each run's final
networks (``policy.pt``), the cause of the slow-down::

    python bench/denormals.py                  # 3000 steps each
    python bench/denormals.py --steps 5000 --method early

The last line is ``flushed/kept R.RRx env steps/s (METHOD, N steps)``.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

from early.run_dir import read_csv


def child(flush: bool, train_args: list[str]) -> None:
    """``early train`` with or without flushing; the CLI's own code does the rest."""
    import torch

    if not flush:
        torch.set_flush_denormal = lambda mode: True  # the CPU's default: denormals kept
    from early.cli import app

    app(["train", *train_args])


def count_denormals(policy: Path) -> tuple[int, int]:
    """(denormal floats, all floats) in the tensors of a run's ``policy.pt``."""
    import torch

    tiny = torch.finfo(torch.float32).tiny
    checkpoint = torch.load(policy, map_location="cpu", weights_only=False)
    denormal = total = 0

    def visit(value: object) -> None:
        nonlocal denormal, total
        if isinstance(value, torch.Tensor) and value.is_floating_point():
            magnitude = value.abs()
            denormal += int(((magnitude > 0) & (magnitude < tiny)).sum())
            total += value.numel()
        elif isinstance(value, dict):
            for item in value.values():
                visit(item)

    visit(checkpoint)
    return denormal, total


def main() -> None:
    if sys.argv[1:2] == ["--role"]:  # a child: the rest is early train's, untouched
        child(sys.argv[2] == "flushed", sys.argv[3:])
        return
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=3000)
    parser.add_argument("--method", default="ddpg-lfd")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=None, help="where the runs go (default: tmp)")
    parser.add_argument("--role", choices=["bench", "flushed", "kept"], default="bench")
    args = parser.parse_args()

    out = args.out or Path(tempfile.mkdtemp(prefix="denormals-"))
    out.mkdir(parents=True, exist_ok=True)
    # One torch thread each: the two runs share the cores (docs/performance.md, Threads).
    env = {**os.environ, "EARLY_TORCH_THREADS": "1", "PYTHONUNBUFFERED": "1"}
    train = ["--inline", "--task", "nav-1", "--method", args.method, "--seed", str(args.seed)]
    train += ["--steps", str(args.steps), "--eval-every", "1000", "--eval-episodes", "1000"]
    runs = {}
    for role in ("flushed", "kept"):
        log = (out / f"{role}.log").open("w")
        command = [sys.executable, __file__, "--role", role, *train]
        command += ["--run-dir", str(out / role)]
        runs[role] = subprocess.Popen(command, env=env, stdout=log, stderr=subprocess.STDOUT)
    for role, process in runs.items():
        if process.wait() != 0:
            sys.exit(f"the {role} run failed: see {out / role}.log")

    rate, marks = {}, {}
    for role in runs:
        marks[role] = read_csv(out / role / "metrics.csv")
        summary = json.loads((out / role / "summary.json").read_text())
        rate[role] = summary["steps_per_second"]
        denormal, total = count_denormals(out / role / "policy.pt")
        print(
            f"{role}: {summary['env_steps']} steps in {summary['wall_seconds']:.0f} s "
            f"({rate[role]:.1f} steps/s), final success {summary['final_success_rate']:.3f}, "
            f"{denormal} of {total} floats in policy.pt denormal"
        )
    # Each evaluation's time on the runs' own clocks: the gap grows as denormals pile up
    # (once the flushed run ends, the kept one has the cores to itself, so its last
    # spans understate the gap).
    evaluations = list(zip(marks["flushed"], marks["kept"], strict=True))
    for before, after in itertools.pairwise(evaluations):
        flushed, kept = (
            float(after[i]["wall_seconds"]) - float(before[i]["wall_seconds"]) for i in (0, 1)
        )
        span = f"steps {before[0]['env_step']}-{after[0]['env_step']}"
        print(f"{span}: flushed {flushed:.0f} s, kept {kept:.0f} s ({kept / flushed:.2f}x)")
    print(f"runs in {out}")
    print(
        f"flushed/kept {rate['flushed'] / rate['kept']:.2f}x env steps/s "
        f"({args.method}, {args.steps} steps)"
    )


if __name__ == "__main__":
    main()
