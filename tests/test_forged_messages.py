"""Forged messages on a live embedded run's bus: the run is unharmed and each one is counted.

``early train`` runs as a process; once it has evaluated, a zenoh client of its hub
(the ``hub`` of ``services.json``) puts what a stray or buggy peer could: a message of
every kind the run's services take, each once unsealed and once sealed with another
run's key, where its receivers listen. Each receiver drops and counts both copies as
``unsealed``. Then, sealed with the run's own key (read from the learner's environment,
as only a process of the run's user can), a demo for a query id the broker never issued
and a second copy of a demo the learner already stored, which the learner refuses too.
"""

from __future__ import annotations

import ast
import json
import subprocess
import time
from pathlib import Path

import numpy as np

from early.demo_store import DemoStore
from early.envs import ACTION_DIM, OBS_DIM, load_task
from early.oracle import RRTStarOracle
from services.bus import BusConfig, Keys, Publisher, open_session, publisher
from services.launcher import run_name_for
from services.messages import (
    Credit,
    Demo,
    DemoAck,
    DemoRequest,
    DemoReturn,
    EpisodeSummary,
    LearnerStatus,
    Message,
    TaskLoad,
    TransitionBatch,
    Weights,
)
from services.seal import RUN_KEY_ENV, Seal
from support import metric, wait_for
from test_supervision import pid_of, services, training, wait_for_first_evaluation

ROOT = Path(__file__).resolve().parents[1]
FORGED_ID = "q9999"
FORGED_FORM = "tlx-forged-0"
OTHER_KEY = Seal(b"another run's key")
# The role each service of the run counts its rejections under, by its services.json name.
ROLE_OF = {"learner": "learner", "broker": "broker", "oracle-0": "oracle", "actor-0": "actor"}


def port_of(run_dir: Path, name: str) -> int:
    url = next(s["metrics_url"] for s in services(run_dir)["services"] if s["name"] == name)
    return int(url.rsplit(":", 1)[1].split("/", 1)[0])


def run_key(run_dir: Path) -> bytes:
    """The key the launcher gave its services, from the learner's environment."""
    environ = Path(f"/proc/{pid_of(run_dir, 'learner')}/environ").read_bytes()
    for entry in environ.split(b"\0"):
        name, _, value = entry.partition(b"=")
        if name == RUN_KEY_ENV.encode():
            return value
    raise AssertionError("the learner was given no run key")


def stored_ids(run_dir: Path) -> list[str]:
    store = DemoStore(run_dir / "demos.sqlite")
    try:
        return [d.query_id for d in store.load()]
    finally:
        store.close()


def forgeries(keys: Keys, demo: Demo) -> list[tuple[str, Message, list[str]]]:
    """Every kind the run takes in: its key, a well-formed message, the services taking it."""
    steps = 16  # an actor's batch
    obs = np.full((steps, OBS_DIM), 5.0, np.float32)
    now = time.time()
    return [
        (
            keys.status,
            LearnerStatus(
                env_step=1500,
                total_steps=1500,
                updates=1500,
                success_rate=1.0,
                demos_used=5,
                demo_budget=5,
                steps_per_second=100.0,
                done=True,
            ),
            ["broker", "actor-0"],
        ),
        (
            keys.transitions,
            TransitionBatch(
                actor_id="a0",
                seq=10**6,
                policy_version=0,
                obs=obs,
                actions=np.zeros((steps, ACTION_DIM), np.float32),
                rewards=np.zeros(steps, np.float32),
                next_obs=obs,
                terminated=np.zeros(steps, np.float32),
                env_steps=1500,
            ),
            ["learner"],
        ),
        (
            keys.episodes,
            EpisodeSummary(
                actor_id="a0",
                episode=10**6,
                policy_version=0,
                phi=obs[0],
                uncertainty=1e6,
                episode_return=-200.0,
                length=200,
                success=False,
                env_steps=1500,
            ),
            ["learner", "broker"],
        ),
        (keys.credit("a0"), Credit(actor_id="a0", grant=10**9, env_step=0), ["actor-0"]),
        (
            keys.weights,
            Weights(policy_version=10**6, tensors={"w": np.zeros(1, np.float32)}),
            ["actor-0"],
        ),
        (keys.demo_answer, demo, ["learner", "broker"]),
        (
            keys.demo_ack,
            DemoAck(query_id=FORGED_ID, stored=False, duplicate=False),
            ["broker", "oracle-0"],
        ),
        (
            keys.demo_request("rrt-0"),
            DemoRequest(
                query_id=FORGED_ID,
                feature=obs[0],
                attempt=1,
                issued_at=now,
                deadline=now + 600,
                env_step=0,
            ),
            ["oracle-0", "learner"],
        ),
        (
            keys.demo_return,
            DemoReturn(query_id=FORGED_ID, worker_id="rrt-0", attempt=1, reason="page_closed"),
            ["broker"],
        ),
        (
            keys.task_load,
            TaskLoad(
                query_id=FORGED_FORM,
                station_id="human-x",
                session_seconds=60.0,
                demos=1,
                **dict.fromkeys(("mental", "physical", "temporal"), 20),
                **dict.fromkeys(("performance", "effort", "frustration"), 20),
            ),
            ["learner"],
        ),
    ]


def wait_counted(
    run_dir: Path,
    name: str,
    kind: str,
    reason: str,
    count: int,
    alive: dict[str, subprocess.Popen],
    log: Path,
) -> None:
    """Wait until service ``name`` has dropped ``count`` payloads of ``kind`` for ``reason``."""
    port = port_of(run_dir, name)
    labels = {"service": ROLE_OF[name], "kind": kind, "reason": reason}
    wait_for(
        f"{name} to drop {count} {kind} as {reason}",
        lambda: metric(port, "early_rejected_messages_total", **labels) >= count,
        60,
        alive=alive,
        log=log,
    )


BUS_CALLS = {"publisher", "subscribe", "ReliableSender", "AckWaiter"}


def test_every_publisher_and_subscriber_of_the_services_is_given_the_seal():
    """Services declare theirs through their runtime, which passes the run's seal; the few
    modules that call the bus's own functions (the launcher, ``early status``) name it."""
    unsealed = []
    skipped = {ROOT / "services" / "bus.py", ROOT / "services" / "service.py"}  # the bus's own
    for path in sorted(set((ROOT / "services").rglob("*.py")) - skipped):
        for node in ast.walk(ast.parse(path.read_text())):
            if (
                isinstance(node, ast.Call)
                and isinstance(node.func, ast.Name)
                and node.func.id in BUS_CALLS
                and not any(keyword.arg == "seal" for keyword in node.keywords)
            ):
                unsealed.append(f"{path.relative_to(ROOT)}:{node.lineno} {node.func.id}")
    assert not unsealed, f"declared without the run's seal: {unsealed}"


def test_forged_messages_leave_the_run_unharmed(tmp_path: Path):
    run_dir = tmp_path / "run"
    log = tmp_path / "train.log"
    with training(run_dir, log, "--steps", "1500", "--actors", "1") as process:
        alive = wait_for_first_evaluation(run_dir, log, process)
        keys = Keys(run_name_for(run_dir))
        session = open_session(BusConfig.spoke(services(run_dir)["hub"]))
        try:
            task = load_task("nav-1")
            start = task.sample_initial_states(np.random.default_rng(11), 1)[0]
            trajectory = RRTStarOracle(task).demonstrate(start)
            forged = Demo.from_trajectory(FORGED_ID, "rrt-0", trajectory)
            planned = forgeries(keys, forged)
            outs: dict[str, tuple[Publisher, Publisher]] = {}
            for key, _, _ in planned:
                outs[key] = (
                    publisher(session, key, reliable=True),
                    publisher(session, key, reliable=True, seal=OTHER_KEY),
                )
                assert all(out.wait_matching(30.0) for out in outs[key]), key
            for key, msg, _ in planned:
                for out in outs[key]:
                    out.send(msg)
            for _, msg, receivers in planned:
                for name in receivers:
                    wait_counted(run_dir, name, msg.KIND, "unsealed", 2, alive, log)
            # Under the run's own key, a demo for a query never issued is refused and counted.
            demos = publisher(session, keys.demo_answer, reliable=True, seal=Seal(run_key(run_dir)))
            assert demos.wait_matching(30.0)
            demos.send(forged)
            wait_counted(run_dir, "learner", "demo", "unknown_query", 1, alive, log)
            # A copy of a demo the learner already stored is refused and counted too.
            wait_for("a first stored demo", lambda: stored_ids(run_dir), 600, alive=alive, log=log)
            first = stored_ids(run_dir)[0]
            demos.send(Demo.from_trajectory(first, "rrt-0", trajectory))
            wait_counted(run_dir, "learner", "demo", "duplicate", 1, alive, log)
        finally:
            session.close()
        assert process.wait(timeout=900) == 0, log.read_text()[-3000:]
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["status"] == "completed" and summary["env_steps"] == 1500
    # The forged done stopped no actor (an actor that had stopped was started again).
    assert summary["restarts"] == {"learner": 0, "broker": 0, "oracle-0": 0, "actor-0": 0}
    ids = stored_ids(run_dir)
    assert FORGED_ID not in ids and len(ids) == len(set(ids)) == summary["demos_used"] <= 5
    forms = run_dir / "task_load.csv"
    assert not forms.is_file() or FORGED_FORM not in forms.read_text()
