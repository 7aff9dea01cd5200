"""SAC updates per second at each torch thread setting, alone and beside a busy process.

A 2-core machine is often shared: a second run, a browser, the suite. OpenMP's
threads meet at a barrier after every op, and while they spin there they take
cores from everything else. This bench times the default SAC update (batch 128,
256x256 networks) in a fresh process per setting, so that OpenMP reads its wait
policy at start, for three settings:

- ``1 thread``: ``EARLY_TORCH_THREADS=1``;
- ``2 threads, spinning``: every core, ``OMP_WAIT_POLICY=ACTIVE`` (OpenMP's own habit);
- ``2 threads, sleeping``: every core, ``OMP_WAIT_POLICY=PASSIVE`` (``early``'s default);

each with the machine as it is and beside a competing CPU-bound process (one core
busy, a second at a third), in alternating rounds so that load drifts alike. It
prints each setting's median updates/s per condition and, last, the default's
ratio to the best setting in each condition::

    python bench/threads.py             # 3 rounds, 300 updates a measurement
    python bench/threads.py --rounds 5 --updates 500
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
from pathlib import Path

SETTINGS = {
    "1 thread": {"EARLY_TORCH_THREADS": "1", "OMP_WAIT_POLICY": "PASSIVE"},
    "2 threads, spinning": {"EARLY_TORCH_THREADS": "0", "OMP_WAIT_POLICY": "ACTIVE"},
    "2 threads, sleeping": {"EARLY_TORCH_THREADS": "0", "OMP_WAIT_POLICY": "PASSIVE"},
}
DEFAULT = "2 threads, sleeping"

# Run in a child: the policy must be in the environment before torch loads OpenMP.
MEASURE = """
import sys, time
import numpy as np, torch
from early.sac import SAC, Batch, SACConfig
from early.torch_setup import configure_torch
configure_torch()
g = torch.Generator().manual_seed(0)
obs = torch.rand(128, 4, generator=g) * 20
done = (torch.rand(128, generator=g) < 0.1).float()
batch = Batch(obs, torch.rand(128, 2, generator=g) * 2 - 1, done * 1001 - 1,
              obs + torch.rand(128, 4, generator=g) - 0.5, done, 0.99 * (1 - done))
sac = SAC(4, 2, np.full(4, 20.0), SACConfig())
for _ in range(20):
    sac.update(batch)
start = time.perf_counter()
for _ in range(int(sys.argv[1])):
    sac.update(batch)
print(int(sys.argv[1]) / (time.perf_counter() - start))
"""

# A third of a core: busy for 10 ms, asleep for 20.
PART_TIME = """
import time
while True:
    end = time.perf_counter() + 0.01
    while time.perf_counter() < end:
        pass
    time.sleep(0.02)
"""


def updates_per_second(setting: str, updates: int) -> float:
    env = {**os.environ, **SETTINGS[setting]}
    env["PYTHONPATH"] = str(Path(__file__).resolve().parents[1])
    result = subprocess.run(
        [sys.executable, "-c", MEASURE, str(updates)],
        env=env,
        capture_output=True,
        text=True,
        check=True,
    )
    return float(result.stdout.split()[-1])


def competing() -> list[subprocess.Popen[bytes]]:
    """One core busy and a second at a third: about 1.3 cores of someone else's work."""
    return [
        subprocess.Popen([sys.executable, "-c", "while True: pass"]),
        subprocess.Popen([sys.executable, "-c", PART_TIME]),
    ]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--updates", type=int, default=300)
    args = parser.parse_args()
    if args.rounds < 1 or args.updates < 1:
        parser.error("--rounds and --updates must be at least 1")
    results: dict[tuple[str, str], list[float]] = {}
    for round_ in range(args.rounds):
        for condition in ("as it is", "beside a busy process"):
            others = competing() if condition != "as it is" else []
            try:
                for setting in SETTINGS:
                    rate = updates_per_second(setting, args.updates)
                    results.setdefault((condition, setting), []).append(rate)
                    print(f"round {round_ + 1}, {condition}, {setting}: {rate:.1f} updates/s")
            finally:
                for process in others:
                    process.kill()
                    process.wait()
    ratios = []
    for condition in ("as it is", "beside a busy process"):
        medians = {s: statistics.median(results[(condition, s)]) for s in SETTINGS}
        best = max(medians, key=medians.__getitem__)
        line = ", ".join(f"{s} {m:.1f}/s" for s, m in medians.items())
        print(f"{condition}: {line}; best: {best}")
        ratios.append(f"{condition} {medians[DEFAULT] / medians[best]:.2f}")
    print(f"default ({DEFAULT}) against the best setting: {', '.join(ratios)}")


if __name__ == "__main__":
    main()
