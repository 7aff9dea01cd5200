"""The embedded launcher starts again any service that dies before the run is complete."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import urllib.request
from collections.abc import Iterator
from pathlib import Path

import pytest

from early.demo_store import DemoStore
from services.supervision import CrashLoop, Liveliness, RestartPolicy
from support import child_env, wait_for

EARLY = [sys.executable, "-m", "services"]
OPTIONS = ["--task", "nav-1", "--eval-every", "250", "--eval-episodes", "10", "--no-compile"]
OPTIONS += ["--demo-budget", "5", "--history", "5", "--r-query", "0.5", "--seed", "3"]


def test_restarts_back_off_and_a_crash_loop_stops():
    policy = RestartPolicy(first_delay=1.0, max_delay=4.0, crash_loop=5, window=60.0)
    assert [policy.exited("broker", t) for t in (0.0, 1.0, 2.0, 3.0)] == [1.0, 2.0, 4.0, 4.0]
    with pytest.raises(CrashLoop, match="broker exited 5 times within 60 s"):
        policy.exited("broker", 4.0)
    # Exits older than the window are forgotten, and each service is counted alone.
    assert policy.exited("actor-0", 0.0) == 1.0 and policy.exited("actor-0", 100.0) == 1.0
    policy.restarted("actor-0")
    assert policy.restarts == {"actor-0": 1}


def services(run_dir: Path) -> dict:
    path = run_dir / "services.json"
    return json.loads(path.read_text()) if path.is_file() else {"services": []}


def pid_of(run_dir: Path, name: str) -> int:
    return next(s["pid"] for s in services(run_dir)["services"] if s["name"] == name)


def evaluated(run_dir: Path, step: int) -> bool:
    metrics = run_dir / "metrics.csv"
    return metrics.is_file() and f"\n{step}," in metrics.read_text()


def restarts_scraped(run_dir: Path) -> dict[str, float]:
    """``early_service_restarts_total`` by role, from the launcher's /metrics."""
    url = services(run_dir).get("launcher", {}).get("metrics_url")
    if url is None:
        return {}
    try:
        text = urllib.request.urlopen(url, timeout=2).read().decode()
    except OSError:
        return {}
    found = {}
    for line in text.splitlines():
        if line.startswith("early_service_restarts_total{"):
            role = line.split('role="', 1)[1].split('"', 1)[0]
            found[role] = float(line.split()[-1])
    return found


@contextlib.contextmanager
def training(run_dir: Path, log: Path, *args: str) -> Iterator[subprocess.Popen]:
    """``early train ARGS`` on ``run_dir``, stopped (SIGTERM) if the test ends before it."""
    with log.open("w") as out:
        process = subprocess.Popen(
            [*EARLY, "train", *OPTIONS, *args, "--run-dir", str(run_dir)],
            stdout=out,
            stderr=subprocess.STDOUT,
            env=child_env(run_dir.parent),
        )
    try:
        yield process
    finally:
        if process.poll() is None:
            process.terminate()
            process.wait(timeout=60)


def wait_for_first_evaluation(
    run_dir: Path, log: Path, process: subprocess.Popen
) -> dict[str, subprocess.Popen]:
    """Wait until the run has evaluated once; the processes to keep an eye on after."""
    alive = {"early train": process}
    wait_for(
        "the first evaluation",
        lambda: evaluated(run_dir, 250),
        600,  # the learner plans the expert level first: minutes on a loaded machine
        every=0.1,
        alive=alive,
        log=log,
    )
    return alive


def test_killed_actor_broker_and_oracle_are_restarted_and_the_run_completes(tmp_path: Path):
    run_dir = tmp_path / "run"
    log = tmp_path / "train.log"
    with training(run_dir, log, "--steps", "1250", "--actors", "1") as process:
        killed_and_restarted(run_dir, log, process)


def killed_and_restarted(run_dir: Path, log: Path, process: subprocess.Popen) -> None:
    alive = wait_for_first_evaluation(run_dir, log, process)
    killed = {name: pid_of(run_dir, name) for name in ("actor-0", "broker", "oracle-0")}
    for pid in killed.values():
        os.kill(pid, signal.SIGKILL)
    roles = {"actor": 1.0, "broker": 1.0, "demonstrator": 1.0}
    wait_for("the restarts counted", lambda: restarts_scraped(run_dir) == roles, 60, alive=alive)
    listed = {s["name"]: s for s in services(run_dir)["services"]}
    for name, pid in killed.items():
        assert listed[name]["restarts"] == 1 and listed[name]["pid"] != pid, name
    assert process.wait(timeout=900) == 0, log.read_text()[-3000:]

    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["status"] == "completed" and summary["env_steps"] == 1250
    assert summary["restarts"] == {
        "learner": 0,
        "broker": 1,
        "oracle-0": 1,
        "actor-0": 1,
    }
    # The broker came back with its budget and history: the whole budget, no demo twice.
    demos = DemoStore(run_dir / "demos.sqlite").load()
    assert len(demos) == summary["demos_used"] == 5
    assert "broker exited with code -9; starting it again" in log.read_text()


def test_a_crash_looping_service_stops_the_run_naming_its_log(tmp_path: Path):
    """An actor that dies as soon as it starts: after 5 exits the run stops, saying where
    to look (here every start is killed; a service that fails by itself is the same)."""
    run_dir = tmp_path / "run"
    log = tmp_path / "train.log"
    with training(run_dir, log, "--steps", "100000", "--actors", "1") as process:
        crash_loop(run_dir, log, process)


def crash_loop(run_dir: Path, log: Path, process: subprocess.Popen) -> None:
    wait_for_first_evaluation(run_dir, log, process)
    killed: set[int] = set()
    while process.poll() is None and len(killed) < 10:
        pid = pid_of(run_dir, "actor-0")
        if pid not in killed:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
            killed.add(pid)
        with contextlib.suppress(subprocess.TimeoutExpired):
            process.wait(timeout=0.2)
    assert process.wait(timeout=120) != 0
    text = log.read_text()
    assert "actor-0 exited 5 times within 60 s; the run stops" in text, text[-3000:]
    assert str(run_dir / "logs" / "actor-0.log") in text
    assert len(killed) == 5


def test_a_killed_learner_resumes_from_its_checkpoint_with_its_actors(tmp_path: Path):
    run_dir = tmp_path / "run"
    log = tmp_path / "train.log"
    args = ["--steps", "1000", "--actors", "1", "--checkpoint-every", "250"]
    with training(run_dir, log, *args) as process:
        alive = {"early train": process}
        wait_for(
            "the first checkpoint",
            lambda: "checkpoint at env step 250" in learner_log(run_dir),
            600,  # the learner plans the expert level first: minutes on a loaded machine
            every=0.1,
            alive=alive,
            log=log,
        )
        os.kill(pid_of(run_dir, "learner"), signal.SIGKILL)
        assert process.wait(timeout=900) == 0, log.read_text()[-3000:]
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["status"] == "completed" and summary["env_steps"] == 1000
    assert summary["restarts"]["learner"] == 1 and summary["restarts"]["actor-0"] == 1
    steps = [line.split(",")[0] for line in (run_dir / "metrics.csv").read_text().splitlines()]
    assert steps == ["env_step", "250", "500", "750", "1000"]
    assert json.loads((run_dir / "learner.json").read_text())["starts"] == 2
    assert "learner start 1 resumes at env step 250" in learner_log(run_dir)


def learner_log(run_dir: Path) -> str:
    path = run_dir / "logs" / "learner.log"
    return path.read_text() if path.is_file() else ""


def test_a_service_whose_token_stays_gone_is_unresponsive_once_seen():
    watch = Liveliness(lost_after=15.0)
    watch.started("broker", now=0.0)
    watch.changed("broker", alive=False, now=1.0)  # not seen yet since its start: not judged
    assert watch.unresponsive(now=100.0) == []
    watch.changed("broker", alive=True, now=2.0)
    watch.changed("broker", alive=False, now=10.0)
    assert watch.unresponsive(now=24.0) == [] and watch.unresponsive(now=25.0) == ["broker"]
    watch.changed("broker", alive=True, now=26.0)  # back in time: nothing to do
    assert watch.unresponsive(now=60.0) == []
    watch.changed("broker", alive=False, now=61.0)
    watch.started("broker", now=62.0)  # killed and started again: judged afresh
    assert watch.unresponsive(now=200.0) == [] and watch.gone_for("broker", 200.0) == 0.0


def test_a_stopped_service_whose_token_is_gone_is_killed_and_started_again(tmp_path: Path):
    """SIGSTOP: the process lives, but its session misses its lease and its token goes."""
    run_dir = tmp_path / "run"
    log = tmp_path / "train.log"
    # Long enough that the run outlives the 15 s a token may be gone, at 90 steps/s.
    with training(run_dir, log, "--steps", "5000", "--actors", "1") as process:
        alive = wait_for_first_evaluation(run_dir, log, process)
        stopped = pid_of(run_dir, "broker")
        os.kill(stopped, signal.SIGSTOP)
        try:
            wait_for(
                "the stopped broker restarted",
                lambda: restarts_scraped(run_dir).get("broker") == 1.0,
                180,
                alive=alive,
                log=log,
            )
        finally:
            with contextlib.suppress(ProcessLookupError):
                os.kill(stopped, signal.SIGCONT)  # a test that fails leaves nothing stopped
        assert pid_of(run_dir, "broker") != stopped
        assert process.wait(timeout=900) == 0, log.read_text()[-3000:]
    text = log.read_text()
    assert f"broker (pid {stopped}) lives but its liveliness token is gone for" in text, text
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["status"] == "completed" and summary["restarts"]["broker"] == 1
