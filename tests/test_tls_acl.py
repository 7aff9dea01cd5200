"""Mutual TLS and the per-role access control of deploy/zenoh-router-tls.json5 hold.

A test CA and one certificate per role come from deploy/tls/make-test-certs.sh; the
shipped router and client configs are used as they are, with only the certificate
directory and the router's port changed. The router is deploy/router.py (a zenoh
session in router mode) in its own process; the clients are real zenoh sessions and,
for one role, a real service started by its command.
"""

from __future__ import annotations

import json
import shutil
import signal
import ssl
import subprocess
import sys
import threading
import time
import urllib.request
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
import zenoh

from early.config import TrainConfig
from services.bus import Keys, free_port, open_session
from services.service import ServiceOptions
from services.teaching.server import masked
from support import child_env, wait_for

ROOT = Path(__file__).resolve().parents[1]
DEPLOY = ROOT / "deploy"
SHIPPED_CERTS = "/etc/early/tls"
RUN = "tls-test"
KEYS = Keys(RUN)
ROLES = ("learner", "broker", "actor", "demonstrator", "station", "observer")

# Who may publish what: the access control the router must enforce, written out here.
PUBLISHES = {
    "learner": {KEYS.weights, KEYS.credit("a0"), KEYS.status, KEYS.demo_ack, KEYS.task_load_ack},
    "broker": {KEYS.demo_request("rrt-0"), KEYS.broker_status},
    "actor": {KEYS.transitions, KEYS.episodes},
    "demonstrator": {KEYS.demo_answer, KEYS.demo_return},
    "station": {KEYS.demo_answer, KEYS.demo_return, KEYS.task_load},
    "observer": set(),
}
EVERY_KEY = sorted(set().union(*PUBLISHES.values()))


def make_certs(out: Path) -> Path:
    script = DEPLOY / "tls" / "make-test-certs.sh"
    done = subprocess.run([str(script), str(out)], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    return out


@dataclass
class Site:
    """A TLS router on loopback and the client config of each role, pointed at it."""

    endpoint: str
    certs: Path
    configs: dict[str, Path]
    router_log: Path

    def bus(self, role: str) -> zenoh.Session:
        options = ServiceOptions(run=RUN, connect=[self.endpoint], zenoh_config=self.configs[role])
        return open_session(options.bus_config())


def with_certs(shipped: Path, certs: Path, out: Path) -> Path:
    """The shipped config ``shipped`` with its certificates in ``certs``."""
    out.write_text(shipped.read_text().replace(SHIPPED_CERTS, str(certs)))
    return out


@pytest.fixture(scope="module")
def site(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Site]:
    tmp = tmp_path_factory.mktemp("tls")
    certs = make_certs(tmp / "certs")
    router_config = with_certs(DEPLOY / "zenoh-router-tls.json5", certs, tmp / "router.json5")
    clients = DEPLOY / "zenoh-client-tls"
    configs = {
        role: with_certs(clients / f"{role}.json5", certs, tmp / f"{role}.json5") for role in ROLES
    }
    endpoint = f"tls/127.0.0.1:{free_port()}"
    log = tmp / "router.log"
    command = [sys.executable, str(DEPLOY / "router.py"), "--config", str(router_config)]
    command += ["--listen", endpoint]
    with log.open("wb") as out:
        router = subprocess.Popen(command, stdout=out, stderr=out, cwd=ROOT)
    try:
        wait_for("the router", lambda: "up" in log.read_text(), 30, alive={"router": router})
        yield Site(endpoint, certs, configs, log)
    finally:
        router.send_signal(signal.SIGTERM)
        router.wait(timeout=20)


class Heard:
    """What a subscriber on every key of the run received: (key, payload) pairs."""

    def __init__(self) -> None:
        self.pairs: set[tuple[str, str]] = set()
        self._lock = threading.Lock()

    def __call__(self, sample: zenoh.Sample) -> None:
        with self._lock:
            self.pairs.add((str(sample.key_expr), sample.payload.to_bytes().decode()))

    def snapshot(self) -> set[tuple[str, str]]:
        with self._lock:
            return set(self.pairs)


def test_each_role_publishes_its_own_keys_and_is_refused_every_other(site: Site):
    observer = site.bus("observer")
    heard = Heard()
    subscriber = observer.declare_subscriber(f"{KEYS.root}/**", heard)
    sessions = {role: site.bus(role) for role in ROLES}
    try:
        time.sleep(1.0)  # the subscriber's declaration reaches the router first
        for role, session in sessions.items():
            for key in EVERY_KEY:
                session.put(key, role.encode())
        expected = {(key, role) for role, keys in PUBLISHES.items() for key in keys}
        wait_for("every allowed put", lambda: expected <= heard.snapshot(), 20)
        time.sleep(1.0)  # room for a refused put to arrive, if it were going to
        assert heard.snapshot() == expected  # an actor's weights, a station's requests: none
    finally:
        subscriber.undeclare()
        for session in [*sessions.values(), observer]:
            session.close()


def test_an_actor_publishing_weights_reaches_no_actor(site: Site):
    """The case that matters most: a compromised actor cannot hand the others a policy."""
    listener, rogue, learner = site.bus("actor"), site.bus("actor"), site.bus("learner")
    heard = Heard()
    subscriber = listener.declare_subscriber(KEYS.weights, heard)
    try:
        time.sleep(1.0)
        rogue.put(KEYS.weights, b"rogue")
        learner.put(KEYS.weights, b"learner")
        wait_for("the learner's weights", lambda: heard.snapshot(), 20)
        time.sleep(1.0)
        assert heard.snapshot() == {(KEYS.weights, "learner")}
    finally:
        subscriber.undeclare()
        for session in (listener, rogue, learner):
            session.close()


def client_config(site: Site, tmp_path: Path, tls: dict[str, object]) -> zenoh.Config:
    path = tmp_path / "client.json5"
    path.write_text(json.dumps({"transport": {"link": {"tls": tls}}}))
    return (
        ServiceOptions(run=RUN, connect=[site.endpoint], zenoh_config=path).bus_config().to_zenoh()
    )


def test_a_client_without_a_certificate_of_the_ca_cannot_connect(site: Site, tmp_path: Path):
    ca = str(site.certs / "ca.crt")
    with pytest.raises(zenoh.ZError):
        zenoh.open(client_config(site, tmp_path, {"root_ca_certificate": ca}))
    stranger = make_certs(tmp_path / "other-ca")  # a certificate, but not from the site's CA
    with pytest.raises(zenoh.ZError):
        tls = {
            "root_ca_certificate": ca,
            "connect_certificate": str(stranger / "learner.crt"),
            "connect_private_key": str(stranger / "learner.key"),
            "enable_mtls": True,
        }
        zenoh.open(client_config(site, tmp_path, tls))
    # The same client with the site's learner certificate is let in: the refusals are the
    # certificates', not a broken config.
    tls["connect_certificate"] = str(site.certs / "learner.crt")
    tls["connect_private_key"] = str(site.certs / "learner.key")
    zenoh.open(client_config(site, tmp_path, tls)).close()


def test_the_commands_join_over_tls_and_the_station_serves_https(site: Site, tmp_path: Path):
    """An RRT* worker and a teaching station started by their commands with their roles'
    files reach the router; the station's page is HTTPS only, its token masked in its log."""
    config = tmp_path / "config.json"
    config.write_text(json.dumps(TrainConfig(task="nav-1").to_dict()))
    observer = site.bus("observer")
    port = free_port()
    token = "tls-test-token-0123456789abcdef"
    common = ["--run", RUN, "--config", str(config), "--connect", site.endpoint]
    oracle = ["oracle", "--kind", "rrt", "--worker-id", "rrt-0", *common]
    oracle += ["--zenoh-config", str(site.configs["demonstrator"])]
    station = ["oracle", "--kind", "human", "--worker-id", "human-0", *common]
    station += ["--zenoh-config", str(site.configs["station"]), "--port", str(port)]
    station += ["--tls-cert", str(site.certs / "router.crt")]
    station += ["--tls-key", str(site.certs / "router.key")]
    commands = {"oracle": oracle, "station": station}
    env = child_env(tmp_path) | {"EARLY_TEACHING_TOKEN": token}
    processes: dict[str, subprocess.Popen[bytes]] = {}
    logs = {name: tmp_path / f"{name}.log" for name in commands}
    for name, args in commands.items():
        with logs[name].open("wb") as out:
            processes[name] = subprocess.Popen(
                [sys.executable, "-m", "services", *args], cwd=ROOT, stdout=out, stderr=out, env=env
            )

    def on_bus() -> set[str]:
        replies = observer.liveliness().get(KEYS.alive_any(), timeout=1.0)
        return {str(r.ok.key_expr).rsplit("/", 1)[1] for r in replies if r.ok is not None}

    def tails() -> str:
        return "\n".join(f"{n}: {p.read_text()[-1500:]}" for n, p in logs.items() if p.exists())

    trusted = ssl.create_default_context(cafile=str(site.certs / "ca.crt"))

    def page(scheme: str) -> Callable[[], int | None]:
        def status() -> int | None:
            url = f"{scheme}://127.0.0.1:{port}/?token={token}"
            try:
                with urllib.request.urlopen(url, timeout=3, context=trusted) as answer:
                    return answer.status
            except OSError:
                return None

        return status

    try:
        wait_for(
            "both on the bus",
            lambda: on_bus() >= {"rrt-0", "human-0"},
            180,
            alive=processes,
            log=tails,
        )
        assert wait_for("the page over HTTPS", page("https"), 60, log=tails) == 200
        assert page("http")() is None  # no plain HTTP beside it
    finally:
        for process in processes.values():
            process.send_signal(signal.SIGTERM)
        for process in processes.values():
            try:
                process.wait(timeout=30)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait()
        observer.close()
    printed = logs["station"].read_text()
    assert token not in printed and f"https://127.0.0.1:{port}/?token={masked(token)}" in printed


def test_the_certificate_script_refuses_to_run_without_a_directory():
    script = DEPLOY / "tls" / "make-test-certs.sh"
    done = subprocess.run([str(script)], capture_output=True, text=True, timeout=10)
    assert done.returncode == 2 and "usage" in done.stderr


@pytest.fixture(autouse=True, scope="module")
def _openssl() -> None:
    if shutil.which("openssl") is None:
        pytest.fail("openssl is not installed (scripts/test.sh installs Debian's openssl)")
