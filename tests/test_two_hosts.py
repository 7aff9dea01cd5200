"""A run spread over two hosts, as bench/two_hosts.py sets them up: two network
namespaces joined by a veth pair, the router, learner, broker and Prometheus on A, a Ray
worker node on B with the actors and the RRT* worker, mutual TLS with the role ACL.

It needs root (``ip netns``) and takes minutes: marked slow, and skipped, saying so,
where it cannot make namespaces.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from support import child_env

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_a_run_over_two_hosts_completes_over_tls_and_refuses_forged_and_anonymous_clients(
    tmp_path: Path,
):
    if os.geteuid() != 0 or shutil.which("ip") is None:
        pytest.skip("two hosts need root and iproute2 (ip netns) to make network namespaces")
    if shutil.which("prometheus") is None:
        pytest.fail("prometheus is not installed (scripts/test.sh installs Debian's)")
    seen_file = tmp_path / "seen.json"
    command = [sys.executable, str(ROOT / "bench" / "two_hosts.py"), "--steps", "3000"]
    command += ["--out", str(tmp_path / "out"), "--json", str(seen_file)]
    env = child_env(tmp_path)
    del env["XDG_CACHE_HOME"]  # the expert level of nav-1's 1000 test starts, planned once
    done = subprocess.run(command, capture_output=True, text=True, timeout=3600, env=env, cwd=ROOT)
    assert seen_file.exists(), done.stdout[-3000:] + done.stderr[-3000:]
    seen = json.loads(seen_file.read_text())
    assert seen["problems"] == [], done.stdout
    assert seen["summary"]["status"] == "completed" and seen["summary"]["env_steps"] >= 3000
    assert seen["demos_stored"] == seen["summary"]["demos_used"] > 0
    assert {s["role"] for s in seen["ray_services"]} == {"actor", "demonstrator"}
    assert seen["probe"]["no_certificate_refused"] and seen["probe"]["forged"] == 0
    assert set(seen["grid_hosts"].values()) == {"host-b"}
    assert done.returncode == 0
