"""The run directory: one folder holding everything a run leaves behind.

``config.json`` (what was asked), ``metrics.csv`` (one row per evaluation),
``queries.csv`` (one row per demo asked for), ``demos.sqlite``, ``policy.pt``
(the final checkpoint), ``policy_best.pt`` (the policy of the best evaluation),
``learning_curve.png`` and ``summary.json`` (the figures of the run)::

    run = RunDirectory(Path("runs/nav-1-early-0"))
    run.write_json("config.json", config)
    run.metrics.append({"env_step": 1000, "success_rate": 0.1, ...})
"""

from __future__ import annotations

import csv
import json
import os
import shutil
from collections.abc import Sequence
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any


def write_json_atomic(path: Path, data: Any) -> None:
    """``data`` as indented JSON into ``path`` through a temporary file and a rename, so a
    reader never sees half a file; the temporary name is the process's own, since several
    processes may write one file (the expert-level cache)."""
    tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(data, indent=2) + "\n")
    tmp.replace(path)


METRICS_FIELDS = (
    "env_step",
    "success_rate",
    "mean_return",
    "mean_length",
    "demos_used",
    "episodes",
    "train_success_rate",
    "updates",
    "critic_loss",
    "actor_loss",
    "alpha",
    "wall_seconds",
    # Each evaluation protocol's success (early.evaluate.PROTOCOLS); success_rate is
    # the run's own protocol's, and a protocol the task lacks stays empty.
    "task_success_rate",
    "reference_success_rate",
)


@dataclass(frozen=True)
class QueryRow:
    """A row of ``queries.csv``, the same for an inline run and the distributed broker::

        row = QueryRow.at("q0001", demo.initial_state, env_step=1200, demo_length=31)
        run.add_query(row)

    ``uncertainty`` is the queried feature's, ``trigger_uncertainty`` the roll-out's
    that made the rule ask; both stay empty for an up-front demo. The last four are
    known only where a demonstrator was asked over the bus, and stay empty inline.
    """

    env_step: int | None
    query_id: str
    x: float  # the demo's start: the agent's position ...
    y: float
    x_goal: float  # ... and the goal's
    y_goal: float
    uncertainty: float | None = None
    threshold: float | None = None
    trigger_uncertainty: float | None = None
    demo_length: int | None = None
    worker_id: str | None = None
    attempts: int | None = None
    latency_seconds: float | None = None  # request issued -> demo stored
    episode_to_demo_seconds: float | None = None  # uncertain episode ended -> demo stored

    @classmethod
    def at(
        cls, query_id: str, start: Sequence[float], env_step: int | None, **facts: Any
    ) -> QueryRow:
        """The row of ``query_id``, whose demo starts at ``start`` (``x, y, x_goal, y_goal``)."""
        x, y, x_goal, y_goal = (float(v) for v in start)
        return cls(env_step, query_id, x, y, x_goal, y_goal, **facts)


QUERIES_FIELDS = tuple(f.name for f in fields(QueryRow))
# Runs taught by people (services/teaching): one row per demo a person gave ...
HUMAN_DEMOS_FIELDS = ("query_id", "station_id", "seconds", "retries")
# ... and one NASA-TLX form (six 0-20 scales) per teaching session.
TASK_LOAD_FIELDS = (
    "station_id",
    "session_seconds",
    "demos",
    "mental",
    "physical",
    "temporal",
    "performance",
    "effort",
    "frustration",
)


# What a run writes into its directory (a ``.tmp``, ``-wal`` or ``-journal`` sibling of
# one counts too). Anything else, such as the ``train.log`` that ``early experiment``
# captures a run's output in, belongs to whoever put it there and is left alone.
BROKER_STATE_FILE = "broker_state.json"  # the query broker's history, budget and pending queries
LAUNCH_FILE = "launch.json"  # how `early train` ran it (inline or services, and their options)
RUN_ENTRIES = (
    "config.json",
    LAUNCH_FILE,
    "metrics.csv",
    "queries.csv",
    "demos.sqlite",
    "checkpoint.pt",
    "policy.pt",
    "policy_best.pt",
    "summary.json",
    "learning_curve.png",
    "human_demos.csv",
    "task_load.csv",
    "eval.json",
    "eval_outcomes.png",
    "train_config.json",
    "services.json",
    "prometheus_targets.json",
    "broker_state.json",
    "learner.json",
    "logs",
)


class RunDirectoryInUse(RuntimeError):
    """The directory already holds a run's files, and was not to be overwritten."""


def run_entries(path: str | Path) -> list[Path]:
    """The files and folders of a run in ``path`` (none if it is missing or foreign)."""
    path = Path(path)
    if not path.is_dir():
        return []
    return sorted(
        entry
        for entry in path.iterdir()
        if any(
            entry.name == name or entry.name.startswith(name + s)
            for name in RUN_ENTRIES
            for s in (".", "-")
        )
    )


def claim_run_directory(path: str | Path, overwrite: bool = False) -> None:
    """Make ``path`` a directory for a new run, before anything of that run is written.

    A directory holding another run's files is refused (two runs' metrics, queries and
    demos would mix), unless ``overwrite``, which deletes those files first::

        claim_run_directory(Path("runs/a"))                  # RunDirectoryInUse if a run is there
        claim_run_directory(Path("runs/a"), overwrite=True)  # ...or that run's files removed
    """
    entries = run_entries(path)
    if entries and not overwrite:
        names = ", ".join(entry.name for entry in entries[:4]) + (
            ", ..." if len(entries) > 4 else ""
        )
        raise RunDirectoryInUse(f"{path} already holds a run ({names})")
    for entry in entries:
        if entry.is_dir() and not entry.is_symlink():
            shutil.rmtree(entry)
        else:
            entry.unlink()


class CsvLog:
    """A CSV file appended one row at a time and flushed, so a crash loses no row."""

    def __init__(self, path: Path, fields: Sequence[str]):
        self.path = path
        self.fields = list(fields)
        fresh = not path.exists() or path.stat().st_size == 0
        self._file = path.open("a", newline="")
        self._writer = csv.DictWriter(self._file, fieldnames=self.fields)
        if fresh:
            self._writer.writeheader()
            self._file.flush()

    def append(self, row: dict[str, Any]) -> None:
        self._writer.writerow({key: _format(row.get(key)) for key in self.fields})
        self._file.flush()

    def close(self) -> None:
        self._file.close()


def _format(value: Any) -> Any:
    if isinstance(value, float):
        return f"{value:.6g}"
    return "" if value is None else value


def read_csv(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as file:
        return list(csv.DictReader(file))


class RunDirectory:
    """Paths and writers of one run's folder (created if missing)."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.path.mkdir(parents=True, exist_ok=True)
        self._metrics: CsvLog | None = None
        self._queries: CsvLog | None = None
        self._human_demos: CsvLog | None = None
        self._task_load: CsvLog | None = None

    @property
    def metrics(self) -> CsvLog:
        if self._metrics is None:
            self._metrics = CsvLog(self.path / "metrics.csv", METRICS_FIELDS)
        return self._metrics

    @property
    def queries(self) -> CsvLog:
        if self._queries is None:
            self._queries = CsvLog(self.path / "queries.csv", QUERIES_FIELDS)
        return self._queries

    @property
    def human_demos(self) -> CsvLog:
        """``human_demos.csv``: seconds from a request appearing to its demo being accepted,
        and the retries it took; created by the first demo a person gives."""
        if self._human_demos is None:
            self._human_demos = CsvLog(self.path / "human_demos.csv", HUMAN_DEMOS_FIELDS)
        return self._human_demos

    @property
    def task_load(self) -> CsvLog:
        """``task_load.csv``: one NASA-TLX form per teaching session."""
        if self._task_load is None:
            self._task_load = CsvLog(self.path / "task_load.csv", TASK_LOAD_FIELDS)
        return self._task_load

    def add_query(self, row: QueryRow) -> None:
        """One more row of ``queries.csv``."""
        self.queries.append(asdict(row))

    def create_logs(self) -> None:
        """Create ``metrics.csv`` and ``queries.csv`` with their headers now."""
        _ = self.metrics, self.queries

    @property
    def demos_path(self) -> Path:
        return self.path / "demos.sqlite"

    @property
    def checkpoint_path(self) -> Path:
        return self.path / "policy.pt"

    @property
    def best_checkpoint_path(self) -> Path:
        """The policy of the run's best evaluation (``summary.json``'s ``best_step``)."""
        return self.path / "policy_best.pt"

    def write_json(self, name: str, data: dict[str, Any]) -> None:
        """Write atomically (:func:`write_json_atomic`), so a reader never sees half a file."""
        write_json_atomic(self.path / name, data)

    def read_json(self, name: str) -> dict[str, Any]:
        return json.loads((self.path / name).read_text())

    def close(self) -> None:
        for log in (self._metrics, self._queries, self._human_demos, self._task_load):
            if log is not None:
                log.close()
        # A form may come in after the run's files are closed (a person fills it in at
        # the end): these two reopen, appending, rather than write to a closed file.
        self._human_demos = self._task_load = None
