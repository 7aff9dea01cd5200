"""What a run tells people and pipes: lines per evaluation, the summary on stdout,
TensorBoard event files and the provenance in ``config.json``."""

from __future__ import annotations

import csv
import json
import re
import subprocess
import sys
from pathlib import Path

import pytest
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from early.cli import TrainProgress
from early.learner import Progress
from support import child_env

LINE = re.compile(
    r"^step (\d+)/600  success \d\.\d{3}  demos \d+/60  \d+ steps/s  "
    r"ETA (\d+h\d\dm|\d+m\d\ds|\d+s)$"
)


@pytest.fixture(scope="module")
def piped_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, subprocess.CompletedProcess]:
    """A short inline run whose stdout and stderr are pipes, as under a batch job."""
    tmp = tmp_path_factory.mktemp("logs")
    run_dir = tmp / "run"
    args = ["train", "--inline", "--steps", "600", "--eval-every", "200", "--eval-episodes", "10"]
    result = subprocess.run(
        [sys.executable, "-m", "early", *args, "--no-compile", "--run-dir", str(run_dir)],
        capture_output=True,
        text=True,
        timeout=900,
        env=child_env(tmp),
    )
    assert result.returncode == 0, result.stderr
    return run_dir, result


def test_a_piped_run_logs_a_line_per_evaluation_and_the_summary_on_stdout(piped_run):
    run_dir, result = piped_run
    lines = [line for line in result.stderr.splitlines() if line.startswith("step ")]
    assert [int(LINE.match(line).group(1)) for line in lines] == [200, 400, 600], result.stderr
    assert "━" not in result.stderr  # no progress bar drawn into a log
    summary = json.loads(result.stdout)  # stdout holds the summary alone
    assert summary == json.loads((run_dir / "summary.json").read_text())


def test_event_files_hold_the_runs_curves(piped_run):
    run_dir, _ = piped_run
    assert list(run_dir.glob("events.out.tfevents.*"))
    events = EventAccumulator(str(run_dir))
    events.Reload()
    rows = list(csv.DictReader((run_dir / "metrics.csv").open()))
    success = events.Scalars("eval/success_rate")
    assert [e.step for e in success] == [int(r["env_step"]) for r in rows] == [200, 400, 600]
    for event, row in zip(success, rows, strict=True):
        assert event.value == pytest.approx(float(row["success_rate"]), abs=1e-5)
    tags = set(events.Tags()["scalars"])
    for tag in ("episode/return", "episode/uncertainty", "demos/used", "loss/critic"):
        assert tag in tags, tag
    assert "sac/temperature" in tags and "eval/mean_return" in tags


def test_config_records_where_the_run_came_from(piped_run):
    run_dir, _ = piped_run
    record = json.loads((run_dir / "config.json").read_text())["provenance"]
    assert record["command"].startswith("early train --inline --steps 600")
    assert re.fullmatch(r"[0-9a-f]{40}", record["git_commit"])  # the tests run from a checkout
    for key in ("early", "python", "torch", "zenoh"):
        assert record[key], key
    assert record["cores"] >= 1 and record["usable_cores"] >= 1


def test_plain_progress_prints_one_line_per_evaluation(capsys: pytest.CaptureFixture[str]):
    """Distributed runs report every status message; the log keeps one line per evaluation."""
    with TrainProgress(eval_every=100, plain=True) as progress:
        progress(Progress(3, 10, None, 0, 60, 0.0, phase="expert"))
        progress(Progress(10, 10, None, 0, 60, 0.0, phase="expert"))
        progress(Progress(50, 300, None, 0, 60, 10.0))  # no evaluation yet
        for step in (100, 120, 150, 200, 300):
            progress(Progress(step, 300, 0.5, 2, 60, 10.0))
    lines = capsys.readouterr().err.splitlines()
    assert lines[0].startswith("expert level: planning the demonstrator's paths from 10")
    steps = [line.split()[1] for line in lines if line.startswith("step ")]
    assert steps == ["100/300", "200/300", "300/300"]
    assert lines[-1].endswith("ETA 0s") and "ETA 20s" in lines[1]
