"""End to end: ``early train --inline`` and ``early eval`` as a user runs them."""

from __future__ import annotations

import csv
import json
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from early.config import TrainConfig
from early.demo_store import DemoStore
from early.envs import load_task
from early.methods import load_policy
from early.sac_update import ActorParams, actor_heads
from support import child_env, wait_for

EARLY = [sys.executable, "-m", "early"]


def run_cli(
    args: list[str], tmp_path: Path, timeout: float = 300, **env: str
) -> subprocess.CompletedProcess:
    """``early ARGS`` in :func:`support.child_env`, with ``env`` set on top of it."""
    return subprocess.run(
        EARLY + args,
        capture_output=True,
        text=True,
        timeout=timeout,
        env={**child_env(tmp_path), **env},
    )


def short_run(run_dir: Path, tmp_path: Path, seed: int = 0, method: str = "early"):
    return run_cli(
        [
            "train",
            "--inline",
            "--task",
            "nav-1",
            "--method",
            method,
            "--steps",
            "1200",
            "--eval-every",
            "400",
            "--eval-episodes",
            "20",
            "--seed",
            str(seed),
            "--run-dir",
            str(run_dir),
        ],
        tmp_path,
    )


@pytest.fixture(scope="module")
def early_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    tmp = tmp_path_factory.mktemp("train")
    result = short_run(tmp / "run", tmp)
    assert result.returncode == 0, result.stderr
    return tmp / "run"


def test_inline_run_writes_every_file(early_run: Path):
    for name in (
        "config.json",
        "metrics.csv",
        "queries.csv",
        "summary.json",
        "demos.sqlite",
        "policy.pt",
        "learning_curve.png",
    ):
        assert (early_run / name).is_file(), name


def test_summary_and_metrics_hold_the_promised_fields(early_run: Path):
    summary = json.loads((early_run / "summary.json").read_text())
    for key in (
        "task",
        "method",
        "seed",
        "env_steps",
        "demos_used",
        "expert_success_rate",
        "final_success_rate",
        "best_success_rate",
        "steps_to_converge",
        "wall_seconds",
    ):
        assert key in summary, key
    assert summary["env_steps"] == 1200 and summary["task"] == "nav-1"
    assert 0 < summary["demos_used"] <= 60
    assert summary["expert_success_rate"] >= 0.95
    rows = list(csv.DictReader((early_run / "metrics.csv").open()))
    assert [int(r["env_step"]) for r in rows] == [400, 800, 1200]
    assert {"env_step", "success_rate", "mean_return", "demos_used"} <= set(rows[0])


def test_queries_and_demo_store_agree(early_run: Path):
    queries = list(csv.DictReader((early_run / "queries.csv").open()))
    demos = DemoStore(early_run / "demos.sqlite").load()
    summary = json.loads((early_run / "summary.json").read_text())
    assert len(queries) == len(demos) == summary["demos_used"]
    for row, demo in zip(queries, demos, strict=True):
        assert row["query_id"] == demo.query_id
        start = demo.trajectory.initial_state
        assert float(row["x"]) == pytest.approx(float(start[0]), abs=1e-4)
        assert float(row["uncertainty"]) >= float(row["trigger_uncertainty"])
        assert float(row["trigger_uncertainty"]) > float(row["threshold"])
        assert demo.trajectory.success


def test_eval_re_evaluates_the_saved_policy(early_run: Path, tmp_path: Path):
    result = run_cli(["eval", "--run-dir", str(early_run), "--plot"], tmp_path)
    assert result.returncode == 0, result.stderr
    record = json.loads((early_run / "eval.json").read_text())
    assert json.loads(result.stdout) == record  # stdout holds the record alone: it pipes
    last = list(csv.DictReader((early_run / "metrics.csv").open()))[-1]
    assert record["success_rate"] == pytest.approx(float(last["success_rate"]))
    outcomes = record["outcomes"]
    assert set(outcomes) == {"goal", "crash", "time limit"}
    assert sum(outcomes.values()) == record["episodes"] == 20
    assert outcomes["goal"] == round(record["success_rate"] * 20)
    assert (early_run / "eval_outcomes.png").stat().st_size > 10_000


def test_same_seed_gives_the_same_metrics(early_run: Path, tmp_path: Path):
    again = tmp_path / "again"
    assert short_run(again, tmp_path).returncode == 0

    def strip(path: Path) -> list[dict[str, str]]:
        return [
            {k: v for k, v in row.items() if k != "wall_seconds"}
            for row in csv.DictReader(path.open())
        ]

    assert strip(again / "metrics.csv") == strip(early_run / "metrics.csv")
    assert (again / "queries.csv").read_text() == (early_run / "queries.csv").read_text()


def test_sigterm_stops_an_inline_run_with_its_summary(tmp_path: Path):
    """``kill`` (or a batch scheduler's stop) ends the run as Ctrl-C does, summary written."""
    run_dir = tmp_path / "killed"
    args = ["train", "--inline", "--task", "nav-1", "--steps", "100000", "--eval-every", "200"]
    args += ["--eval-episodes", "20", "--no-compile", "--run-dir", str(run_dir)]
    log = tmp_path / "train.log"
    with log.open("w") as out:
        process = subprocess.Popen(
            EARLY + args, stdout=out, stderr=subprocess.STDOUT, env=child_env(tmp_path)
        )
    metrics = run_dir / "metrics.csv"
    wait_for(
        "the first evaluation",
        lambda: metrics.is_file() and len(metrics.read_text().splitlines()) > 1,
        180,
        every=0.2,
        alive={"early train": process},
        log=log,
    )
    process.send_signal(signal.SIGTERM)
    process.wait(timeout=60)
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["status"] == "interrupted", log.read_text()
    assert 0 < summary["env_steps"] < 100_000
    assert (run_dir / "policy.pt").is_file()


def test_sac_method_asks_for_no_demos(tmp_path: Path):
    result = short_run(tmp_path / "sac", tmp_path, method="sac")
    assert result.returncode == 0, result.stderr
    summary = json.loads((tmp_path / "sac" / "summary.json").read_text())
    assert summary["demos_used"] == 0 and summary["method"] == "sac"


def test_n_step_sac_trains_and_records_its_setting(tmp_path: Path):
    args = ["train", "--inline", "--steps", "600", "--eval-every", "300", "--eval-episodes", "10"]
    result = run_cli([*args, "--n-step", "5", "--run-dir", str(tmp_path / "r")], tmp_path)
    assert result.returncode == 0, result.stderr
    assert json.loads((tmp_path / "r" / "config.json").read_text())["config"]["sac"]["n_step"] == 5
    with (tmp_path / "r" / "metrics.csv").open() as rows:
        assert [int(row["env_step"]) for row in csv.DictReader(rows)] == [300, 600]


def test_a_run_without_entropy_backup_trains_and_records_its_setting(tmp_path: Path):
    args = ["train", "--inline", "--steps", "600", "--eval-every", "300", "--eval-episodes", "10"]
    result = run_cli([*args, "--no-backup-entropy", "--run-dir", str(tmp_path / "r")], tmp_path)
    assert result.returncode == 0, result.stderr
    config = json.loads((tmp_path / "r" / "config.json").read_text())["config"]
    assert config["sac"]["backup_entropy"] is False


def test_a_run_on_raw_coordinates_trains_and_its_networks_see_them_unscaled(tmp_path: Path):
    args = ["train", "--inline", "--steps", "600", "--eval-every", "300", "--eval-episodes", "10"]
    result = run_cli([*args, "--no-scale-inputs", "--run-dir", str(tmp_path / "r")], tmp_path)
    assert result.returncode == 0, result.stderr
    config = json.loads((tmp_path / "r" / "config.json").read_text())["config"]
    assert config["sac"]["scale_inputs"] is False
    saved = torch.load(tmp_path / "r" / "policy.pt", weights_only=False)
    assert torch.equal(saved["sac"]["actor"]["obs_scale"], torch.ones(4))


def test_a_run_with_a_normalised_policy_trains_and_its_saved_policy_keeps_the_norm(
    tmp_path: Path,
):
    args = ["train", "--inline", "--steps", "600", "--eval-every", "300", "--eval-episodes", "10"]
    result = run_cli([*args, "--actor-layer-norm", "--run-dir", str(tmp_path / "r")], tmp_path)
    assert result.returncode == 0, result.stderr
    config = json.loads((tmp_path / "r" / "config.json").read_text())["config"]
    assert config["sac"]["actor_layer_norm"] is True
    checkpoint = torch.load(tmp_path / "r" / "policy.pt", weights_only=False)
    policy = load_policy(checkpoint, load_task("nav-1"))
    obs = np.array([[3.0, 4.0, 10.0, 16.0], [15.0, 5.0, 10.0, 16.0]], dtype=np.float32)
    params = {k: v for k, v in checkpoint["sac"]["actor"].items() if k != "obs_scale"}
    scale = checkpoint["sac"]["actor"]["obs_scale"]
    actor = ActorParams(*params.values())
    x = torch.as_tensor(obs)
    normed = torch.tanh(actor_heads(actor, scale, x, layer_norm=True).mean).numpy()
    plain = torch.tanh(actor_heads(actor, scale, x, layer_norm=False).mean).numpy()
    np.testing.assert_allclose(policy(obs), normed, rtol=1e-5, atol=1e-6)
    assert not np.allclose(normed, plain, atol=1e-3)


def test_a_run_that_also_lifts_its_mean_action_trains_and_records_its_setting(tmp_path: Path):
    args = ["train", "--inline", "--steps", "600", "--eval-every", "300", "--eval-episodes", "10"]
    result = run_cli([*args, "--mean-action-q", "1", "--run-dir", str(tmp_path / "r")], tmp_path)
    assert result.returncode == 0, result.stderr
    config = json.loads((tmp_path / "r" / "config.json").read_text())["config"]
    assert config["sac"]["mean_action_q"] == 1.0


def test_a_run_with_demo_cloning_trains_and_records_its_setting(tmp_path: Path):
    args = ["train", "--inline", "--steps", "600", "--eval-every", "300", "--eval-episodes", "10"]
    # A short history fills within these 600 steps, so demos come and the term has rows.
    demo_bc = ["--demo-bc", "0.4", "--history", "3"]
    result = run_cli([*args, *demo_bc, "--run-dir", str(tmp_path / "r")], tmp_path)
    assert result.returncode == 0, result.stderr
    config = json.loads((tmp_path / "r" / "config.json").read_text())["config"]
    assert config["sac"]["demo_bc"] == 0.4
    summary = json.loads((tmp_path / "r" / "summary.json").read_text())
    assert summary["demos_used"] > 0 and summary["status"] == "completed"


def test_a_compiled_run_trains_and_records_its_setting(tmp_path: Path):
    args = ["train", "--inline", "--steps", "400", "--eval-every", "200", "--eval-episodes", "10"]
    result = run_cli([*args, "--compile", "--run-dir", str(tmp_path / "r")], tmp_path)
    assert result.returncode == 0, result.stderr
    assert json.loads((tmp_path / "r" / "config.json").read_text())["config"]["sac"]["compile"]
    summary = json.loads((tmp_path / "r" / "summary.json").read_text())
    assert summary["status"] == "completed" and summary["env_steps"] == 400


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--task", "nav-9"], "no task 'nav-9'"),
        (["--method", "magic"], "unknown method"),
        (["--steps", "0"], "'--steps': must be at least 1"),
        (["--window", "16"], "--window is an option of the distributed services"),
        (["--publish-every", "0"], "'--publish-every': must be at least 1"),
        (["--train-ahead", "-1"], "'--train-ahead': must be at least 0"),
        (["--train-ahead", "1"], "--train-ahead is an option of the distributed services"),
        (["--n-step", "0"], "'--n-step': must be at least 1"),
        (["--method", "gail", "--n-step", "3"], "gail does not use it"),
        (["--method", "bc", "--compile"], "--compile is a setting of the SAC learner"),
        (["--method", "bc", "--no-backup-entropy"], "--backup-entropy is a setting of the SAC"),
        (["--learner", "sac-value", "--no-backup-entropy"], "--backup-entropy is a setting of"),
        (["--method", "ddpg-lfd", "--no-scale-inputs"], "--scale-inputs is a setting of SAC"),
        (["--learner", "sac-value", "--no-scale-inputs"], "--scale-inputs is a setting of"),
        (["--method", "bc", "--actor-layer-norm"], "--actor-layer-norm is a setting of SAC"),
        (["--method", "ddpg-lfd", "--mean-episodes-every", "4"], "ddpg-lfd does not use it"),
        (["--mean-action-q", "-1"], "'--mean-action-q': must be at least 0, got -1"),
        (["--learner", "sac-value", "--mean-action-q", "1"], "--mean-action-q is a setting of"),
        (["--demo-bc", "-1"], "'--demo-bc': must be at least 0, got -1"),
        (["--method", "bc", "--demo-bc", "0.4"], "--demo-bc is a setting of the SAC learner"),
        (["--r-query", "1.5"], "--r-query must lie in [0, 1], got 1.5"),
        (["--actors", "4"], "--actors is an option of the distributed services"),
        (["--oracle-workers", "0"], "'--oracle-workers': must be at least 1"),
        (["--ray"], "--ray is an option of the distributed services"),
        (["--demonstrator", "robot"], "'robot' is not one of rrt, human, mixed"),
        (["--teach-rate", "0"], "'--teach-rate': must be positive"),
        (["--eval-protocol", "mine"], "'mine' is not one of task, reference"),
        (["--eval-protocol", "reference", "--eval-episodes", "15"], "a multiple of 10 episodes"),
        (["--learner", "magic"], "'magic' is not one of sac, sac-value"),
        (["--method", "bc", "--learner", "sac-value"], "--learner is a setting of the SAC-based"),
        (["--learner", "sac-value", "--n-step", "3"], "--n-step is a setting of the sac learner"),
        (["--threshold-rule", "median"], "'median' is not one of history, reference"),
        (["--method", "sac", "--count-demo-steps"], "--count-demo-steps is a setting of the"),
        (["--hindsight-goals", "-1"], "'--hindsight-goals': must be at least 0"),
        (["--method", "gail", "--hindsight-goals", "2"], "--hindsight-goals relabels env rewards"),
        (["--history", "0"], "'--history': must be at least 1"),
    ],
)
def test_bad_input_gets_a_clear_error(args: list[str], message: str, tmp_path: Path):
    run_dir = tmp_path / "r"
    result = run_cli(["train", "--inline", "--run-dir", str(run_dir), *args], tmp_path)
    assert result.returncode == 2
    assert message in result.stderr
    # Refused before anything was named or written.
    assert "run directory" not in result.stdout + result.stderr
    assert not run_dir.exists()


def test_a_zenoh_config_directory_must_hold_a_file_for_every_role_the_run_starts(
    tmp_path: Path,
):
    files = tmp_path / "zenoh"
    files.mkdir()
    (files / "learner.json5").write_text("{}")
    run_dir = tmp_path / "r"
    args = ["train", "--run-dir", str(run_dir), "--zenoh-config", str(files)]
    result = run_cli(args, tmp_path)
    assert result.returncode == 2
    lacks = "lacks actor.json5, broker.json5, demonstrator.json5, observer.json5"
    assert lacks in " ".join(result.stderr.split())
    assert not run_dir.exists()


@pytest.mark.parametrize("threads", ["two", "-1"])
def test_a_bad_thread_count_in_the_environment_gets_a_clear_error(threads: str, tmp_path: Path):
    run_dir = tmp_path / "r"
    result = run_cli(["train", "--run-dir", str(run_dir)], tmp_path, EARLY_TORCH_THREADS=threads)
    assert result.returncode == 2
    assert f"$EARLY_TORCH_THREADS must be a whole number of threads, got '{threads}'" in (
        result.stderr
    )
    assert not run_dir.exists()


def test_eval_without_checkpoint_fails_clearly(tmp_path: Path):
    result = run_cli(["eval", "--run-dir", str(tmp_path)], tmp_path)
    assert result.returncode == 2 and "no policy.pt" in result.stderr


def test_a_service_refuses_a_method_the_services_do_not_run(tmp_path: Path):
    config = tmp_path / "bc.json"
    config.write_text(json.dumps({"method": "bc"}))
    result = run_cli(
        [
            "learner",
            "--run",
            "r",
            "--config",
            str(config),
            "--run-dir",
            str(tmp_path / "r"),
            "--connect",
            "tcp/127.0.0.1:1",
        ],
        tmp_path,
    )
    assert result.returncode == 2
    assert "early train --inline" in result.stderr
    assert not (tmp_path / "r").exists()


def test_long_sac_runs_compile_by_default_and_others_do_not():
    from early.methods import COMPILE_FROM_STEPS, compiles_by_default

    assert compiles_by_default("early", COMPILE_FROM_STEPS)
    assert compiles_by_default("sac", 100_000)
    assert not compiles_by_default("early", COMPILE_FROM_STEPS - 1)
    assert not compiles_by_default("bc", 100_000)  # no SAC update to compile
    assert not compiles_by_default("ddpg-lfd", 100_000)


def test_without_a_cxx_compiler_long_runs_stay_eager(monkeypatch: pytest.MonkeyPatch):
    from early.methods import compiles_by_default

    monkeypatch.setenv("PATH", "/nonexistent")
    monkeypatch.delenv("CXX", raising=False)
    assert not compiles_by_default("early", 100_000)


def test_the_papers_settings_train_and_score_both_protocols(tmp_path: Path):
    """The reference learner, threshold rule, counted demo steps and protocol, end to end."""
    run_dir = tmp_path / "paper"
    args = ["train", "--inline", "--task", "nav-1", "--steps", "1500", "--eval-every", "500"]
    args += ["--eval-episodes", "20", "--learner", "sac-value", "--count-demo-steps"]
    args += ["--threshold-rule", "reference", "--eval-protocol", "reference"]
    args += ["--history", "3", "--r-query", "1.0", "--run-dir", str(run_dir)]
    result = run_cli(args, tmp_path)
    assert result.returncode == 0, result.stderr
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["eval_protocol"] == "reference" and set(summary["protocols"]) == {
        "reference",
        "task",
    }
    rows = list(csv.DictReader((run_dir / "metrics.csv").open()))
    assert [r["success_rate"] for r in rows] == [r["reference_success_rate"] for r in rows]
    assert all(r["task_success_rate"] != "" for r in rows)
    # Demo steps are env steps: the roll-outs' steps are the rest, one update each.
    assert summary["env_steps"] == 1500 and summary["demos_used"] > 0
    assert summary["updates"] > 1500 - summary["demo_steps"] - 200
    assert (run_dir / "policy_best.pt").is_file() and summary["best_step"] in {500, 1000, 1500}
    for extra in ([], ["--best"], ["--eval-protocol", "task"]):
        result = run_cli(["eval", "--run-dir", str(run_dir), *extra], tmp_path)
        assert result.returncode == 0, result.stderr
        record = json.loads((run_dir / "eval.json").read_text())
        protocol = "task" if extra[:1] == ["--eval-protocol"] else "reference"
        assert record["eval_protocol"] == protocol
        assert record["checkpoint"] == ("policy_best.pt" if extra == ["--best"] else "policy.pt")


def test_hindsight_goals_train_and_are_recorded(tmp_path: Path):
    run_dir = tmp_path / "her"
    args = ["train", "--inline", "--steps", "600", "--eval-every", "300", "--eval-episodes", "20"]
    args += ["--hindsight-goals", "2", "--run-dir", str(run_dir)]
    result = run_cli(args, tmp_path)
    assert result.returncode == 0, result.stderr
    config = json.loads((run_dir / "config.json").read_text())["config"]
    assert config["hindsight_goals"] == 2


def test_the_inline_only_settings_are_refused_for_the_services(tmp_path: Path):
    for flag in (["--learner", "sac-value"], ["--count-demo-steps"]):
        result = run_cli(["train", "--run-dir", str(tmp_path / "r"), *flag], tmp_path)
        assert result.returncode == 2 and "runs inline only" in result.stderr
        assert not (tmp_path / "r").exists()


def test_every_third_training_episode_acts_with_the_mean_action(tmp_path: Path):
    """With --mean-episodes-every 3, episodes 2, 5, 8, ... (from 0) act with the policy's
    mean action, inline and on every actor alike (one rule), and a run with it trains."""
    config = TrainConfig(mean_episodes_every=3)
    assert [e for e in range(9) if config.mean_episode(e)] == [2, 5, 8]
    assert not any(TrainConfig().mean_episode(e) for e in range(9))
    args = ["train", "--inline", "--steps", "400", "--eval-every", "200", "--eval-episodes", "10"]
    run_dir = str(tmp_path / "r")
    result = run_cli([*args, "--mean-episodes-every", "3", "--run-dir", run_dir], tmp_path)
    assert result.returncode == 0, result.stderr
    run_config = json.loads((tmp_path / "r" / "config.json").read_text())["config"]
    assert run_config["mean_episodes_every"] == 3


@pytest.mark.parametrize(
    ("method_args", "random_steps"),
    [([], 30), (["--method", "ddpg-lfd"], 0), (["--learner", "sac-value"], 0)],
    ids=["sac-learner", "ddpg-lfd", "sac-value"],
)
def test_random_steps_default_to_a_twentieth_of_the_run_on_the_sac_learner_only(
    tmp_path: Path, method_args: list[str], random_steps: int
):
    args = ["train", "--inline", "--steps", "600", "--eval-every", "300", "--eval-episodes", "10"]
    result = run_cli([*args, *method_args, "--run-dir", str(tmp_path / "r")], tmp_path)
    assert result.returncode == 0, result.stderr
    config = json.loads((tmp_path / "r" / "config.json").read_text())["config"]
    assert config["random_steps"] == random_steps


def query_steps(run_dir: Path) -> list[int]:
    with (run_dir / "queries.csv").open() as rows:
        return [int(row["env_step"]) for row in csv.DictReader(rows)]


def test_held_while_random_the_first_query_follows_the_random_steps(tmp_path: Path):
    args = ["train", "--inline", "--steps", "1200", "--eval-every", "600", "--eval-episodes"]
    args += ["10", "--random-steps", "600", "--history", "3", "--r-query", "0.5"]
    args += ["--demo-budget", "4", "--no-compile"]
    asking = run_cli([*args, "--run-dir", str(tmp_path / "asks")], tmp_path)
    held = run_cli([*args, "--no-ask-while-random", "--run-dir", str(tmp_path / "h")], tmp_path)
    assert asking.returncode == held.returncode == 0, asking.stderr + held.stderr
    assert min(query_steps(tmp_path / "asks")) < 600  # the same seed asks early unheld
    assert query_steps(tmp_path / "h") and min(query_steps(tmp_path / "h")) >= 600


def test_query_spacing_spreads_the_queries_over_the_run(tmp_path: Path):
    args = ["train", "--inline", "--steps", "1500", "--eval-every", "750", "--eval-episodes"]
    args += ["10", "--history", "3", "--r-query", "0.5", "--demo-budget", "4", "--no-compile"]
    args += ["--query-spacing", "400", "--run-dir", str(tmp_path / "spaced")]
    result = run_cli(args, tmp_path)
    assert result.returncode == 0, result.stderr
    steps = query_steps(tmp_path / "spaced")
    assert len(steps) >= 2, steps  # the same seed asks for 4 unspaced (test above)
    assert all(step >= 400 * n for n, step in enumerate(steps)), steps


def test_up_front_demos_come_before_the_first_step_and_the_rule_asks_for_the_rest(
    tmp_path: Path,
):
    args = ["train", "--inline", "--steps", "1500", "--eval-every", "750", "--eval-episodes"]
    args += ["10", "--history", "3", "--r-query", "0.5", "--demo-budget", "4", "--no-compile"]
    args += ["--upfront-demos", "3", "--run-dir", str(tmp_path / "mixed")]
    result = run_cli(args, tmp_path)
    assert result.returncode == 0, result.stderr
    rows = list(csv.DictReader((tmp_path / "mixed" / "queries.csv").open()))
    assert [(r["query_id"], r["env_step"]) for r in rows[:3]] == [
        ("u0000", "0"),
        ("u0001", "0"),
        ("u0002", "0"),
    ]
    assert [r["query_id"] for r in rows[3:]] == ["q0001"]  # the same seed asks for 4 alone
    assert json.loads((tmp_path / "mixed" / "summary.json").read_text())["demos_used"] == 4


def test_failed_only_queries_are_a_variant_the_run_records(tmp_path: Path):
    args = ["train", "--inline", "--steps", "1500", "--eval-every", "750", "--eval-episodes"]
    args += ["10", "--history", "3", "--r-query", "0.5", "--demo-budget", "4", "--no-compile"]
    args += ["--query-failed-only", "--run-dir", str(tmp_path / "failed")]
    result = run_cli(args, tmp_path)
    assert result.returncode == 0, result.stderr
    config = json.loads((tmp_path / "failed" / "config.json").read_text())
    assert config["config"]["query_failed_only"] is True
    assert query_steps(tmp_path / "failed")  # the untrained policy fails: it still asks
