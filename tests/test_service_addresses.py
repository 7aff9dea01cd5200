"""Every command hands its endpoints, its zenoh config file and its metrics address to zenoh.

Real processes and real zenoh sessions on loopback, on free ports. For each service the
test's own peer (the "hub") listens on one port and the command is started with::

    --connect <hub> --listen <its own port> --zenoh-config <file> --metrics-host 127.0.0.2

where the file names a session id and a dead connect endpoint. The hub seeing the
service's liveliness token shows ``--connect`` reached zenoh and won over the file's
endpoint; a client of the service's own port finding the file's id there shows both
``--listen`` and the file reached it; the metrics page answering on 127.0.0.2 shows
``--metrics-host`` did.
"""

from __future__ import annotations

import json
import secrets
import signal
import subprocess
import sys
import urllib.request
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh

from early.config import TrainConfig
from services.bus import BusConfig, Keys, free_port, loopback_endpoint, open_session
from services.launcher import EmbeddedOptions, reachable_at
from support import child_env, wait_for

ROOT = Path(__file__).resolve().parents[1]
METRICS_HOST = "127.0.0.2"  # loopback, but not the default 127.0.0.1
RUN = "addr-test"


@pytest.fixture
def hub() -> Iterator[tuple[str, zenoh.Session]]:
    endpoint = loopback_endpoint()
    session = open_session(BusConfig.hub(endpoint))
    yield endpoint, session
    session.close()


@pytest.fixture
def config_json(tmp_path: Path) -> Path:
    path = tmp_path / "config.json"
    path.write_text(json.dumps(TrainConfig(task="nav-1").to_dict()))
    return path


def zenoh_file(path: Path, connect: list[str], zid: str | None = None) -> Path:
    """A zenoh JSON5 config with these connect endpoints and, if given, a session id."""
    settings: dict[str, object] = {"connect": {"endpoints": connect}}
    if zid is not None:
        settings["id"] = zid
    path.write_text(json.dumps(settings))
    return path


def tokens(session: zenoh.Session, keys: Keys) -> list[str]:
    replies = session.liveliness().get(keys.alive_any(), timeout=1.0)
    return [str(r.ok.key_expr) for r in replies if r.ok is not None]


def peers_at(endpoint: str) -> list[str]:
    """The ids of the peers a fresh client of ``endpoint`` finds there ([] if none listens)."""
    try:
        session = open_session(BusConfig.spoke(endpoint))
    except zenoh.ZError:
        return []
    try:
        return [str(zid) for zid in session.info.peers_zid()]
    finally:
        session.close()


def metrics_answer(port: int) -> bool:
    try:
        with urllib.request.urlopen(f"http://{METRICS_HOST}:{port}/metrics", timeout=2) as page:
            return page.status == 200
    except OSError:
        return False


def stop(process: subprocess.Popen[bytes]) -> None:
    process.send_signal(signal.SIGTERM)
    try:
        process.wait(timeout=30)
    except subprocess.TimeoutExpired:
        process.kill()
        process.wait()


SERVICES = {
    "learner": ["learner", "--config", "{config}", "--run-dir", "{tmp}/run"],
    "broker": ["broker", "--config", "{config}", "--run-dir", "{tmp}/run"],
    "actor": ["actor", "--config", "{config}", "--actor-id", "a0"],
    "oracle": ["oracle", "--kind", "rrt", "--config", "{config}", "--worker-id", "rrt-0"],
    "station": ["oracle", "--kind", "human", "--config", "{config}", "--worker-id", "human-0"],
}


@pytest.mark.parametrize("service", list(SERVICES))
def test_a_service_takes_its_endpoints_zenoh_file_and_metrics_host(
    service: str, tmp_path: Path, hub: tuple[str, zenoh.Session], config_json: Path
):
    endpoint, session = hub
    own = loopback_endpoint()
    zid = "5e41" + secrets.token_hex(6)  # ids must be unique on a bus
    dead = loopback_endpoint()  # nothing listens: the file's endpoint must not be the one used
    file = zenoh_file(tmp_path / "zenoh.json5", [dead], zid)
    metrics_port = free_port(METRICS_HOST)
    args = [a.format(config=config_json, tmp=tmp_path) for a in SERVICES[service]]
    command = [sys.executable, "-m", "services", *args, "--run", RUN, "--connect", endpoint]
    command += ["--listen", own, "--zenoh-config", str(file)]
    command += ["--metrics-host", METRICS_HOST, "--metrics-port", str(metrics_port)]
    log = tmp_path / f"{service}.log"
    with log.open("wb") as out:
        process = subprocess.Popen(
            command, cwd=ROOT, stdout=out, stderr=out, env=child_env(tmp_path)
        )
    keys = Keys(RUN)
    try:
        alive = {service: process}
        wait_for("its token at the hub", lambda: tokens(session, keys), 120, alive=alive, log=log)
        assert wait_for("the file's id on its own port", lambda: zid in peers_at(own), 20, log=log)
        assert wait_for("metrics on 127.0.0.2", lambda: metrics_answer(metrics_port), 20, log=log)
    finally:
        stop(process)


def status_json(tmp_path: Path, *args: str) -> dict[str, object]:
    command = [sys.executable, "-m", "services", "status", "--run", RUN, "--json", *args]
    done = subprocess.run(
        command, cwd=ROOT, capture_output=True, text=True, env=child_env(tmp_path), timeout=120
    )
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout)


def test_status_reaches_the_bus_by_its_flag_or_by_its_zenoh_file_alone(
    tmp_path: Path, hub: tuple[str, zenoh.Session]
):
    endpoint, session = hub
    token = session.liveliness().declare_token(Keys(RUN).alive("learner", "0"))
    dead = zenoh_file(tmp_path / "dead.json5", [loopback_endpoint()])
    by_flag = status_json(tmp_path, "--connect", endpoint, "--zenoh-config", str(dead))
    live = zenoh_file(tmp_path / "live.json5", [endpoint])
    by_file = status_json(tmp_path, "--zenoh-config", str(live))
    token.undeclare()
    assert by_flag["on_bus"] == ["learner/0"]
    assert by_file["on_bus"] == ["learner/0"]
    assert by_file["hub"] == endpoint


def test_train_s_hub_listens_where_told_and_joins_the_router_its_file_names(
    tmp_path: Path, hub: tuple[str, zenoh.Session]
):
    endpoint, session = hub
    listen = loopback_endpoint()
    file = zenoh_file(tmp_path / "zenoh.json5", [endpoint])  # no id: every process reads it
    run_dir = tmp_path / "run"
    command = [sys.executable, "-m", "services", "train", "--task", "nav-1", "--steps", "20000"]
    command += ["--eval-every", "10000", "--actors", "1", "--run-dir", str(run_dir)]
    command += ["--listen", listen, "--zenoh-config", str(file)]
    command += ["--metrics-host", METRICS_HOST]
    log = tmp_path / "train.log"
    with log.open("wb") as out:
        process = subprocess.Popen(
            command, cwd=ROOT, stdout=out, stderr=out, env=child_env(tmp_path)
        )
    keys = Keys(run_dir.name)
    try:
        alive = {"train": process}

        def learner_seen() -> bool:
            return any("/alive/learner/" in key for key in tokens(session, keys))

        # Through the hub at --listen, which joined the test's hub by the file's endpoint.
        wait_for("the learner at the file's router", learner_seen, 180, alive=alive, log=log)
        listing = json.loads((run_dir / "services.json").read_text())
        assert listing["hub"] == listen
        for entry in listing["services"]:
            assert entry["metrics_url"].startswith(f"http://{METRICS_HOST}:")
            assert entry["command"][entry["command"].index("--zenoh-config") + 1] == str(file)
        port = int(listing["services"][0]["metrics_url"].rsplit(":", 1)[1].split("/")[0])
        assert metrics_answer(port)
    finally:
        interrupt(process)


def interrupt(process: subprocess.Popen[bytes]) -> None:
    """Ctrl-C, as a person stops ``early train``: it stops every service it started."""
    process.send_signal(signal.SIGINT)
    try:
        process.wait(timeout=60)
    except subprocess.TimeoutExpired:
        process.kill()
        process.wait()


def test_train_with_connect_alone_makes_every_service_a_client_of_that_router(
    tmp_path: Path, hub: tuple[str, zenoh.Session]
):
    """No hub of its own: the learner's token reaches the test's router directly, and
    the teaching station serves on --teach-host."""
    endpoint, session = hub
    run_dir, teach_port, token = tmp_path / "run", free_port(METRICS_HOST), "addr-test-token"
    command = [sys.executable, "-m", "services", "train", "--task", "nav-1", "--steps", "20000"]
    command += ["--eval-every", "10000", "--actors", "1", "--run-dir", str(run_dir)]
    command += ["--connect", endpoint, "--demonstrator", "human"]
    command += ["--teach-host", METRICS_HOST, "--teach-port", str(teach_port)]
    log = tmp_path / "train.log"
    env = child_env(tmp_path) | {"EARLY_TEACHING_TOKEN": token}
    with log.open("wb") as out:
        process = subprocess.Popen(command, cwd=ROOT, stdout=out, stderr=out, env=env)
    keys = Keys(run_dir.name)
    try:
        alive = {"train": process}

        def learner_seen() -> bool:
            return any("/alive/learner/" in key for key in tokens(session, keys))

        wait_for("the learner at the router", learner_seen, 180, alive=alive, log=log)
        assert json.loads((run_dir / "services.json").read_text())["hub"] == endpoint

        def page() -> bool:
            url = f"http://{METRICS_HOST}:{teach_port}/?token={token}"
            try:
                with urllib.request.urlopen(url, timeout=2) as answer:
                    return answer.status == 200
            except OSError:
                return False

        assert wait_for("the station on --teach-host", page, 120, alive=alive, log=log)
    finally:
        interrupt(process)


def test_the_bus_plan_hands_ray_workers_an_address_their_nodes_reach(tmp_path: Path):
    """On an existing cluster the Ray workers dial this node's address, never loopback;
    local services keep loopback, and a router given alone serves everyone."""
    cluster = EmbeddedOptions(ray=True, ray_address="198.18.0.1:6379")
    plan = cluster.bus(METRICS_HOST)  # this node's address, other than 127.0.0.1, to bind
    [endpoint] = plan.launcher.listen
    assert endpoint.startswith(f"tcp/{METRICS_HOST}:") and plan.local == plan.hosted == [endpoint]
    listening = EmbeddedOptions(ray=True, ray_address="x:6379", listen=["tls/0.0.0.0:7448"])
    plan = listening.bus("198.18.0.1")
    assert plan.local == ["tls/127.0.0.1:7448"] and plan.hosted == ["tls/198.18.0.1:7448"]
    router = EmbeddedOptions(ray=True, ray_address="x:6379", connect=["tls/198.18.0.9:7448"])
    plan = router.bus("198.18.0.1")
    assert plan.launcher.mode == "client" and plan.local == plan.hosted == router.connect
    plan = EmbeddedOptions(ray=True).bus()  # a local Ray: everything on loopback
    assert plan.hosted == plan.local and plan.local[0].startswith("tcp/127.0.0.1:")
    per_role = EmbeddedOptions(zenoh_config=str(tmp_path))
    assert per_role.zenoh_file("actor") == tmp_path / "actor.json5"
    assert per_role.bus().launcher.file == tmp_path / "observer.json5"
    assert cluster.hosted_metrics_host() == ""  # each node's own address, not loopback
    assert (
        EmbeddedOptions(ray_address="x:6379", metrics_host="10.0.0.1").hosted_metrics_host() == ""
    )
    assert EmbeddedOptions(ray_address="x:6379", metrics_host="0.0.0.0").hosted_metrics_host() == (
        "0.0.0.0"
    )
    assert EmbeddedOptions(ray=True).hosted_metrics_host() == "127.0.0.1"


def test_train_on_a_ray_cluster_puts_its_hub_where_the_ray_workers_reach_it(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
):
    """``early train --ray-address`` joins a running Ray (started here, on this machine):
    the hub listens on the node's address in the cluster, and the Ray-hosted actor and
    RRT* worker reach it there and serve their metrics at that address."""
    import ray

    for name, value in child_env(tmp_path).items():
        monkeypatch.setenv(name, value)  # the cluster's workers inherit this environment
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, configure_logging=False)
    try:
        node_ip = ray.util.get_node_ip_address()
        address = ray.get_runtime_context().gcs_address
        run_dir = tmp_path / "run"
        command = [sys.executable, "-m", "services", "train", "--task", "nav-1", "--steps", "400"]
        command += ["--eval-every", "200", "--eval-episodes", "5", "--actors", "1"]
        command += ["--run-dir", str(run_dir), "--ray-address", address]
        log = tmp_path / "train.log"
        with log.open("wb") as out:
            process = subprocess.Popen(command, cwd=ROOT, stdout=out, stderr=out)
        try:
            process.wait(timeout=600)
        finally:
            interrupt(process)
        assert process.returncode == 0, log.read_text()[-3000:]
    finally:
        ray.shutdown()
    listing = json.loads((run_dir / "services.json").read_text())
    assert listing["hub"].startswith(f"tcp/{node_ip}:")
    hosted = [entry for entry in listing["services"] if entry.get("ray")]
    assert sorted(entry["role"] for entry in hosted) == ["actor", "demonstrator"]
    for entry in hosted:
        assert entry["metrics_url"].startswith(f"http://{node_ip}:")
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["status"] == "completed" and summary["env_steps"] >= 400


@pytest.mark.parametrize(
    ("endpoint", "seen_from_another_host"),
    [
        ("tls/0.0.0.0:7448", "tls/198.18.0.9:7448"),
        ("tcp/[::]:7447", "tcp/198.18.0.9:7447"),
        ("tcp/198.18.0.1:7447", "tcp/198.18.0.1:7447"),  # a named address stays itself
        ("tcp/localhost:7447", "tcp/localhost:7447"),
    ],
)
def test_an_endpoint_on_every_interface_is_reached_at_the_hosts_address(
    endpoint: str, seen_from_another_host: str
):
    assert reachable_at(endpoint, "198.18.0.9") == seen_from_another_host
