"""A run directory belongs to one run: `early train` refuses one in use unless told."""

from __future__ import annotations

import csv
import subprocess
import sys
from pathlib import Path

import pytest

from early.run_dir import RunDirectoryInUse, claim_run_directory, run_entries
from support import child_env

EARLY = [sys.executable, "-m", "early"]
SHORT = ["--task", "nav-1", "--steps", "400", "--eval-every", "200", "--eval-episodes", "10"]
SHORT += ["--demo-budget", "3", "--no-compile"]


def early(args: list[str], tmp_path: Path) -> subprocess.CompletedProcess:
    return subprocess.run(
        EARLY + args, capture_output=True, text=True, timeout=300, env=child_env(tmp_path)
    )


def used_run_dir(path: Path) -> Path:
    """A directory as a finished run leaves it (only the files the check looks at)."""
    (path / "logs").mkdir(parents=True)
    (path / "config.json").write_text("{}\n")
    (path / "metrics.csv").write_text("env_step,success_rate\n1000,0.5\n")
    (path / "demos.sqlite").write_bytes(b"")
    (path / "demos.sqlite-wal").write_bytes(b"")
    return path


def test_claim_refuses_a_run_and_overwrite_removes_only_its_files(tmp_path: Path):
    run = used_run_dir(tmp_path / "run")
    (run / "train.log").write_text("captured by whoever started the run\n")
    (run / "notes.txt").write_text("mine\n")
    with pytest.raises(RunDirectoryInUse, match=r"config\.json"):
        claim_run_directory(run)
    assert (run / "metrics.csv").is_file()
    claim_run_directory(run, overwrite=True)
    assert sorted(p.name for p in run.iterdir()) == ["notes.txt", "train.log"]
    claim_run_directory(run)  # foreign files alone are no run
    claim_run_directory(tmp_path / "missing")
    assert not (tmp_path / "missing").exists() and run_entries(tmp_path / "missing") == []


@pytest.mark.parametrize("mode", [["--inline"], []], ids=["inline", "distributed"])
def test_train_refuses_a_used_run_directory_before_writing(tmp_path: Path, mode: list[str]):
    run = used_run_dir(tmp_path / "run")
    before = {p.name: p.read_bytes() for p in run.iterdir() if p.is_file()}
    result = early(["train", *mode, *SHORT, "--run-dir", str(run)], tmp_path)
    assert result.returncode == 2, result.stderr
    error = [line for line in result.stderr.splitlines() if "error" in line]
    assert len(error) == 1 and "--overwrite" in error[0] and str(run) in error[0]
    after = {p.name: p.read_bytes() for p in run.iterdir() if p.is_file()}
    assert after == before and sorted(p.name for p in run.iterdir()) == [
        "config.json",
        "demos.sqlite",
        "demos.sqlite-wal",
        "logs",
        "metrics.csv",
    ]


def test_overwrite_starts_the_run_again_from_nothing(tmp_path: Path):
    run = used_run_dir(tmp_path / "run")
    result = early(["train", "--inline", *SHORT, "--overwrite", "--run-dir", str(run)], tmp_path)
    assert result.returncode == 0, result.stderr
    steps = [row["env_step"] for row in csv.DictReader((run / "metrics.csv").open())]
    assert steps == ["200", "400"]
    assert not (run / "logs").exists()
