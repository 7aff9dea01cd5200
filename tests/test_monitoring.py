"""The shipped monitoring files work: deploy/prometheus.yml, its alert rules and the dashboard.

Debian's ``prometheus`` and ``promtool`` (installed by scripts/test.sh) check the
config and the rules, run the rules' unit tests, and scrape a live embedded run
configured by deploy/prometheus.yml itself, where every PromQL expression of
deploy/grafana/early-dashboard.json must return data.
"""

from __future__ import annotations

import json
import shutil
import signal
import socket
import subprocess
import sys
import urllib.parse
import urllib.request
from pathlib import Path

import pytest

from services.service import HubUnreachable, ServiceOptions, ServiceRuntime
from support import child_env, wait_for

DEPLOY = Path(__file__).resolve().parent.parent / "deploy"
DASHBOARD = DEPLOY / "grafana" / "early-dashboard.json"


def tool(name: str) -> str:
    path = shutil.which(name)
    if path is None:
        pytest.fail(f"{name} is not installed (scripts/test.sh installs Debian's prometheus)")
    return path


def promtool(*args: str, cwd: Path = DEPLOY) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [tool("promtool"), *args], cwd=cwd, capture_output=True, text=True, timeout=60
    )


def dashboard_expressions() -> list[str]:
    found: list[str] = []

    def walk(node: object) -> None:
        if isinstance(node, dict):
            if isinstance(node.get("expr"), str):
                found.append(node["expr"])
            for value in node.values():
                walk(value)
        elif isinstance(node, list):
            for value in node:
                walk(value)

    walk(json.loads(DASHBOARD.read_text())["panels"])
    return found


def test_the_shipped_config_and_rules_pass_promtool():
    config = promtool("check", "config", "prometheus.yml")
    assert config.returncode == 0, config.stdout + config.stderr
    rules = promtool("check", "rules", "prometheus-rules.yml")
    assert rules.returncode == 0, rules.stdout + rules.stderr
    assert "5 rules found" in rules.stdout


def test_every_alert_rule_fires_and_stays_quiet_as_its_unit_tests_say():
    result = promtool("test", "rules", "prometheus-rules.test.yml")
    assert result.returncode == 0, result.stdout + result.stderr
    tested = set()
    for line in (DEPLOY / "prometheus-rules.test.yml").read_text().splitlines():
        if "alertname:" in line:
            tested.add(line.split("alertname:")[1].strip())
    rules = [
        line.split("alert:")[1].strip()
        for line in (DEPLOY / "prometheus-rules.yml").read_text().splitlines()
        if line.strip().startswith("- alert:")
    ]
    assert rules and set(rules) <= tested, f"alerts without a unit test: {set(rules) - tested}"


def test_a_broken_rule_file_is_refused(tmp_path: Path):
    """promtool is sharp enough to fail: the checks above are not vacuous."""
    broken = tmp_path / "rules.yml"
    broken.write_text("groups:\n  - name: x\n    rules:\n      - alert: X\n        expr: rate(\n")
    assert promtool("check", "rules", str(broken), cwd=tmp_path).returncode != 0


def query(base: str, expression: str) -> list[dict]:
    url = f"{base}/api/v1/query?{urllib.parse.urlencode({'query': expression})}"
    try:
        data = json.loads(urllib.request.urlopen(url, timeout=5).read())
    except OSError:
        return []
    return data.get("data", {}).get("result", [])


def test_every_dashboard_query_returns_data_from_a_live_run(tmp_path: Path):
    # deploy/prometheus.yml finds runs in ../runs/.prometheus/ beside deploy/, so the
    # shipped files are laid out the same way here.
    deploy = tmp_path / "deploy"
    deploy.mkdir()
    for name in ("prometheus.yml", "prometheus-rules.yml"):
        shutil.copy(DEPLOY / name, deploy / name)
    port = free_port()
    prometheus = subprocess.Popen(
        [
            tool("prometheus"),
            f"--config.file={deploy / 'prometheus.yml'}",
            f"--storage.tsdb.path={tmp_path / 'tsdb'}",
            f"--web.listen-address=127.0.0.1:{port}",
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    base = f"http://127.0.0.1:{port}"
    run_dir = tmp_path / "runs" / "watched"
    command = [sys.executable, "-m", "services", "train", "--task", "nav-1", "--actors", "1"]
    command += ["--steps", "100000", "--eval-every", "500", "--eval-episodes", "20"]
    run = subprocess.Popen(
        [*command, "--run-dir", str(run_dir)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        env=child_env(tmp_path),
    )
    try:
        expressions = [e.replace("$run", "watched") for e in dashboard_expressions()]
        assert len(expressions) >= 14

        def empty() -> list[str]:
            return [e for e in expressions if not query(base, e)]

        wait_for(
            "every dashboard query to return data",
            lambda: not empty(),
            300,
            every=2.0,
            alive={"run": run, "prometheus": prometheus},
        )
        # Every service exports its process's CPU and memory.
        roles = {
            r["metric"]["role"] for r in query(base, 'process_resident_memory_bytes{run="watched"}')
        }
        assert roles == {"learner", "broker", "actor", "demonstrator"}
        # The rejection counter has a zero series per kind before anything was rejected.
        zero = query(base, 'early_rejected_messages_total{run="watched", role="learner"} == 0')
        assert zero, "the rejected-messages counter has no series until a rejection"
        rules = json.loads(urllib.request.urlopen(f"{base}/api/v1/rules", timeout=5).read())
        loaded = [rule["name"] for g in rules["data"]["groups"] for rule in g["rules"]]
        assert len(loaded) == 5
    finally:
        run.send_signal(signal.SIGTERM)
        try:
            run.wait(timeout=60)
        except subprocess.TimeoutExpired:
            run.kill()
        prometheus.terminate()
        prometheus.wait(timeout=20)


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def test_a_service_that_cannot_reach_its_hub_frees_its_metrics_port():
    metrics_port, hub_port = free_port(), free_port()
    options = ServiceOptions(
        run="unreachable",
        connect=[f"tcp/127.0.0.1:{hub_port}"],  # nothing listens there
        metrics_port=metrics_port,
        connect_timeout=0.5,
    )
    with pytest.raises(HubUnreachable), ServiceRuntime(options, role="actor", ident="a0"):
        pass
    with socket.socket() as probe:  # raises OSError if the HTTP server still holds it
        probe.bind(("127.0.0.1", metrics_port))
