"""Checkpoints and resume: a run killed at any moment goes on from its last checkpoint."""

from __future__ import annotations

import csv
import json
import signal
import sqlite3
import subprocess
import sys
from pathlib import Path

import pytest

import early.train as train_module
from early.checkpoint import (
    CHECKPOINT_FILE,
    CheckpointSchedule,
    load_checkpoint,
    save_atomically,
    truncate_csv,
)
from early.learner import Learner
from early.train import TrainConfig, train
from support import child_env, wait_for

EARLY = [sys.executable, "-m", "early"]
# Short runs that ask for their demos between the first checkpoint (250) and the kill.
OPTIONS = ["--task", "nav-1", "--eval-every", "250", "--eval-episodes", "10"]
OPTIONS += ["--checkpoint-every", "250", "--no-compile", "--demo-budget", "5"]
OPTIONS += ["--history", "5", "--r-query", "0.5", "--seed", "3"]
OPTIONS += ["--scale-inputs", "--random-steps", "0", "--gamma", "0.99"]  # as config() below


def config(steps: int) -> TrainConfig:
    config = TrainConfig(task="nav-1", steps=steps, seed=3, eval_every=250, eval_episodes=10)
    config.checkpoint_every, config.demo_budget, config.history, config.r_query = 250, 5, 5, 0.5
    # The checkpoint (250) and the kill (400) bracket this seed's five queries on scaled
    # inputs at the discount 0.99; raw coordinates, or 0.95, ask for some before 250.
    config.sac.scale_inputs, config.sac.gamma = True, 0.99
    return config


def rows(path: Path) -> list[dict[str, str]]:
    return list(csv.DictReader(path.open()))


def without_wall(path: Path) -> list[dict[str, str]]:
    return [{k: v for k, v in row.items() if k != "wall_seconds"} for row in rows(path)]


def test_schedule_is_due_at_each_multiple_once():
    schedule = CheckpointSchedule(every=500, start=0)
    assert not schedule.due(499) and schedule.due(500) and schedule.due(516)
    schedule.taken(516)
    assert not schedule.due(999) and schedule.due(1000)
    assert not CheckpointSchedule(every=0).due(10**9)
    assert CheckpointSchedule(every=500, start=1293).next == 1500


def test_save_is_atomic_and_csv_truncation_keeps_order(tmp_path: Path):
    path = tmp_path / CHECKPOINT_FILE
    save_atomically({"env_step": 7}, path)
    save_atomically({"env_step": 8}, path)
    assert load_checkpoint(path)["env_step"] == 8
    assert sorted(p.name for p in tmp_path.iterdir()) == [CHECKPOINT_FILE]
    metrics = tmp_path / "metrics.csv"
    metrics.write_text("env_step,success_rate\n250,0.1\n500,0.2\n750,0.3\n")
    assert truncate_csv(metrics, 500) == 1
    assert [r["env_step"] for r in rows(metrics)] == ["250", "500"]
    assert truncate_csv(metrics, -1) == 2 and rows(metrics) == []


@pytest.fixture(scope="module", autouse=True)
def one_torch_thread():
    """In-process runs take one thread, as the subprocesses do (child_env)."""
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("EARLY_TORCH_THREADS", "1")
        yield


class Killed(BaseException):
    """Stands for a SIGKILL: nothing after it runs (no summary, no final checkpoint)."""


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory: pytest.TempPathFactory) -> Path:
    run = tmp_path_factory.mktemp("full") / "run"
    train(config(1000), run)
    return run


def killed_at_400(config: TrainConfig, run: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """``train(config, run)`` as if SIGKILLed once it passed env step 400."""
    evaluate = Learner.maybe_evaluate

    def dies_at_400(self: Learner):
        if self.env_steps >= 400:
            raise Killed
        return evaluate(self)

    with monkeypatch.context() as patch:
        patch.setattr(Learner, "maybe_evaluate", dies_at_400)
        with pytest.raises(Killed):
            train(config, run)


def test_resumed_inline_run_is_the_uninterrupted_run(
    uninterrupted: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
):
    """Killed at 400 env steps (checkpoint at 250, every demo asked for after it), then
    resumed: the same metrics and queries as a run never stopped, no demo asked twice."""
    run = tmp_path / "run"
    killed_at_400(config(1000), run, monkeypatch)
    assert load_checkpoint(run / CHECKPOINT_FILE)["env_step"] == 250
    asked = [r["query_id"] for r in rows(run / "queries.csv")]
    assert len(asked) == 5 and all(int(r["env_step"]) > 250 for r in rows(run / "queries.csv"))

    def no_oracle(self, feature):
        raise AssertionError("a stored demo was asked for again")

    monkeypatch.setattr(train_module.RRTStarOracle, "demonstrate", no_oracle)
    summary = train(config(1000), run, resume=True)
    assert summary["status"] == "completed" and summary["env_steps"] == 1000
    assert without_wall(run / "metrics.csv") == without_wall(uninterrupted / "metrics.csv")
    assert rows(run / "queries.csv") == rows(uninterrupted / "queries.csv")
    full = json.loads((uninterrupted / "summary.json").read_text())
    for key in ("updates", "episodes", "demos_used", "steps_to_converge", "final_success_rate"):
        assert summary[key] == full[key], key


@pytest.mark.parametrize("method", ["sac-lfd", "gail", "bc", "ddpg-lfd"])
def test_a_resumed_baseline_is_the_uninterrupted_run(
    method: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
):
    """Each learner's whole state is in the checkpoint: GAIL's discriminator, BC's
    optimiser, DDPG-LfD's prioritised replay with its open n-step returns and noise."""
    settings = TrainConfig(task="nav-1", method=method, steps=1000, seed=3, eval_every=250)
    settings.eval_episodes, settings.checkpoint_every, settings.demo_budget = 10, 250, 5
    full = train(settings, tmp_path / "full")
    run = tmp_path / "run"
    killed_at_400(settings, run, monkeypatch)
    assert load_checkpoint(run / CHECKPOINT_FILE)["env_step"] == 250

    def no_oracle(self, feature):
        raise AssertionError("a stored demo was asked for again")

    monkeypatch.setattr(train_module.RRTStarOracle, "demonstrate", no_oracle)
    summary = train(settings, run, resume=True)
    assert summary["status"] == "completed" and summary["env_steps"] == 1000
    assert without_wall(run / "metrics.csv") == without_wall(tmp_path / "full" / "metrics.csv")
    for key in ("updates", "episodes", "demos_used", "final_success_rate"):
        assert summary[key] == full[key], key


def test_a_resumed_i_arld_run_is_the_uninterrupted_run(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
):
    """I-ARLD's rule (its history of states, the teacher steps spent) is in the checkpoint,
    and so is a takeover under way: the resumed run takes over where the first one did,
    and stores each takeover once."""
    settings = TrainConfig(task="nav-1", method="i-arld", steps=1000, seed=3, eval_every=250)
    # A short history, so that takeovers come before and after the checkpoint; this
    # seed's takeover t0016 runs from env step 259 to 268, across the checkpoint at 260.
    settings.eval_episodes, settings.checkpoint_every = 10, 260
    settings.i_arld.history, settings.i_arld.step_budget = 50, 300
    full = train(settings, tmp_path / "full")
    run = tmp_path / "run"
    killed_at_400(settings, run, monkeypatch)
    saved = load_checkpoint(run / CHECKPOINT_FILE)
    assert saved["env_step"] == 260 and saved["driver"]["teacher"]["takeovers"] > 0
    assert saved["driver"]["takeover"] is not None, "the checkpoint is not mid-takeover"
    after = [r for r in rows(run / "queries.csv") if int(r["env_step"]) > 260]
    assert after, "no takeover between the checkpoint and the kill"
    summary = train(settings, run, resume=True)
    assert summary["status"] == "completed" and summary["env_steps"] == 1000
    assert without_wall(run / "metrics.csv") == without_wall(tmp_path / "full" / "metrics.csv")
    assert rows(run / "queries.csv") == rows(tmp_path / "full" / "queries.csv")
    with sqlite3.connect(run / "demos.sqlite") as db:
        stored = [row[0] for row in db.execute("SELECT query_id FROM demos")]
    assert sorted(stored) == sorted(r["query_id"] for r in rows(run / "queries.csv"))
    for key in ("updates", "episodes", "demos_used", "demo_steps", "final_success_rate"):
        assert summary[key] == full[key], key


def early(args: list[str], tmp_path: Path) -> subprocess.CompletedProcess:
    return subprocess.run(
        EARLY + args, capture_output=True, text=True, timeout=900, env=child_env(tmp_path)
    )


def start_and_kill(args: list[str], run: Path, tmp_path: Path, after_step: int) -> None:
    """``early ARGS`` SIGKILLed once it checkpointed and evaluated at ``after_step``."""
    log = tmp_path / f"{run.name}.log"
    with log.open("w") as out:
        process = subprocess.Popen(
            EARLY + args, stdout=out, stderr=subprocess.STDOUT, env=child_env(tmp_path)
        )

    def evaluated() -> bool:
        metrics = run / "metrics.csv"
        done = metrics.is_file() and any(r["env_step"] == str(after_step) for r in rows(metrics))
        return done and (run / CHECKPOINT_FILE).is_file()

    try:
        # The learner plans the expert level first: minutes on a loaded machine.
        wait_for(f"step {after_step}", evaluated, 600, every=0.1, alive={"early": process}, log=log)
    finally:
        process.send_signal(signal.SIGKILL)
        process.wait(timeout=30)


def test_train_resume_after_sigkill_inline(uninterrupted: Path, tmp_path: Path):
    run = tmp_path / "run"
    args = ["train", "--inline", *OPTIONS, "--steps", "1000", "--run-dir", str(run)]
    start_and_kill(args, run, tmp_path, after_step=500)
    assert not (run / "summary.json").exists()
    result = early(["train", "--resume", str(run)], tmp_path)
    assert result.returncode == 0, result.stderr
    assert without_wall(run / "metrics.csv") == without_wall(uninterrupted / "metrics.csv")
    assert rows(run / "queries.csv") == rows(uninterrupted / "queries.csv")


def test_train_resume_after_sigkill_of_the_embedded_launcher(tmp_path: Path):
    """The launcher dies; its services stop by themselves (the learner checkpoints);
    ``--resume`` starts them again and the run completes, budget and demos carried on."""
    run = tmp_path / "run"
    args = ["train", *OPTIONS, "--steps", "1500", "--actors", "1", "--run-dir", str(run)]
    start_and_kill(args, run, tmp_path, after_step=500)
    result = early(["train", "--resume", str(run)], tmp_path)
    assert result.returncode == 0, result.stderr
    summary = json.loads((run / "summary.json").read_text())
    assert summary["status"] == "completed" and summary["env_steps"] == 1500
    steps = [int(r["env_step"]) for r in rows(run / "metrics.csv")]
    assert steps == list(range(250, 1501, 250))
    queries = [r["query_id"] for r in rows(run / "queries.csv")]
    stored = sqlite3.connect(run / "demos.sqlite").execute("SELECT query_id FROM demos").fetchall()
    assert len(queries) == len(set(queries)) == len(stored) == summary["demos_used"] <= 5
    assert json.loads((run / "learner.json").read_text())["starts"] == 2
    log = (run / "logs" / "learner.log").read_text()
    assert "learner start 1 resumes at env step" in log


def test_resume_refuses_other_options_and_finished_runs(uninterrupted: Path, tmp_path: Path):
    result = early(["train", "--resume", str(uninterrupted)], tmp_path)
    assert result.returncode == 2 and "complete" in result.stderr
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.json").write_bytes((uninterrupted / "config.json").read_bytes())
    result = early(["train", "--resume", str(run), "--seed", "4"], tmp_path)
    assert result.returncode == 2 and "--seed 4 differs from the run's 3" in result.stderr
    result = early(["train", "--resume", str(run), "--actors", "2"], tmp_path)
    assert result.returncode == 2 and "--actors" in result.stderr
    result = early(["train", "--resume", str(tmp_path / "none")], tmp_path)
    assert result.returncode == 2 and "no run started there" in result.stderr
    assert [p.name for p in run.iterdir()] == ["config.json"]  # the refusals wrote nothing
