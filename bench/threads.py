"""Speed at each torch thread setting, alone and beside a busy process.

A 2-core machine is often shared: a second run, a browser, the suite. OpenMP's
threads meet at a barrier after every op, and while they spin there they take
cores from everything else. This bench times, in a fresh process per setting (so
that OpenMP reads its wait policy at start), up to three workloads:

- ``updates``: the default SAC update (batch 128, 256x256 networks), updates/s;
- ``inline``: ``early train --inline`` on nav-1, env steps/s from its summary;
- ``distributed``: ``early train`` (embedded services, one actor), the same;

for these settings:

- ``the default``: what ``early`` does unless told: a learner times its updates at
  1 thread and at every core and keeps the faster, looking again now and then
  (``early.thread_tuner``); waiting threads spin a million times, then sleep;
- ``1 thread``: ``EARLY_TORCH_THREADS=1``;
- ``every core, spinning``: ``OMP_WAIT_POLICY=ACTIVE`` (OpenMP's own habit);
- ``every core, sleeping``: ``OMP_WAIT_POLICY=PASSIVE`` (``early``'s wait before the tuner);
- with ``--spins N,...``: every core, each waiting thread spinning N times before it
  sleeps (``GOMP_SPINCOUNT``, passive otherwise);
- with ``--tuned-spins N,...``: the default's tuner, its waiting threads spinning N
  times instead of the default's million (a candidate default);

each with the machine as it is and beside a competing CPU-bound process (one core
busy, a second at a third), in alternating rounds so that load drifts alike. It
prints each setting's median updates/s per condition and, last, the default's
ratio to the best setting per workload and condition::

    python bench/threads.py             # 3 rounds of every workload
    python bench/threads.py --workloads updates --rounds 5 --updates 500
    python bench/threads.py --workloads inline,distributed --steps 3000
    python bench/threads.py --spins 10000,100000     # also two short spins
    python bench/threads.py --workloads inline --tuned-spins 1000000

The runs are not compiled (``--no-compile``): a compile would dominate a short run.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

from early.torch_setup import usable_cores

CORES = str(usable_cores())


def setting(
    threads: str | None, policy: str | None, spins: str | None = None
) -> dict[str, str | None]:
    """A setting's environment; None removes a variable, so that `early` sets its own."""
    return {"EARLY_TORCH_THREADS": threads, "OMP_WAIT_POLICY": policy, "GOMP_SPINCOUNT": spins}


SETTINGS = {
    "the default": setting(None, None),
    "1 thread": setting("1", "PASSIVE"),
    "every core, spinning": setting(CORES, "ACTIVE"),
    "every core, sleeping": setting(CORES, "PASSIVE"),
}
DEFAULT = "the default"


def spin_setting(spins: int) -> tuple[str, dict[str, str | None]]:
    """Every core, each waiting thread spinning ``spins`` times (libgomp's GOMP_SPINCOUNT,
    about 100 000 a millisecond) before it sleeps."""
    return f"every core, {spins} spins then sleeping", setting(CORES, "PASSIVE", str(spins))


def tuned_spin_setting(spins: int) -> tuple[str, dict[str, str | None]]:
    """The default's tuner with its waiting threads spinning ``spins`` times."""
    return f"the default, {spins} spins", setting(None, "PASSIVE", str(spins))


# Run in a child: the policy must be in the environment before torch loads OpenMP.
MEASURE = """
import sys, time
import early  # first: it sets OpenMP's wait before torch loads
import numpy as np, torch
from early.sac import SAC, Batch, SACConfig
from early.thread_tuner import ThreadTuner, candidate_threads
from early.torch_setup import configure_torch, torch_threads, tunes_threads, usable_cores
configure_torch(torch_threads("learner"))
# As the learner does unless told: time each update, keep the faster thread count.
tuner = ThreadTuner(candidate_threads(usable_cores())) if tunes_threads("learner") else None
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
    began = time.perf_counter()
    sac.update(batch)
    if tuner is not None:
        tuner.record(time.perf_counter() - began)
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


ROOT = Path(__file__).resolve().parents[1]
UNITS = {"updates": "updates/s", "inline": "steps/s", "distributed": "steps/s"}


def setting_env(setting: str) -> dict[str, str]:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    for name, value in SETTINGS[setting].items():
        if value is None:
            env.pop(name, None)
        else:
            env[name] = value
    return env


def updates_per_second(setting: str, updates: int) -> float:
    result = subprocess.run(
        [sys.executable, "-c", MEASURE, str(updates)],
        env=setting_env(setting),
        capture_output=True,
        text=True,
        check=True,
    )
    return float(result.stdout.split()[-1])


def train_steps_per_second(setting: str, steps: int, distributed: bool) -> float:
    """A whole ``early train`` run's env steps/s, as its summary reports it."""
    with tempfile.TemporaryDirectory() as tmp:
        run_dir = Path(tmp) / "run"
        args = [sys.executable, "-m", "early", "train", "--task", "nav-1", "--steps", str(steps)]
        args += ["--eval-every", str(steps), "--eval-episodes", "10", "--no-compile"]
        args += ["--run-dir", str(run_dir)]
        args += ["--actors", "1"] if distributed else ["--inline"]
        env = setting_env(setting)
        env.setdefault("XDG_CACHE_HOME", str(Path(tmp) / "cache"))
        subprocess.run(args, env=env, capture_output=True, text=True, check=True)
        return float(json.loads((run_dir / "summary.json").read_text())["steps_per_second"])


def measure(workload: str, setting: str, args: argparse.Namespace) -> float:
    if workload == "updates":
        return updates_per_second(setting, args.updates)
    return train_steps_per_second(setting, args.steps, distributed=workload == "distributed")


def competing() -> list[subprocess.Popen[bytes]]:
    """One core busy and a second at a third: about 1.3 cores of someone else's work."""
    return [
        subprocess.Popen([sys.executable, "-c", "while True: pass"]),
        subprocess.Popen([sys.executable, "-c", PART_TIME]),
    ]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workloads", default="updates,inline,distributed")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--updates", type=int, default=1000, help="per updates measurement")
    parser.add_argument("--steps", type=int, default=4000, help="per inline or distributed run")
    parser.add_argument(
        "--spins",
        default="",
        help="also these GOMP_SPINCOUNT settings, comma-separated (e.g. 10000,100000)",
    )
    parser.add_argument(
        "--tuned-spins",
        default="",
        help="also the default's tuner with these GOMP_SPINCOUNT settings, comma-separated",
    )
    args = parser.parse_args()
    for option, make in (("spins", spin_setting), ("tuned_spins", tuned_spin_setting)):
        value = getattr(args, option)
        try:
            SETTINGS.update(make(int(n)) for n in value.split(",") if n.strip())
        except ValueError:
            flag = "--" + option.replace("_", "-")
            parser.error(f"{flag}: whole numbers separated by commas (got {value!r})")
    workloads = [w for w in args.workloads.split(",") if w]
    unknown = sorted(set(workloads) - set(UNITS))
    if unknown or not workloads:
        parser.error(f"--workloads: choose from {', '.join(UNITS)} (got {args.workloads!r})")
    if args.rounds < 1 or args.updates < 1 or args.steps < 100:
        parser.error("--rounds and --updates must be at least 1, --steps at least 100")
    conditions = ("as it is", "beside a busy process")
    results: dict[tuple[str, str, str], list[float]] = {}
    for round_ in range(args.rounds):
        for condition in conditions:
            others = competing() if condition != "as it is" else []
            try:
                for workload in workloads:
                    for setting in SETTINGS:
                        rate = measure(workload, setting, args)
                        results.setdefault((workload, condition, setting), []).append(rate)
                        print(
                            f"round {round_ + 1}, {condition}, {workload}, {setting}: "
                            f"{rate:.1f} {UNITS[workload]}",
                            flush=True,
                        )
            finally:
                for process in others:
                    process.kill()
                    process.wait()
    ratios = []
    for workload in workloads:
        for condition in conditions:
            medians = {s: statistics.median(results[(workload, condition, s)]) for s in SETTINGS}
            best = max(medians, key=medians.__getitem__)
            line = ", ".join(f"{s} {m:.1f}" for s, m in medians.items())
            print(f"{workload}, {condition} ({UNITS[workload]}): {line}; best: {best}")
            ratios.append(f"{workload} {condition} {medians[DEFAULT] / medians[best]:.2f}")
    print(f"default ({DEFAULT}) against the best setting: {', '.join(ratios)}")


if __name__ == "__main__":
    main()
