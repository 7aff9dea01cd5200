"""A run whose only demonstrator is gone for good says so, in its progress line and status.

The embedded run is started by a small script (the launcher with restarts that never
come, and the plain progress lines of ``early train``); its only RRT* worker is
SIGKILLed after the first evaluation.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

from services.learner.demonstrators import NO_DEMONSTRATOR_AFTER
from support import child_env, wait_for
from test_supervision import evaluated, pid_of

SCRIPT = """
import sys
from pathlib import Path
from early.cli import TrainProgress
from early.config import TrainConfig
from services.launcher import EmbeddedOptions, run_embedded
from services.supervision import RestartPolicy

config = TrainConfig(
    task="nav-1", steps=100_000, eval_every=250, eval_episodes=10, demo_budget=40,
    history=5, r_query=0.5, seed=3,
)
never = RestartPolicy(first_delay=1e6, max_delay=1e6)
with TrainProgress(config.eval_every, plain=True) as progress:
    run_embedded(config, Path(sys.argv[1]), EmbeddedOptions(actors=1, policy=never), progress)
"""


def test_no_demonstrator_alive_is_said_in_the_progress_line_and_the_status(tmp_path: Path):
    run_dir = tmp_path / "run"
    log = tmp_path / "train.log"
    with log.open("w") as out:
        process = subprocess.Popen(
            [sys.executable, "-c", SCRIPT, str(run_dir)],
            stdout=out,
            stderr=subprocess.STDOUT,
            env=child_env(tmp_path),
        )
    alive = {"the run": process}
    try:
        wait_for("the first evaluation", lambda: evaluated(run_dir, 250), 600, alive=alive, log=log)
        assert "no demonstrator alive" not in log.read_text()
        os.kill(pid_of(run_dir, "oracle-0"), signal.SIGKILL)
        wait_for(
            "the progress line's note",
            lambda: "no demonstrator alive for" in log.read_text(),
            NO_DEMONSTRATOR_AFTER + 120,
            alive=alive,
            log=log,
        )
        line = next(s for s in log.read_text().splitlines() if "no demonstrator alive" in s)
        assert "demos cannot come" in line, line
        shown = subprocess.run(
            [sys.executable, "-m", "services", "status", str(run_dir), "--json"],
            capture_output=True,
            text=True,
            timeout=600,  # a start of the CLI takes minutes on a loaded two-core machine
            env=child_env(tmp_path),
        )
        assert shown.returncode == 0, shown.stderr
        learner = json.loads(shown.stdout)["learner"]
        assert learner["demonstrators"] == 0, learner
        assert learner["no_demonstrator"] >= NO_DEMONSTRATOR_AFTER, learner
    finally:
        if process.poll() is None:
            process.send_signal(signal.SIGINT)  # the launcher stops its services on the way out
            process.wait(timeout=120)
