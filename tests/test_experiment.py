"""``early experiment`` end to end: a tiny real grid, interrupted by a real signal, resumed."""

from __future__ import annotations

import csv
import dataclasses
import json
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import typer
from typer.testing import CliRunner

from early.cli import app, check_train_args
from early.experiment import ExperimentConfig, ExperimentError, run_experiment, run_state
from support import child_env, wait_for

EARLY = [sys.executable, "-m", "early"]
GRID = [
    "experiment",
    "--tasks",
    "nav-1",
    "--methods",
    "early,sac",
    "--seeds",
    "0",
    "--steps",
    "1500",  # long enough that the second run is still training when the signal lands
    "--eval-every",
    "500",
    "--eval-episodes",
    "5",
    "--jobs",
    "1",
]


def snapshot(run_dir: Path) -> dict[str, tuple[int, bytes]]:
    """Every file of a run with its modification time and bytes."""
    return {
        str(p.relative_to(run_dir)): (p.stat().st_mtime_ns, p.read_bytes())
        for p in sorted(run_dir.rglob("*"))
        if p.is_file()
    }


def completed(run_dir: Path) -> bool:
    try:
        return json.loads((run_dir / "summary.json").read_text())["status"] == "completed"
    except (OSError, ValueError, KeyError):
        return False


@pytest.fixture(scope="module")
def interrupted_then_resumed(tmp_path_factory: pytest.TempPathFactory) -> dict:
    """Run the grid, SIGINT it once the first run is done and the second has begun, resume."""
    tmp = tmp_path_factory.mktemp("experiment")
    out = tmp / "exp"
    env = child_env(tmp)
    first, second = out / "runs" / "nav-1-early-0", out / "runs" / "nav-1-sac-0"
    proc = subprocess.Popen(
        [*EARLY, *GRID, "--out", str(out)],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        wait_for("the first run to complete", lambda: completed(first), 150, every=0.05)
        # The second run has started training: its learner has written config.json.
        wait_for("the second run to start", (second / "config.json").is_file, 60, every=0.05)
        proc.send_signal(signal.SIGINT)
        _, interrupted_err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    state_after_interrupt = run_state(
        second, json.loads((second / "experiment.json").read_text())["train_args"]
    )
    before = snapshot(first)
    resumed = subprocess.run(
        [*EARLY, *GRID, "--out", str(out)], env=env, capture_output=True, text=True, timeout=180
    )
    return {
        "out": out,
        "first": first,
        "second": second,
        "interrupt_code": proc.returncode,
        "interrupted_err": interrupted_err,
        "state_after_interrupt": state_after_interrupt,
        "first_before": before,
        "resumed": resumed,
        "env": env,
    }


def test_interrupt_stops_the_grid_with_the_second_run_unfinished(interrupted_then_resumed):
    r = interrupted_then_resumed
    assert r["interrupt_code"] == 130, r["interrupted_err"]
    assert "resume" in r["interrupted_err"]
    assert r["state_after_interrupt"] == "partial"


def test_resume_keeps_the_finished_run_and_completes_the_other(interrupted_then_resumed):
    r = interrupted_then_resumed
    assert r["resumed"].returncode == 0, r["resumed"].stderr
    assert "1 trained, 1 already complete, 0 failed" in r["resumed"].stderr
    assert snapshot(r["first"]) == r["first_before"]  # not a byte or a timestamp changed
    assert completed(r["second"])
    metrics = list(csv.DictReader((r["second"] / "metrics.csv").open()))
    # Redone from nothing: one row per evaluation of one run, not the half run's plus these.
    assert [int(m["env_step"]) for m in metrics] == [500, 1000, 1500]


def test_each_run_that_ends_gets_a_line_with_its_outcome(interrupted_then_resumed):
    r = interrupted_then_resumed
    # Printed as each run ends, so a grid's log (no progress bar there) shows how it goes.
    summary = json.loads((r["first"] / "summary.json").read_text())
    converged = (
        f"converged at {summary['steps_to_converge']} steps"
        if summary["steps_to_converge"] is not None
        else "never converged"
    )
    line = f"done nav-1-early-0: {converged}, final success {summary['final_success_rate']:.3f}"
    assert line in r["interrupted_err"]
    assert "done nav-1-sac-0: " in r["resumed"].stderr
    assert "done nav-1-early-0" not in r["resumed"].stderr  # skipped: complete from before


def test_resume_writes_summary_and_report(interrupted_then_resumed):
    out = interrupted_then_resumed["out"]
    rows = list(csv.DictReader((out / "summary.csv").open()))
    assert [(row["task"], row["method"], row["runs"]) for row in rows] == [
        ("nav-1", "early", "1"),
        ("nav-1", "sac", "1"),
    ]
    report = (out / "report.md").read_text()
    assert "| nav-1 | early |" in report and "| nav-1 | sac |" in report
    for name in ("success-nav-1.png", "steps-to-converge.png"):
        assert (out / "figures" / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def grid_config(out: Path, eval_episodes: int = 5) -> ExperimentConfig:
    """The GRID above as a config, to run in this process (no CLI start-up to wait for)."""
    return ExperimentConfig(
        tasks=["nav-1"],
        methods=["early", "sac"],
        seeds=[0],
        steps=1500,
        eval_every=500,
        eval_episodes=eval_episodes,
        out=out,
    )


def test_a_complete_grid_trains_nothing(interrupted_then_resumed):
    r = interrupted_then_resumed
    before = snapshot(r["out"] / "runs")
    result = run_experiment(grid_config(r["out"]))
    assert (result.completed, result.failed) == ([], [])
    assert [run.name for run in result.skipped] == ["nav-1-early-0", "nav-1-sac-0"]
    assert snapshot(r["out"] / "runs") == before


def test_a_run_completed_with_other_options_is_refused(interrupted_then_resumed):
    r = interrupted_then_resumed
    before = snapshot(r["out"] / "runs")
    with pytest.raises(ExperimentError, match=r"nav-1-early-0.*other train options"):
        run_experiment(grid_config(r["out"], eval_episodes=6))
    assert snapshot(r["out"] / "runs") == before


def test_bad_grid_is_refused_before_anything_runs(tmp_path: Path):
    out = tmp_path / "exp"
    args = ["experiment", "--out", str(out), "--tasks", "nav-1,nav-9"]
    result = CliRunner().invoke(app, [*args, "--methods", "early,nope", "--seeds", "0,0"])
    assert result.exit_code == 2
    message = " ".join(result.output.split())  # rich wraps long lines
    for part in ("unknown method(s) nope", "nav-9", "seeds listed twice"):
        assert part in message
    assert not out.exists()


@pytest.mark.parametrize(
    ("train_args", "message"),
    [
        ("--alpha 0.1", "--train-args for bc: --alpha is a setting of SAC; bc does not use it"),
        ("--history 5", "--train-args for bc: --history is a setting of the episode query rule"),
        ("--alpha -1", "--train-args for early: Invalid value for '--alpha'"),
        ("--bogus 3", "--train-args for early: No such option: --bogus"),
        ("--actors 2", "--train-args for early: --actors is an option of the distributed"),
    ],
)
def test_train_args_are_checked_per_method_before_any_run(
    tmp_path: Path, train_args: str, message: str
):
    out = tmp_path / "exp"
    args = ["experiment", "--out", str(out), "--tasks", "nav-1", "--methods", "early,bc"]
    result = CliRunner().invoke(app, [*args, "--seeds", "0", "--train-args", train_args])
    assert result.exit_code == 2, result.output
    assert message in " ".join(result.output.split())  # rich wraps long lines
    assert not out.exists()


def test_train_args_that_suit_every_method_pass_the_check():
    config = ExperimentConfig(
        tasks=["nav-1", "nav-2"],
        methods=["early", "sac-lfd", "gail"],
        seeds=[0],
        steps=2000,
        train_args=["--alpha", "0.1", "--random-steps", "500"],
    )
    check_train_args(config)  # raises typer.Exit on any problem
    with pytest.raises(typer.Exit):
        check_train_args(dataclasses.replace(config, methods=["early", "ddpg-lfd"]))


def test_config_rejects_options_the_grid_sets():
    config = ExperimentConfig(
        tasks=["nav-1"], methods=["early"], seeds=[0], train_args=["--seed", "3", "--alpha", "0.1"]
    )
    with pytest.raises(ExperimentError, match="--seed"):
        config.validate()
    ExperimentConfig(
        tasks=["nav-1"], methods=["early"], seeds=[0], train_args=["--alpha", "0.1"]
    ).validate()


def test_run_names_and_arguments():
    config = ExperimentConfig(tasks=["nav-2"], methods=["sac-lfd"], seeds=[4], steps=500)
    (run,) = config.grid()
    assert run.name == "nav-2-sac-lfd-4"
    args = config.train_args_of(run)
    assert args[:1] == ["--inline"] and args[args.index("--steps") + 1] == "500"


def test_a_run_resumes_only_from_its_own_checkpoint(tmp_path: Path):
    from early.experiment import resumable

    run_dir = tmp_path / "run"
    run_dir.mkdir()
    (run_dir / "experiment.json").write_text(json.dumps({"train_args": ["--seed", "0"]}))
    assert not resumable(run_dir, ["--seed", "0"])  # no checkpoint yet
    (run_dir / "checkpoint.pt").write_bytes(b"")
    assert resumable(run_dir, ["--seed", "0"])
    assert not resumable(run_dir, ["--seed", "1"])
    assert not resumable(tmp_path / "missing", ["--seed", "0"])


def test_each_run_gets_a_learners_threads_within_its_share_of_the_cores(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
):
    import early.torch_setup as torch_setup

    def threads(jobs: int, **settings: object) -> int | None:
        grid = ExperimentConfig(["nav-1"], ["sac"], [0], out=tmp_path, jobs=jobs, **settings)
        return grid.threads_per_run()

    monkeypatch.delenv("EARLY_TORCH_THREADS", raising=False)
    monkeypatch.setattr(torch_setup, "usable_cores", lambda: 8)
    # As `early train` would (half the cores), and never more than a run's share.
    # A lone run's learner chooses while it runs, as `early train`'s does.
    assert [threads(jobs) for jobs in (1, 2, 4, 16)] == [None, 4, 2, 1]
    monkeypatch.setattr(torch_setup, "usable_cores", lambda: 2)
    assert [threads(1), threads(2)] == [None, 1]
    monkeypatch.setenv("EARLY_TORCH_THREADS", "6")  # the user's threads, split between jobs
    assert [threads(1), threads(2), threads(12)] == [6, 3, 1]
    assert threads(2, torch_threads=5) == 5
    assert threads(2, ray_address="local") == 1
