"""Two hosts on one machine: a run spread over two Linux network namespaces.

Host A (``198.18.0.1``) runs the zenoh router of deploy/zenoh-router-tls.json5 (mutual
TLS, the role ACL, with a test CA from deploy/tls/make-test-certs.sh), a Ray head with
no CPUs of its own, Prometheus on deploy/prometheus.yml, and ``early train
--ray-address`` with each service on its role's client file, so the learner and the
broker run on A; host B (``198.18.0.2``, hostname ``host-b``) is a Ray worker node, where
Ray places the actors and the RRT* worker. A veth pair joins the two; nothing listens
outside them. While the run runs, a client on B with the actor's certificate publishes
weights and a client without a certificate tries to connect. After it, ``early
experiment --ray-address`` trains a small grid on the same cluster. Needs root (``ip
netns``) and Debian's ``prometheus``::

    sudo .venv/bin/python bench/two_hosts.py --steps 3000 --json two_hosts.json

It prints what it saw: where each service ran, the run's steps, demos asked, stored
and used, what Prometheus on A scraped from B, the forged weights sent and heard, the
certificate-less client's fate, and the hosts of the grid's runs; and exits 1 unless
the run completed with its demos stored, Prometheus scraped B's services, both clients
were refused and every grid run ran on B.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import shutil
import signal
import sqlite3
import subprocess
import sys
import tempfile
import threading
import time
import urllib.parse
import urllib.request
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

ROOT = Path(__file__).resolve().parents[1]
DEPLOY = ROOT / "deploy"
HOST_A, HOST_B = "198.18.0.1", "198.18.0.2"  # 198.18.0.0/15 is for benchmarking networks
ROUTER = f"tls/{HOST_A}:7448"
RAY_HEAD = f"{HOST_A}:6379"
PROMETHEUS = f"http://{HOST_A}:9090"
SHIPPED_CERTS = "/etc/early/tls"
CLIENT_ROLES = ("learner", "broker", "actor", "demonstrator", "station", "observer")
RUN = "two-hosts"
FORGED = b"forged-weights"
T = TypeVar("T")


@dataclass
class Network:
    """Two network namespaces joined by a veth pair, and the processes started in them."""

    a: str
    b: str
    logs: Path
    processes: list[subprocess.Popen[bytes]] = field(default_factory=list)

    @classmethod
    def create(cls, logs: Path) -> Network:
        suffix = str(os.getpid())
        net = cls(f"early-a-{suffix}", f"early-b-{suffix}", logs)
        veth_a, veth_b = f"ea{suffix}", f"eb{suffix}"
        _ip("netns", "add", net.a)
        _ip("netns", "add", net.b)
        _ip("link", "add", veth_a, "type", "veth", "peer", "name", veth_b)
        for ns, veth, address in ((net.a, veth_a, HOST_A), (net.b, veth_b, HOST_B)):
            _ip("link", "set", veth, "netns", ns)
            _ip("-n", ns, "addr", "add", f"{address}/30", "dev", veth)
            _ip("-n", ns, "link", "set", "lo", "up")
            _ip("-n", ns, "link", "set", veth, "up")
        return net

    def start(
        self, ns: str, name: str, command: list[str], env: dict[str, str], hostname: str = ""
    ) -> subprocess.Popen[bytes]:
        """``command`` in namespace ``ns`` (its own hostname if given), output in logs/."""
        prefix = ["ip", "netns", "exec", ns]
        if hostname:  # a UTS namespace of its own, so the processes' host is host-b
            prefix += ["unshare", "--uts", "sh", "-c", f'hostname {hostname} && exec "$@"', "-"]
        with (self.logs / f"{name}.log").open("ab") as log:
            process = subprocess.Popen(
                [*prefix, *command], stdout=log, stderr=subprocess.STDOUT, env=env, cwd=ROOT
            )
        self.processes.append(process)
        return process

    def run(
        self,
        ns: str,
        name: str,
        command: list[str],
        env: dict[str, str],
        timeout: float,
        hostname: str = "",
    ) -> str:
        """``command`` in ``ns`` to its end; its output (also in logs/)."""
        process = self.start(ns, name, command, env, hostname)
        process.wait(timeout=timeout)
        output = (self.logs / f"{name}.log").read_text()
        if process.returncode != 0:
            raise RuntimeError(f"{name} exited with {process.returncode}: {output[-2000:]}")
        return output

    def start_ray(
        self, ns: str, command: list[str], env: dict[str, str], hostname: str = ""
    ) -> int:
        """``ray start`` in ``ns``, tried again from nothing while it times out; the tries.

        Ray gives a node 30 s to register, which a loaded 2-core machine can miss. Only
        Ray runs in ``ns`` by then, so every process there is the failed try's.
        """
        for attempt in range(1, 4):
            try:
                self.run(ns, f"ray-{ns}", command, env, timeout=600, hostname=hostname)
                return attempt
            except RuntimeError:
                if attempt == 3:
                    raise
                self.stop_all((ns,))
        raise AssertionError("unreachable")

    def stop_all(self, namespaces: tuple[str, ...]) -> None:
        """Every process in ``namespaces`` stopped, Ray's daemons with the rest."""
        for sig, pause in ((signal.SIGTERM, 5.0), (signal.SIGKILL, 1.0)):
            for ns in namespaces:
                for pid in _ip_out("netns", "pids", ns).split():
                    with contextlib.suppress(ProcessLookupError):
                        os.kill(int(pid), sig)
            time.sleep(pause)

    def remove(self) -> None:
        """Every process in either namespace stopped, then both namespaces gone."""
        self.stop_all((self.b, self.a))
        for process in self.processes:
            if process.poll() is None:
                process.kill()
            process.wait()
        for ns in (self.a, self.b):
            _ip("netns", "del", ns)


def _ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True, timeout=30)


def _ip_out(*args: str) -> str:
    done = subprocess.run(["ip", *args], capture_output=True, text=True, timeout=30)
    return done.stdout


def wait_for(what: str, check: Callable[[], T | None], timeout: float, every: float = 1.0) -> T:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if result := check():
            return result
        time.sleep(every)
    raise TimeoutError(f"no {what} within {timeout:.0f} s")


def tls_files(out: Path) -> tuple[Path, Path]:
    """The test CA and certificates, the router's config and a directory of client files:
    the shipped ones with only the certificate directory changed."""
    certs = out / "certs"
    script = DEPLOY / "tls" / "make-test-certs.sh"
    subprocess.run([str(script), str(certs), HOST_A], check=True, capture_output=True, timeout=60)
    router = out / "router.json5"
    router.write_text(
        (DEPLOY / "zenoh-router-tls.json5").read_text().replace(SHIPPED_CERTS, str(certs))
    )
    clients = out / "clients"
    clients.mkdir()
    for role in CLIENT_ROLES:
        shipped = (DEPLOY / "zenoh-client-tls" / f"{role}.json5").read_text()
        (clients / f"{role}.json5").write_text(shipped.replace(SHIPPED_CERTS, str(certs)))
    return router, clients


def prometheus_files(out: Path) -> Path:
    """deploy/prometheus.yml and its rules, laid out beside runs/ as the file expects."""
    deploy = out / "deploy"
    deploy.mkdir()
    for name in ("prometheus.yml", "prometheus-rules.yml"):
        shutil.copy(DEPLOY / name, deploy / name)
    return deploy / "prometheus.yml"


def query(net: Network, env: dict[str, str], expression: str) -> list[dict[str, Any]]:
    """A PromQL query to Prometheus on A, asked from A."""
    command = [sys.executable, str(Path(__file__)), "query", expression]
    done = subprocess.run(
        ["ip", "netns", "exec", net.a, *command],
        capture_output=True,
        text=True,
        env=env,
        timeout=60,
    )
    return json.loads(done.stdout) if done.returncode == 0 else []


def by_instance(results: list[dict[str, Any]]) -> dict[str, float]:
    return {
        r["metric"].get("service", r["metric"]["instance"]): float(r["value"][1]) for r in results
    }


def ask_prometheus(expression: str) -> list[dict[str, Any]]:
    url = f"{PROMETHEUS}/api/v1/query?{urllib.parse.urlencode({'query': expression})}"
    with urllib.request.urlopen(url, timeout=10) as answer:
        return json.loads(answer.read())["data"]["result"]


def probe(clients: Path, certs: Path) -> dict[str, Any]:
    """From B: forged weights under the actor's certificate, and a client without one."""
    import zenoh

    from services.bus import Keys
    from services.service import ServiceOptions

    keys = Keys(RUN)

    def bus(file: Path) -> zenoh.Session:
        options = ServiceOptions(run=RUN, connect=[ROUTER], zenoh_config=file)
        return zenoh.open(options.bus_config().to_zenoh())

    no_certificate = clients.parent / "no-certificate.json5"
    tls = {"root_ca_certificate": str(certs / "ca.crt")}
    no_certificate.write_text(json.dumps({"transport": {"link": {"tls": tls}}}))
    try:
        bus(no_certificate).close()
        refused = False
    except zenoh.ZError:
        refused = True
    heard = {"forged": 0, "genuine": 0}
    lock = threading.Lock()

    def on_weights(sample: zenoh.Sample) -> None:
        with lock:
            heard["forged" if sample.payload.to_bytes() == FORGED else "genuine"] += 1

    observer, rogue = bus(clients / "observer.json5"), bus(clients / "actor.json5")
    subscriber = observer.declare_subscriber(keys.weights, on_weights)
    time.sleep(2.0)  # the subscription reaches the router first
    sent = 50
    for _ in range(sent):
        rogue.put(keys.weights, FORGED)
        time.sleep(0.02)
    time.sleep(3.0)  # room for a forged put to arrive, if it were going to
    subscriber.undeclare()
    rogue.close()
    observer.close()
    return {"no_certificate_refused": refused, "forged_sent": sent, **heard}


def two_hosts(out: Path, steps: int, grid_steps: int) -> dict[str, Any]:
    """Set up both hosts, run everything, and say what was seen."""
    logs = out / "logs"
    logs.mkdir(parents=True)
    router_config, clients = tls_files(out)
    prometheus_config = prometheus_files(out)
    bin_dir = Path(sys.executable).parent
    env = {
        **os.environ,
        "PYTHONUNBUFFERED": "1",
        "EARLY_TORCH_THREADS": "1",
        "RAY_USAGE_STATS_ENABLED": "0",
    }
    seen: dict[str, Any] = {"hosts": {"A": HOST_A, "B": HOST_B}}
    # Short: Ray's sockets live in its temp dir, and a socket's path has at most 107 bytes.
    ray_dirs = Path(tempfile.mkdtemp(prefix="early-ray-"))
    net = Network.create(logs)
    try:
        ray = str(bin_dir / "ray")
        started = time.monotonic()
        # No CPUs on A: Ray places every actor, RRT* worker and grid run on B.
        head = [ray, "start", "--head", f"--node-ip-address={HOST_A}", "--port=6379"]
        head += ["--num-cpus=0", f"--temp-dir={ray_dirs}/a", "--include-dashboard=false"]
        seen["ray_start_tries"] = [net.start_ray(net.a, head, env)]
        worker = [ray, "start", f"--address={RAY_HEAD}", f"--node-ip-address={HOST_B}"]
        worker += ["--num-cpus=2", f"--temp-dir={ray_dirs}/b"]
        seen["ray_start_tries"].append(net.start_ray(net.b, worker, env, hostname="host-b"))
        router = [sys.executable, str(DEPLOY / "router.py"), "--config", str(router_config)]
        net.start(net.a, "router", [*router, "--listen", ROUTER], env)
        tsdb = out / "tsdb"
        net.start(
            net.a,
            "prometheus",
            [
                shutil.which("prometheus") or "prometheus",
                f"--config.file={prometheus_config}",
                f"--storage.tsdb.path={tsdb}",
                f"--web.listen-address={HOST_A}:9090",
            ],
            env,
        )
        seen["ray_up_seconds"] = round(time.monotonic() - started)
        run_dir = out / "runs" / RUN
        train = [
            sys.executable,
            "-m",
            "services",
            "train",
            "--task",
            "nav-1",
            "--steps",
            str(steps),
        ]
        train += ["--actors", "2", "--oracle-workers", "1", "--run-dir", str(run_dir)]
        # A short history fills within the first episodes, so a run this short asks for demos.
        train += ["--history", "3"]
        train += ["--ray-address", RAY_HEAD, "--connect", ROUTER, "--zenoh-config", str(clients)]
        train += ["--metrics-host", HOST_A]
        started = time.monotonic()
        run = net.start(net.a, "train", train, env)

        def hosted() -> list[dict[str, Any]] | None:
            try:
                listing = json.loads((run_dir / "services.json").read_text())
            except (OSError, ValueError):
                return None
            return [s for s in listing["services"] if s.get("ray")] or None

        seen["ray_services"] = wait_for("Ray-hosted services", hosted, 600)
        wait_for("steps on B", lambda: _scraped_steps(net, env), 300, every=2.0)
        seen["probe"] = json.loads(
            net.run(
                net.b, "probe", [sys.executable, str(Path(__file__)), "probe", str(out)], env, 120
            )
            .strip()
            .splitlines()[-1]
        )
        run.wait(timeout=3600)
        seen["train_exit"] = run.returncode
        seen["train_seconds"] = round(time.monotonic() - started)
        seen["ray_services"] = hosted()  # as the run ended: restarted ones on their new ports
        summary = json.loads((run_dir / "summary.json").read_text())
        seen["summary"] = {k: summary.get(k) for k in ("status", "env_steps", "demos_used")}
        with sqlite3.connect(run_dir / "demos.sqlite") as db:
            seen["demos_stored"] = db.execute("SELECT COUNT(*) FROM demos").fetchone()[0]
        seen["queries_asked"] = max(0, len((run_dir / "queries.csv").read_text().splitlines()) - 1)
        window = f"[{int(time.monotonic() - started) + 60}s]"
        seen["scraped"] = {
            "up": by_instance(query(net, env, f'max_over_time(up{{run="{RUN}"}}{window})')),
            "actor_env_steps": by_instance(
                query(net, env, f"max_over_time(early_actor_env_steps_total{window})")
            ),
            "oracle_demos_sent": by_instance(
                query(net, env, f"max_over_time(early_oracle_demos_sent_total{window})")
            ),
            "rejected_messages": sum(
                by_instance(
                    query(net, env, f"max_over_time(early_rejected_messages_total{window})")
                ).values()
            ),
        }
        seen["instances"] = {
            r["metric"]["service"]: r["metric"]["instance"]
            for r in query(net, env, f'max_over_time(up{{run="{RUN}"}}{window})')
        }
        grid = out / "grid"
        experiment = [sys.executable, "-m", "services", "experiment", "--out", str(grid)]
        experiment += ["--tasks", "nav-1", "--methods", "sac", "--seeds", "0,1", "--jobs", "2"]
        experiment += ["--steps", str(grid_steps), "--eval-every", str(grid_steps)]
        experiment += ["--eval-episodes", "5", "--ray-address", RAY_HEAD]
        started = time.monotonic()
        seen["grid_exit"] = net.start(net.a, "experiment", experiment, env).wait(timeout=3600)
        seen["grid_seconds"] = round(time.monotonic() - started)
        seen["grid_hosts"] = {
            path.parent.name: json.loads(path.read_text())["provenance"]["host"]
            for path in sorted((grid / "runs").glob("*/config.json"))
        }
    finally:
        net.remove()
        shutil.rmtree(ray_dirs, ignore_errors=True)
    return seen


def _scraped_steps(net: Network, env: dict[str, str]) -> bool:
    steps = by_instance(query(net, env, "early_actor_env_steps_total"))
    return bool(steps) and max(steps.values()) > 0


def verdict(seen: dict[str, Any]) -> list[str]:
    """What fell short of the run's promise; empty when it all held."""
    problems = []
    if seen.get("train_exit") != 0 or seen["summary"]["status"] != "completed":
        problems.append(f"the run did not complete: {seen.get('summary')}")
    if not 0 < seen.get("demos_stored", 0) == seen["summary"]["demos_used"]:
        problems.append("demos stored and used differ, or none")
    on_b = {
        s["name"] for s in seen["ray_services"] if s["metrics_url"].startswith(f"http://{HOST_B}:")
    }
    if on_b != {s["name"] for s in seen["ray_services"]} or len(on_b) != 3:
        problems.append(f"not every Ray-hosted service ran on B: {seen['ray_services']}")
    scraped_b = {name for name, where in seen["instances"].items() if where.startswith(HOST_B)}
    if scraped_b != on_b or not all(seen["scraped"]["up"].get(n) == 1 for n in on_b):
        problems.append(f"Prometheus on A did not scrape every service on B: {seen['instances']}")
    if not seen["scraped"]["actor_env_steps"]:
        problems.append("no actor's steps scraped")
    probe_seen = seen["probe"]
    if not probe_seen["no_certificate_refused"]:
        problems.append("a client without a certificate was let in")
    if probe_seen["forged"] != 0 or probe_seen["genuine"] == 0:
        problems.append(f"forged weights heard, or no genuine ones: {probe_seen}")
    if seen["scraped"]["rejected_messages"] != 0:
        problems.append("a service rejected a message: something forged reached it")
    if seen.get("grid_exit") != 0 or set(seen["grid_hosts"].values()) != {"host-b"}:
        problems.append(f"the grid did not run on B: {seen.get('grid_hosts')}")
    return problems


def report(seen: dict[str, Any]) -> str:
    lines = [f"Ray up on A and B in {seen['ray_up_seconds']} s"]
    for s in seen["ray_services"]:
        lines.append(f"  {s['name']} ({s['role']}) under Ray, metrics {s['metrics_url']}")
    summary = seen["summary"]
    lines.append(
        f"run: {summary['status']}, {summary['env_steps']} env steps in {seen['train_seconds']} s, "
        f"{seen['queries_asked']} demos asked, {seen['demos_stored']} stored, "
        f"{summary['demos_used']} used"
    )
    scraped = seen["scraped"]
    targets = ", ".join(f"{n} {w}" for n, w in sorted(seen["instances"].items()))
    lines.append(f"Prometheus on A scraped: {targets}")
    steps = ", ".join(f"{n} {v:.0f}" for n, v in sorted(scraped["actor_env_steps"].items()))
    demos = ", ".join(f"{n} {v:.0f}" for n, v in sorted(scraped["oracle_demos_sent"].items()))
    lines.append(
        f"  actor steps {steps}; demos sent {demos}; rejected {scraped['rejected_messages']:.0f}"
    )
    p = seen["probe"]
    lines.append(
        f"actor's certificate: {p['forged_sent']} forged weights sent, {p['forged']} heard "
        f"({p['genuine']} genuine heard meanwhile); no certificate: "
        + ("refused" if p["no_certificate_refused"] else "LET IN")
    )
    hosts = ", ".join(f"{n} on {h}" for n, h in seen["grid_hosts"].items())
    lines.append(f"grid (exit {seen['grid_exit']}, {seen['grid_seconds']} s): {hosts}")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command")
    sub.add_parser("query").add_argument("expression")  # run in A by the bench itself
    sub.add_parser("probe").add_argument("out", type=Path)  # run in B by the bench itself
    parser.add_argument("--steps", type=int, default=3000, help="env steps of the run")
    parser.add_argument("--grid-steps", type=int, default=300, help="env steps of each grid run")
    parser.add_argument("--out", type=Path, help="where to keep everything (default: a temp dir)")
    parser.add_argument("--json", type=Path, help="write what was seen here as JSON")
    args = parser.parse_args()
    if args.command == "query":
        print(json.dumps(ask_prometheus(args.expression)))
        return
    if args.command == "probe":
        print(json.dumps(probe(args.out / "clients", args.out / "certs")))
        return
    if os.geteuid() != 0 or shutil.which("ip") is None:
        sys.exit("needs root and iproute2 (ip netns)")
    out = args.out or Path(tempfile.mkdtemp(prefix="early-two-hosts-"))
    seen = two_hosts(out, args.steps, args.grid_steps)
    seen["problems"] = verdict(seen)
    print(report(seen))
    for problem in seen["problems"]:
        print(f"FAILED: {problem}")
    if args.json is not None:
        args.json.write_text(json.dumps(seen, indent=2) + "\n")
    print(f"logs and run directories: {out}")
    sys.exit(1 if seen["problems"] else 0)


if __name__ == "__main__":
    main()
