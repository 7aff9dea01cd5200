"""Does a core of its own speed up the distributed learner? Pinned and free, inside one run.

Starts one embedded nav-1 run (``early train --actors 1``) and, once its update
is compiled and warm, alternates every ``--phase`` seconds between

- **pinned**: the learner's main thread (the one that trains) alone on the last
  core, every other thread of every process of the run on the other cores;
- **free**: every thread of the run may run on every core (the default);

setting each thread's affinity from outside (``sched_setaffinity`` on the thread
ids under ``/proc/<pid>/task``; threads started during a phase inherit their
starter's cores until the next switch). Each phase's rate is the learner's
``early_learner_updates_total`` over the phase. Both ways share the run and the
half hour, so the machine's drift weighs on both alike::

    python bench/thread_placement.py                  # 6e4 steps, 12 s phases
    python bench/thread_placement.py --steps 30000 --phase 8

Linux only, 2 cores or more. The last line is ``pinned/free R.RRRx per pair
(median) ...``.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

WARM_UPDATES = 3000  # past the compile of the update and the first evaluations


def services(run_dir: Path) -> list[dict]:
    try:
        return json.loads((run_dir / "services.json").read_text())["services"]
    except (OSError, ValueError, KeyError):
        return []


def updates(metrics_url: str) -> float | None:
    try:
        text = urllib.request.urlopen(metrics_url, timeout=2).read().decode()
    except OSError:
        return None
    for line in text.splitlines():
        if line.startswith("early_learner_updates_total "):
            return float(line.split()[1])
    return None


def place(pids: list[int], trainer: int, cores: list[int], pinned: bool) -> None:
    """Every thread of ``pids`` on its phase's cores; ``trainer`` is the learner's main thread."""
    for pid in pids:
        try:
            threads = [int(t) for t in os.listdir(f"/proc/{pid}/task")]
        except FileNotFoundError:
            continue
        for thread in threads:
            if not pinned:
                allowed = set(cores)
            else:
                allowed = set(cores[-1:]) if thread == trainer else set(cores[:-1])
            with contextlib.suppress(OSError):  # the thread ended meanwhile
                os.sched_setaffinity(thread, allowed)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=60_000)
    parser.add_argument("--phase", type=float, default=12.0, help="seconds per phase")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--run-dir", type=Path, default=None)
    args = parser.parse_args()
    cores = sorted(os.sched_getaffinity(0))
    if len(cores) < 2:
        sys.exit("thread placement needs at least 2 cores")
    run_dir = args.run_dir or Path(tempfile.mkdtemp(prefix="thread-placement-")) / "run"
    env = {**os.environ, "EARLY_TORCH_THREADS": "1", "PYTHONUNBUFFERED": "1"}
    command = [sys.executable, "-m", "early", "train", "--task", "nav-1", "--method", "early"]
    command += ["--steps", str(args.steps), "--seed", str(args.seed), "--actors", "1"]
    command += ["--run-dir", str(run_dir)]
    run = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)
    try:
        while len(services(run_dir)) < 4 and run.poll() is None:
            time.sleep(1)
        listed = services(run_dir)
        learner = next(s for s in listed if s["role"] == "learner")
        pids = [run.pid, *(s["pid"] for s in listed)]
        url = learner["metrics_url"]
        print(f"run in {run_dir}; waiting for {WARM_UPDATES} updates", flush=True)
        while (updates(url) or 0) < WARM_UPDATES and run.poll() is None:
            time.sleep(1)
        rates: dict[bool, list[float]] = {True: [], False: []}
        pinned = True
        while run.poll() is None:
            place(pids, learner["pid"], cores, pinned)
            time.sleep(1.0)  # the switch itself and the cold caches after it are not counted
            before, started = updates(url), time.monotonic()
            time.sleep(args.phase)
            after, ended = updates(url), time.monotonic()
            if before is None or after is None or after <= before:
                break  # the run is ending
            rates[pinned].append((after - before) / (ended - started))
            name = "pinned" if pinned else "free"
            print(f"{name}: {rates[pinned][-1]:.1f} updates/s", flush=True)
            pinned = not pinned
        run.wait()
    finally:
        if run.poll() is None:
            run.terminate()
            run.wait(timeout=60)
    pairs = [a / b for a, b in zip(rates[True], rates[False], strict=False)]
    if not pairs:
        sys.exit("the run ended before a pinned and a free phase were measured")
    print(
        f"pinned/free {statistics.median(pairs):.3f}x per pair (median; mean "
        f"{statistics.mean(pairs):.3f}, {len(pairs)} pairs); pinned "
        f"{statistics.median(rates[True]):.1f} updates/s, free "
        f"{statistics.median(rates[False]):.1f} updates/s (medians)"
    )


if __name__ == "__main__":
    main()
