"""The four speed benchmarks run as a user runs them, at toy sizes, and print their figure.

Their figures are measured by hand (docs/performance.md); these runs only check that
each script still starts from the repository, runs its yardstick beside our code
and ends on the line its docstring promises, so a change elsewhere cannot leave a
benchmark broken until someone next wants its number.
"""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

from support import child_env

ROOT = Path(__file__).resolve().parent.parent
RATIO = r"\d+\.\d\dx"

# script, toy-size arguments ({tmp}: the test's directory), the pattern its last line must match
BENCHMARKS = [
    (
        "sac_updates.py",
        ["--batches", "32", "--rounds", "1", "--updates", "3", "--no-compiled"],
        rf"^ours/sb3 at batch 32: {RATIO} sb3, \d+% of limit \(cpu\), {RATIO} sb3, "
        r"\d+% of limit \(wall\)$",
    ),
    (
        "env_steps.py",
        ["--envs", "20", "--steps", "3", "--rounds", "1"],
        r"^batched/SyncVectorEnv at B=20: \d+\.\dx; evaluation \d+\.\d\d s$",
    ),
    (
        "transport.py",
        ["--batches", "5", "--rounds", "3"],
        r"^zenoh/inline: transitions \d+\.\d\dx, weights latency \d+\.\dx$",
    ),
    (
        "threads.py",
        [
            *("--rounds", "1", "--updates", "5", "--steps", "100"),
            *("--workloads", "updates,inline", "--tuned-spins", "1000000"),
        ],
        r"^default \([^)]+\) against the best setting: updates as it is \d\.\d\d, "
        r"updates beside a busy process \d\.\d\d, inline as it is \d\.\d\d, "
        r"inline beside a busy process \d\.\d\d$",
    ),
    (
        "train_wall.py",
        [
            "--steps",
            "300",
            "--eval-every",
            "300",
            "--eval-episodes",
            "5",
            "--threads",
            "1",
            "--out",
            "{tmp}/runs",
        ],
        rf"^sb3/inline {RATIO}, distributed/inline {RATIO} \(whole commands, 300 steps; ",
    ),
]


@pytest.mark.parametrize(
    ("script", "args", "last_line"), BENCHMARKS, ids=[b[0] for b in BENCHMARKS]
)
def test_benchmark_prints_its_figure(script: str, args: list[str], last_line: str, tmp_path):
    done = subprocess.run(
        [sys.executable, str(ROOT / "bench" / script), *(a.format(tmp=tmp_path) for a in args)],
        capture_output=True,
        text=True,
        timeout=600,
        cwd=tmp_path,  # not the repository: the script must find its own imports
        env=child_env(tmp_path),
    )
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-3000:]
    lines = done.stdout.strip().splitlines()
    assert lines, done.stderr[-3000:]
    assert re.search(last_line, lines[-1]), lines[-5:]
