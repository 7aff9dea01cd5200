"""Forged messages on a live embedded run's bus: the run is unharmed and each one is counted.

``early train`` runs as a process; once it has evaluated, a zenoh client of its hub
(the ``hub`` of ``services.json``) puts what a stray or buggy peer could: a
``LearnerStatus`` saying the run is done, a demo for a query id the broker never
issued, and a second copy of a demo the learner already stored.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from early.demo_store import DemoStore
from early.envs import load_task
from early.oracle import RRTStarOracle
from services.bus import BusConfig, Keys, open_session, publisher
from services.launcher import run_name_for
from services.messages import Demo, LearnerStatus
from support import metric, wait_for
from test_supervision import services, training, wait_for_first_evaluation

FORGED_ID = "q9999"


def learner_port(run_dir: Path) -> int:
    url = next(s["metrics_url"] for s in services(run_dir)["services"] if s["name"] == "learner")
    return int(url.rsplit(":", 1)[1].split("/", 1)[0])


def stored_ids(run_dir: Path) -> list[str]:
    store = DemoStore(run_dir / "demos.sqlite")
    try:
        return [d.query_id for d in store.load()]
    finally:
        store.close()


def test_forged_status_and_demos_leave_the_run_unharmed(tmp_path: Path):
    run_dir = tmp_path / "run"
    log = tmp_path / "train.log"
    with training(run_dir, log, "--steps", "1500", "--actors", "1") as process:
        alive = wait_for_first_evaluation(run_dir, log, process)
        keys = Keys(run_name_for(run_dir))
        session = open_session(BusConfig.spoke(services(run_dir)["hub"]))
        try:
            status = publisher(session, keys.status, reliable=True)
            demos = publisher(session, keys.demo_answer, reliable=True)
            assert status.wait_matching(30.0) and demos.wait_matching(30.0)
            done = LearnerStatus(
                env_step=1500,
                total_steps=1500,
                updates=1500,
                success_rate=1.0,
                demos_used=5,
                demo_budget=5,
                steps_per_second=100.0,
                done=True,
            )
            task = load_task("nav-1")
            start = task.sample_initial_states(np.random.default_rng(11), 1)[0]
            trajectory = RRTStarOracle(task).demonstrate(start)
            forged = Demo.from_trajectory(FORGED_ID, "rrt-0", trajectory)
            for _ in range(3):
                status.send(done)
                demos.send(forged)
                time.sleep(0.5)
            port = learner_port(run_dir)
            wait_for(
                "the forged demo counted",
                lambda: (
                    metric(
                        port,
                        "early_rejected_messages_total",
                        service="learner",
                        kind="demo",
                        reason="unknown_query",
                    )
                    >= 3
                ),
                60,
                alive=alive,
                log=log,
            )
            # A copy of a demo the learner already stored is refused and counted too.
            wait_for("a first stored demo", lambda: stored_ids(run_dir), 600, alive=alive, log=log)
            first = stored_ids(run_dir)[0]
            demos.send(Demo.from_trajectory(first, "rrt-0", trajectory))
            wait_for(
                "the copy counted",
                lambda: (
                    metric(
                        port,
                        "early_rejected_messages_total",
                        service="learner",
                        kind="demo",
                        reason="duplicate",
                    )
                    >= 1
                ),
                60,
                alive=alive,
                log=log,
            )
        finally:
            session.close()
        assert process.wait(timeout=900) == 0, log.read_text()[-3000:]
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["status"] == "completed" and summary["env_steps"] == 1500
    # The forged done stopped no actor (an actor that had stopped was started again).
    assert summary["restarts"] == {"learner": 0, "broker": 0, "oracle-0": 0, "actor-0": 0}
    ids = stored_ids(run_dir)
    assert FORGED_ID not in ids and len(ids) == len(set(ids)) == summary["demos_used"] <= 5
