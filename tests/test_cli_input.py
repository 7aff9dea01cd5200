"""The ``early`` command refuses what it cannot do before it writes anything.

Each bad input exits with code 2 and one line on stderr that names the flag, and
leaves no run directory behind; good spellings (``--steps 1e4``, a ``--config``
file, ``-h``) are taken.
"""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest
import typer
from typer.testing import CliRunner

import early.train
from early.cli_input import UsageErrorsOnOneLine, parse_count, unsolvable_task_problem
from early.config import TrainConfig
from early.envs import load_task
from services.cli import app
from support import child_env

NAV_1 = Path(__file__).resolve().parents[1] / "early" / "envs" / "tasks" / "nav-1.toml"


def walled_task(tmp_path: Path) -> Path:
    """nav-1 with one wall across the whole width: no start can reach the goal."""
    text = NAV_1.read_text().replace('name = "nav-1"', 'name = "walled"')
    lines = [
        "walls = [[[0.0, 10.0], [20.0, 10.0]]]" if line.startswith("walls") else line
        for line in text.splitlines()
    ]
    path = tmp_path / "walled.toml"
    path.write_text("\n".join(lines) + "\n")
    return path


def invoke(args: list[str]) -> Any:
    return CliRunner().invoke(app, args)


def refused(result: Any, flag: str) -> str:
    """The one-line message of a refused command, checked to name ``flag``."""
    assert result.exit_code == 2, result.output
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert len(lines) == 1, result.stderr
    assert lines[0].startswith("error:") and flag in lines[0], lines[0]
    return lines[0]


@pytest.mark.parametrize(
    ("args", "flag"),
    [
        (["--seed", "-1"], "--seed"),
        (["--alpha", "-1"], "--alpha"),
        (["--alpha", "nan"], "--alpha"),
        (["--steps", "100"], "--steps"),
        (["--steps", "1.5"], "--steps"),
        (["--steps", "ten"], "--steps"),
        (["--eval-every", "0"], "--eval-every"),
        (["--eval-episodes", "-3"], "--eval-episodes"),
        (["--demo-budget", "-1"], "--demo-budget"),
        (["--method", "bc", "--actors", "3"], "--actors"),
        (["--method", "gail", "--window", "2"], "--window"),
        (["--inline", "--actors", "3"], "--actors"),
        (["--method", "sac", "--history", "5"], "--history"),
        (["--method", "sac-lfd", "--no-ask-while-random"], "--ask-while-random"),
        (["--method", "sac-lfd", "--query-spacing", "1000"], "--query-spacing"),
        (["--method", "sac-lfd", "--upfront-demos", "10"], "--upfront-demos"),
        (["--method", "sac-lfd", "--query-failed-only"], "--query-failed-only"),
        (["--upfront-demos", "61"], "--upfront-demos"),
        (["--method", "bc", "--policy-average", "0.01"], "--policy-average"),
        (["--policy-average", "1"], "--policy-average"),
        (["--method", "bc", "--r-query", "0.5"], "--r-query"),
        (["--teach-rate", "5"], "--teach-rate"),
        (["--teach-port", "70000"], "--teach-port"),
        (["--method", "magic"], "--method"),
        (["--task", "nav-9"], "--task"),
        (["--n-step", "0"], "--n-step"),
        (["--method", "bc", "--n-step", "3"], "--n-step"),
        (["--method", "ddpg-lfd", "--alpha", "0.1"], "--alpha"),
        (["--inline", "--learner", "sac-value", "--no-autotune-entropy"], "--autotune-entropy"),
        (["--no-such-flag"], "--no-such-flag"),
        (["--gamma", "0"], "--gamma"),
        (["--gamma", "1.5"], "--gamma"),
        (["--method", "bc", "--gamma", "0.9"], "--gamma"),
    ],
)
def test_train_refuses_bad_input_in_one_line_naming_the_flag(
    args: list[str], flag: str, tmp_path: Path
):
    run_dir = tmp_path / "r"
    refused(invoke(["train", "--run-dir", str(run_dir), *args]), flag)
    assert not run_dir.exists()


def test_eval_refuses_a_bad_episode_count(tmp_path: Path):
    for episodes in ("-3", "0"):
        result = invoke(["eval", str(tmp_path), "--episodes", episodes])
        refused(result, "--episodes")


def test_eval_takes_the_run_directory_as_report_does(tmp_path: Path):
    assert "holds no policy.pt" in refused(invoke(["eval", str(tmp_path)]), str(tmp_path))
    assert "holds no policy.pt" in refused(invoke(["eval", "--run-dir", str(tmp_path)]), "")
    refused(invoke(["eval"]), "RUN_DIR")


def test_report_on_a_folder_without_runs_says_so(tmp_path: Path):
    (tmp_path / "empty").mkdir()
    message = refused(invoke(["report", str(tmp_path / "empty")]), "RUN_DIR")
    assert "holds none" in message


def test_a_service_refuses_an_endpoint_that_is_not_one(tmp_path: Path):
    result = invoke(["broker", "--run", "r", "--run-dir", str(tmp_path / "b"), "--connect", "foo"])
    assert "'foo' is not an endpoint" in refused(result, "--connect")
    assert not (tmp_path / "b").exists()
    refused(invoke(["status", "--connect", "tcp/host-without-port", "--run", "r"]), "--connect")


def test_an_actor_whose_hub_does_not_answer_says_so_fast(tmp_path: Path):
    config = tmp_path / "config.json"
    config.write_text("{}")
    args = ["actor", "--run", "r", "--config", str(config), "--connect", "tcp/127.0.0.1:9"]
    started = time.monotonic()
    result = subprocess.run(
        [sys.executable, "-m", "early", *args, "--connect-timeout", "1"],
        capture_output=True,
        text=True,
        timeout=120,
        env=child_env(tmp_path),
    )
    assert result.returncode == 2, result.stderr
    last = result.stderr.strip().splitlines()[-1]
    assert last.startswith("error:") and "--connect" in last and "nothing answers" in last
    assert "ZError" not in result.stderr and "Traceback" not in result.stderr
    assert time.monotonic() - started < 60


def test_step_counts_read_as_people_write_them():
    assert parse_count("1e4") == 10_000
    assert parse_count("100_000") == 100_000
    assert parse_count("2.5e4") == 25_000
    assert parse_count(1000) == 1000
    for bad in ("1.5", "1e-3", "ten", "inf", True):
        with pytest.raises(ValueError):
            parse_count(bad)  # type: ignore[arg-type]
    # Read as 10 000 and 20 000, then refused for another reason: the run is too short.
    message = refused(invoke(["train", "--steps", "1e4", "--eval-every", "2e4"]), "--steps")
    assert "--steps 10000" in message and "--eval-every 20000" in message


def test_help_version_and_panels():
    assert invoke(["--version"]).stdout.startswith("early ")
    short, long = invoke(["train", "-h"]), invoke(["train", "--help"])
    assert short.exit_code == long.exit_code == 0 and short.stdout == long.stdout
    for panel in ("Core", "SAC", "Distributed", "Teaching"):
        assert panel in short.stdout
    oracle = invoke(["oracle", "-h"]).stdout
    assert "--teach-rate" in oracle and "--steps-per-second" not in oracle


def capture_train(monkeypatch: pytest.MonkeyPatch) -> list[Any]:
    """Replace the inline trainer with one that records the config it was given."""
    seen: list[Any] = []

    def fake(
        config: Any, run_dir: Path, progress: Any = None, resume: bool = False
    ) -> dict[str, Any]:
        seen.append(config)
        return {"status": "completed"}

    monkeypatch.setattr(early.train, "train", fake)
    return seen


def test_a_config_file_sets_options_and_nested_settings(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
):
    seen = capture_train(monkeypatch)
    path = tmp_path / "run.toml"
    path.write_text(
        'method = "gail"\nsteps = "2e4"\neval-every = 500\ninline = true\n'
        "buffer_capacity = 5000\n[gail]\ndiscriminator_every = 3\n[oracle]\nmax_attempts = 4\n"
    )
    args = ["train", "--config", str(path), "--steps", "3000", "--no-compile"]
    result = invoke([*args, "--run-dir", str(tmp_path / "r")])
    assert result.exit_code == 0, result.output
    (config,) = seen
    assert config.method == "gail" and config.eval_every == 500 and config.buffer_capacity == 5000
    assert config.steps == 3000  # the command line overrides the file
    assert config.gail.discriminator_every == 3 and config.oracle.max_attempts == 4


@pytest.mark.parametrize(
    ("args", "section"),
    [
        (["--method", "early"], "sac"),
        (["--method", "gail"], "sac"),
        (["--method", "sac-lfd", "--learner", "sac-value"], "sac_value"),
        (["--method", "ddpg-lfd"], "ddpg_lfd"),
    ],
)
def test_gamma_sets_the_discount_of_the_methods_learner_alone(
    args: list[str], section: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
):
    seen = capture_train(monkeypatch)
    run = ["train", "--inline", "--steps", "3000", "--eval-every", "1000", "--no-compile"]
    result = invoke([*run, *args, "--gamma", "0.9", "--run-dir", str(tmp_path / "r")])
    assert result.exit_code == 0, result.output
    (config,) = seen
    sections = ("sac", "sac_value", "ddpg_lfd")
    discounts = {name: getattr(config, name).gamma for name in sections}
    defaults = {name: getattr(TrainConfig(), name).gamma for name in sections}
    assert discounts.pop(section) == 0.9
    assert all(gamma == defaults[name] for name, gamma in discounts.items()), discounts


@pytest.mark.parametrize(
    ("text", "words"),
    [
        ("bogus = 1\n", "unknown key 'bogus'"),
        ("[gail]\nnope = 1\n", "[gail] nope: unknown key"),
        ("[sac]\nalpha = 0.3\n", "the option --alpha"),
        ("[sac]\ngamma = 0.9\n", "the option --gamma"),
        ("[bc]\nbatch_size = 1.5\n", "[bc] batch_size"),
        ("seed = -1\n", "--seed"),
        ("steps = [\n", "not valid TOML"),
    ],
)
def test_a_config_file_with_a_bad_key_is_refused(text: str, words: str, tmp_path: Path):
    path = tmp_path / "run.toml"
    path.write_text(text)
    run_dir = tmp_path / "r"
    message = refused(invoke(["train", "--config", str(path), "--run-dir", str(run_dir)]), "")
    assert words in message
    assert not run_dir.exists()


def test_a_task_no_demonstrator_can_solve_is_refused_in_seconds(tmp_path: Path):
    task = walled_task(tmp_path)
    # CPU time: a few seconds of planning, however busy the machine is with other work.
    started = time.process_time()
    assert "none of" in (unsolvable_task_problem(load_task(str(task))) or "")
    assert time.process_time() - started < 20
    assert unsolvable_task_problem(load_task("nav-1")) is None
    run_dir = tmp_path / "r"
    result = invoke(["train", "--inline", "--task", str(task), "--run-dir", str(run_dir)])
    assert "the RRT* demonstrator reached the goal from none" in refused(result, "--task")
    assert not run_dir.exists()


def test_a_failure_inside_a_command_surfaces_as_itself(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
):
    def broken(*args: Any, **kwargs: Any) -> dict[str, Any]:
        raise RuntimeError("the trainer broke")

    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(early.train, "train", broken)
    result = invoke(["train", "--inline", "--steps", "2000"])
    assert isinstance(result.exception, RuntimeError), result.exception
    assert "the trainer broke" in str(result.exception)


def test_end_of_input_says_aborted_and_an_interrupt_exits_130():
    group = typer.Typer(cls=UsageErrorsOnOneLine)

    @group.command()
    def read() -> None:
        raise EOFError

    @group.command()
    def wait() -> None:
        raise KeyboardInterrupt

    ended = CliRunner().invoke(group, ["read"])
    assert ended.exit_code == 1 and ended.stderr.strip().endswith("aborted"), ended.stderr
    assert CliRunner().invoke(group, ["wait"]).exit_code == 130
