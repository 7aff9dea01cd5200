"""The embedded distributed run as a user starts it: `early train` without --inline.

Real processes on loopback zenoh, killed with real signals, scraped by a real
Prometheus server (Debian's ``prometheus`` package, installed by .ci/run).
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import urllib.parse
import urllib.request
from pathlib import Path

import pytest

from early.demo_store import DemoStore
from early.torch_setup import usable_cores
from support import child_env, wait_for

EARLY = [sys.executable, "-m", "services"]


def start_training(
    run_dir: Path, tmp_path: Path, *extra: str, env: dict[str, str] | None = None
) -> subprocess.Popen:
    command = [
        *EARLY,
        "train",
        "--task",
        "nav-1",
        "--steps",
        "1500",
        "--eval-every",
        "500",
        "--eval-episodes",
        "20",
        "--run-dir",
        str(run_dir),
        *extra,
    ]
    return subprocess.Popen(
        command,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        env=child_env(tmp_path) if env is None else env,
    )


def services(run_dir: Path) -> list[dict]:
    path = run_dir / "services.json"
    return json.loads(path.read_text())["services"] if path.is_file() else []


def learner_env_steps(run_dir: Path) -> int:
    for service in services(run_dir):
        if service["role"] == "learner":
            try:
                text = urllib.request.urlopen(service["metrics_url"], timeout=2).read().decode()
            except OSError:
                return 0
            for line in text.splitlines():
                if line.startswith("early_learner_env_steps_total "):
                    return int(float(line.split()[1]))
    return 0


def alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def finish(process: subprocess.Popen, timeout: float = 240) -> tuple[str, str]:
    out, err = process.communicate(timeout=timeout)
    assert process.returncode == 0, err.decode()[-3000:]
    return out.decode(), err.decode()


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


@pytest.fixture
def prometheus(tmp_path: Path):
    """A real Prometheus server discovering the run's services through file_sd."""
    binary = shutil.which("prometheus")
    if binary is None:
        pytest.fail("the prometheus server is not installed (.ci/run installs Debian's package)")
    port = free_port()
    targets = tmp_path / "runs" / ".prometheus" / "*.json"
    config = tmp_path / "prometheus.yml"
    config.write_text(
        "global: {scrape_interval: 1s}\n"
        "scrape_configs:\n"
        "  - job_name: early\n"
        f"    file_sd_configs: [{{files: ['{targets}'], refresh_interval: 1s}}]\n"
    )
    process = subprocess.Popen(
        [
            binary,
            f"--config.file={config}",
            f"--storage.tsdb.path={tmp_path / 'tsdb'}",
            f"--web.listen-address=127.0.0.1:{port}",
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    yield f"http://127.0.0.1:{port}"
    process.terminate()
    process.wait(timeout=20)


def prometheus_value(base: str, query: str) -> float | None:
    url = f"{base}/api/v1/query?{urllib.parse.urlencode({'query': query})}"
    try:
        data = json.loads(urllib.request.urlopen(url, timeout=2).read())
    except OSError:
        return None
    results = data.get("data", {}).get("result", [])
    return float(results[0]["value"][1]) if results else None


def test_embedded_run_survives_a_killed_actor_and_is_scraped_by_prometheus(
    tmp_path: Path, prometheus: str
):
    run_dir = tmp_path / "runs" / "embedded"
    process = start_training(run_dir, tmp_path, "--actors", "2")
    wait_for(
        "the learner to receive 300 steps",
        lambda: learner_env_steps(run_dir) >= 300,
        120,
        every=0.2,
    )
    actors = [s for s in services(run_dir) if s["role"] == "actor"]
    assert len(actors) == 2
    os.kill(actors[0]["pid"], signal.SIGKILL)
    # Prometheus found every service from prometheus_targets.json and scrapes the learner.
    steps = wait_for(
        "Prometheus to scrape the learner",
        lambda: prometheus_value(prometheus, 'early_learner_env_steps_total{role="learner"}'),
        60,
        every=0.2,
    )
    assert steps > 0
    up = wait_for(
        "targets up",
        lambda: prometheus_value(prometheus, 'count(up{job="early"} == 1)'),
        60,
        every=0.2,
    )
    assert up >= 4  # learner, broker, oracle, the surviving actor
    finish(process)

    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["mode"] == "distributed" and summary["status"] == "completed"
    assert summary["env_steps"] >= 1500
    roles = sorted(s["role"] for s in services(run_dir))
    assert roles == ["actor", "actor", "broker", "demonstrator", "learner"]
    for name in (
        "config.json",
        "metrics.csv",
        "queries.csv",
        "summary.json",
        "demos.sqlite",
        "policy.pt",
        "services.json",
        "prometheus_targets.json",
    ):
        assert (run_dir / name).is_file(), name
    # Every answered query is one stored demo, never more than the budget.
    demos = DemoStore(run_dir / "demos.sqlite").load()
    answered = (run_dir / "queries.csv").read_text().strip().splitlines()[1:]
    assert len(demos) == summary["demos_used"] <= 60
    assert {row.split(",")[1] for row in answered} <= {d.query_id for d in demos}
    # Nothing is left running.
    for service in services(run_dir):
        assert not alive(service["pid"]), service["name"]


def running_with_one_actor(
    run_dir: Path, tmp_path: Path, env: dict[str, str] | None = None
) -> tuple[subprocess.Popen, list[int]]:
    """An embedded run that has begun to train, and the pids of its services."""
    process = start_training(run_dir, tmp_path, "--actors", "1", env=env)
    wait_for("the run to start", lambda: learner_env_steps(run_dir) >= 100, 120, every=0.2)
    return process, [s["pid"] for s in services(run_dir)]


def assert_all_exit(pids: list[int], within: float) -> None:
    """Each of ``pids`` exits within ``within`` seconds; the ones left are killed, so a
    failure here leaves nothing running."""
    try:
        for pid in pids:
            wait_for(f"service {pid} to exit", lambda pid=pid: not alive(pid), within, every=0.2)
    finally:
        for pid in filter(alive, pids):
            os.kill(pid, signal.SIGKILL)


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM], ids=["ctrl-c", "sigterm"])
def test_ctrl_c_or_sigterm_stops_every_service(signum: int, tmp_path: Path):
    """Ctrl-C, and the SIGTERM of a ``kill`` or a batch scheduler, stop the whole run.

    SIGTERM goes to the launcher alone (Ctrl-C reaches the terminal's whole process
    group), so it is the launcher that must stop its services.
    """
    run_dir = tmp_path / "runs" / "interrupted"
    process, pids = running_with_one_actor(run_dir, tmp_path)
    process.send_signal(signum)
    process.communicate(timeout=150)  # every service saves and exits; slow on a loaded machine
    assert_all_exit(pids, within=20)
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["status"] == "interrupted"


def test_the_learner_gets_half_the_cores_and_every_other_service_one_thread(tmp_path: Path):
    """Without ``$EARLY_TORCH_THREADS`` each service starts with the launcher's rule,
    read back from the running processes' environments (on two cores: one each)."""
    env = child_env(tmp_path)
    del env["EARLY_TORCH_THREADS"]
    run_dir = tmp_path / "runs" / "threads"
    process, pids = running_with_one_actor(run_dir, tmp_path, env)
    try:
        threads = {
            s["role"]: environment_of(s["pid"]).get("EARLY_TORCH_THREADS")
            for s in services(run_dir)
        }
    finally:
        process.send_signal(signal.SIGTERM)
        process.communicate(timeout=150)
        assert_all_exit(pids, within=20)
    learner = str(max(1, usable_cores() // 2))
    assert threads == {"learner": learner, "broker": "1", "demonstrator": "1", "actor": "1"}


def environment_of(pid: int) -> dict[str, str]:
    """A running process's environment, as the kernel holds it: NUL-separated NAME=value."""
    entries = Path(f"/proc/{pid}/environ").read_bytes().decode().split("\0")
    return dict(entry.split("=", 1) for entry in entries if "=" in entry)


def test_services_stop_when_their_launcher_is_killed(tmp_path: Path):
    """A SIGKILL (or the OOM killer) gives the launcher no chance to stop its services:
    they notice it is gone and stop themselves, the learner with its summary."""
    run_dir = tmp_path / "runs" / "orphaned"
    process, pids = running_with_one_actor(run_dir, tmp_path)
    process.send_signal(signal.SIGKILL)
    process.communicate(timeout=30)
    assert_all_exit(pids, within=60)
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["status"] == "interrupted"


def test_ray_actors_are_restarted_when_killed(tmp_path: Path):
    run_dir = tmp_path / "runs" / "ray"
    process = start_training(run_dir, tmp_path, "--actors", "1", "--ray")
    hosted = wait_for(
        "the Ray actor",
        lambda: [s for s in services(run_dir) if s.get("ray") and s["role"] == "actor"],
        300,  # a loaded 2-core machine takes minutes to start Ray and its workers
        every=0.2,
    )
    wait_for(
        "the Ray actor to send steps", lambda: learner_env_steps(run_dir) >= 200, 120, every=0.2
    )
    os.kill(hosted[0]["pid"], signal.SIGKILL)  # Ray restarts it; the run goes on
    # services.json follows: the new process, its new metrics port, one restart.
    again = wait_for(
        "the restarted Ray actor listed",
        lambda: [
            s
            for s in services(run_dir)
            if s["name"] == hosted[0]["name"] and s["pid"] != hosted[0]["pid"]
        ],
        300,
        every=0.2,
    )[0]
    assert again["restarts"] == 1 and again["metrics_url"] != hosted[0]["metrics_url"]
    with urllib.request.urlopen(again["metrics_url"], timeout=10) as page:
        assert b"early_actor_env_steps_total" in page.read()
    finish(process, timeout=300)
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["status"] == "completed" and summary["env_steps"] >= 1500
    assert summary["restarts"][hosted[0]["name"]] == 1


def test_ray_workers_get_the_threads_the_user_exported(monkeypatch: pytest.MonkeyPatch):
    """A local Ray's workers start with the local actors' rule: one torch thread, or the
    user's ``$EARLY_TORCH_THREADS``."""
    import ray

    from services.ray_pool import RayPool

    @ray.remote(num_cpus=0)
    def exported() -> str | None:
        return os.environ.get("EARLY_TORCH_THREADS")

    for chosen, expected in ((None, "1"), ("2", "2")):
        if chosen is None:
            monkeypatch.delenv("EARLY_TORCH_THREADS", raising=False)
        else:
            monkeypatch.setenv("EARLY_TORCH_THREADS", chosen)
        pool = RayPool()
        try:
            assert ray.get(exported.remote(), timeout=180) == expected
        finally:
            pool.shutdown()
