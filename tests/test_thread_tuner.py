"""The learner's thread tuner: its choices on given update times, and a real run's numbers."""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from early.thread_tuner import ThreadTuner, candidate_threads


def test_candidates_are_powers_of_two_and_every_core():
    assert candidate_threads(1) == (1,)
    assert candidate_threads(2) == (1, 2)
    assert candidate_threads(8) == (1, 2, 4, 8)
    assert candidate_threads(12) == (1, 2, 4, 8, 12)


class Machine:
    """Update times per thread count that the test sets, and a clock it moves."""

    def __init__(self, seconds: dict[int, float]):
        self.seconds = seconds
        self.now = 0.0
        self.used: list[int] = []

    def tuner(self, **settings: float) -> ThreadTuner:
        return ThreadTuner(
            (1, 2),
            probe_updates=4,
            settle_updates=1,
            clock=lambda: self.now,
            set_threads=self.used.append,
            **settings,  # type: ignore[arg-type]
        )

    def run(self, tuner: ThreadTuner, updates: int) -> None:
        for _ in range(updates):
            took = self.seconds[tuner.threads]
            self.now += took
            tuner.record(took)


def test_it_keeps_the_faster_count_and_looks_again_less_often_while_it_stands():
    machine = Machine({1: 0.010, 2: 0.004})
    tuner = machine.tuner(hold_seconds=1.0, max_hold_seconds=4.0)
    assert tuner.threads == 1 and machine.used == [1]
    machine.run(tuner, 10)  # 5 updates at each count (one settles)
    assert tuner.threads == 2 and tuner.probes == 1 and tuner.means == {1: 0.010, 2: 0.004}
    machine.run(tuner, 2000)
    # Holds of 1, 2, 4, 4... seconds: 8 s of updates hold for about 1 + 2 + 4 s.
    assert tuner.threads == 2 and tuner.hold == 4.0 and 3 <= tuner.probes <= 4
    assert tuner.switches == 0


def test_a_slowdown_starts_a_probe_at_once_and_the_other_count_takes_over():
    machine = Machine({1: 0.010, 2: 0.004})
    tuner = machine.tuner(hold_seconds=100.0)
    machine.run(tuner, 10)
    assert tuner.threads == 2
    machine.seconds = {1: 0.010, 2: 0.040}  # another process took the second core
    machine.run(tuner, 5)  # one window of the slow count (and its settle)
    assert tuner.threads == 1, "a probe started at the first slow window"
    machine.run(tuner, 10)
    assert tuner.threads == 1 and tuner.probes == 2 and tuner.switches == 1
    assert tuner.state()["threads"] == 1 and tuner.state()["mean_update_ms"] == {
        "1": 10.0,
        "2": 40.0,
    }


def test_a_slowdown_at_one_thread_waits_for_the_hold():
    machine = Machine({1: 0.004, 2: 0.010})
    tuner = machine.tuner(hold_seconds=100.0)
    machine.run(tuner, 10)
    machine.seconds = {1: 0.012, 2: 0.100}  # more load: more threads would only be worse
    machine.run(tuner, 50)
    assert tuner.threads == 1 and tuner.probes == 1


def test_a_hopeless_count_is_given_up_at_its_first_slow_update():
    machine = Machine({1: 0.010, 2: 0.400})  # beside a busy process
    tuner = machine.tuner()
    machine.run(tuner, 5)  # 1 thread timed
    assert tuner.threads == 2
    machine.run(tuner, 1)
    assert tuner.threads == 1 and tuner.probes == 1 and tuner.means == {1: 0.010, 2: 0.400}


def test_bad_candidates_are_refused():
    with pytest.raises(ValueError, match="candidates"):
        ThreadTuner(())
    with pytest.raises(ValueError, match="candidates"):
        ThreadTuner((0, 2))


def metrics_without_wall_time(run_dir: Path) -> list[dict[str, str]]:
    with (run_dir / "metrics.csv").open() as rows:
        return [
            {k: v for k, v in row.items() if k != "wall_seconds"} for row in csv.DictReader(rows)
        ]


@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="one core: nothing to tune")
def test_a_tuned_run_learns_exactly_as_a_one_thread_run(tmp_path: Path):
    args = [sys.executable, "-m", "early", "train", "--inline", "--steps", "1500"]
    args += ["--eval-every", "500", "--eval-episodes", "20", "--no-compile"]
    env = {k: v for k, v in os.environ.items() if k != "EARLY_TORCH_THREADS"}
    env["XDG_CACHE_HOME"] = str(tmp_path / "cache")
    for name, threads in (("tuned", None), ("one", "1")):
        run_env = env if threads is None else {**env, "EARLY_TORCH_THREADS": threads}
        result = subprocess.run(
            [*args, "--run-dir", str(tmp_path / name)],
            env=run_env,
            capture_output=True,
            text=True,
            timeout=600,
        )
        assert result.returncode == 0, result.stderr
    tuned = json.loads((tmp_path / "tuned" / "summary.json").read_text())["torch_threads"]
    fixed = json.loads((tmp_path / "one" / "summary.json").read_text())["torch_threads"]
    assert tuned["tuned"] and tuned["probes"] >= 1 and set(tuned["mean_update_ms"]) == {"1", "2"}
    assert fixed == {"tuned": False, "threads": 1}
    assert metrics_without_wall_time(tmp_path / "tuned") == metrics_without_wall_time(
        tmp_path / "one"
    )
