"""Statistics over run directories: one record per run, one row per (task, method).

A run is read back from what ``early train`` wrote (``config.json``,
``summary.json``, ``metrics.csv``, and the demo starts from ``demos.sqlite`` or
``queries.csv``); runs are grouped by task and method and summarised::

    runs = [load_run(path) for path in Path("exp/runs").iterdir()]
    rows = summarize(runs)              # one GroupSummary per (task, method)
    write_summary_csv(rows, Path("exp/summary.csv"))

Runs that never converge are kept, not dropped: a group reports how many of its
runs converged, the mean and sd of steps-to-converge over those, and a second
mean that counts a run that never converged as its step budget (a lower bound
on its true figure, since it might converge later).
"""

from __future__ import annotations

import csv
import json
import math
import sqlite3
import statistics
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from early.config import BASELINE_SECTIONS
from early.run_dir import read_csv

__all__ = [
    "SUMMARY_FIELDS",
    "TLX_SCALES",
    "GroupSummary",
    "HumanSummary",
    "RunError",
    "RunRecord",
    "load_run",
    "load_runs",
    "mean_sd",
    "summarize",
    "summarize_human",
    "write_summary_csv",
]


class RunError(ValueError):
    """A folder that is not (yet) a readable run directory."""


@dataclass
class RunRecord:
    """What the statistics and figures need of one run."""

    path: Path
    task: str  # the task's name (config.json's map), e.g. "nav-1"
    method: str
    seed: int
    status: str
    steps: int  # the step budget asked for
    env_steps: int  # the steps actually trained
    expert_success_rate: float | None
    steps_to_converge: int | None
    final_success_rate: float | None
    best_success_rate: float | None
    demos_used: int
    wall_seconds: float | None
    curve_steps: list[int] = field(default_factory=list)
    curve_success: list[float] = field(default_factory=list)
    demo_starts: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))  # (n, 2) x, y
    task_map: dict[str, Any] = field(default_factory=dict)  # config.json's task, for the map
    human_demos: list[dict[str, str]] | None = None  # human_demos.csv rows, if a person taught
    task_load: list[dict[str, str]] | None = None  # task_load.csv rows (NASA-TLX), if any
    # config.json's train settings flattened ("sac.alpha": 0.2, ...) and its mode.
    settings: dict[str, Any] = field(default_factory=dict)

    @property
    def converged(self) -> bool:
        return self.steps_to_converge is not None

    @property
    def completed(self) -> bool:
        return self.status == "completed"


def load_run(path: Path) -> RunRecord:
    """Read one run directory; :class:`RunError` if it has no config or summary yet."""
    path = Path(path)
    try:
        config_file = json.loads((path / "config.json").read_text())
        summary = json.loads((path / "summary.json").read_text())
    except FileNotFoundError as error:
        raise RunError(
            f"{path} is not a finished run directory: no {Path(error.filename).name}"
        ) from None
    except json.JSONDecodeError as error:
        raise RunError(f"{path}: unreadable JSON ({error})") from error
    config = config_file.get("config", {})
    task_map = config_file.get("task", {})
    steps, rates = _curve(path / "metrics.csv")
    return RunRecord(
        path=path,
        task=str(task_map.get("name") or summary.get("task") or Path(config["task"]).stem),
        method=str(config.get("method", summary.get("method"))),
        seed=int(config.get("seed", summary.get("seed", 0))),
        status=str(summary.get("status", "unknown")),
        steps=int(config.get("steps", summary.get("env_steps", 0))),
        env_steps=int(summary.get("env_steps", steps[-1] if steps else 0)),
        expert_success_rate=summary.get("expert_success_rate"),
        steps_to_converge=summary.get("steps_to_converge"),
        final_success_rate=summary.get("final_success_rate"),
        best_success_rate=summary.get("best_success_rate"),
        demos_used=int(summary.get("demos_used", 0)),
        wall_seconds=summary.get("wall_seconds"),
        curve_steps=steps,
        curve_success=rates,
        demo_starts=demo_starts(path),
        task_map=task_map,
        human_demos=_optional_csv(path / "human_demos.csv"),
        task_load=_optional_csv(path / "task_load.csv"),
        settings={**_flat(config), "mode": config_file.get("mode")},
    )


def _optional_csv(path: Path) -> list[dict[str, str]] | None:
    return read_csv(path) if path.is_file() else None


def load_runs(paths: Iterable[Path]) -> tuple[list[RunRecord], list[str]]:
    """Every readable run of ``paths`` (sorted by task, method, seed) and a warning per other.

    Runs of one task and method trained with different settings are told apart (see
    :func:`label_variants`), so their statistics are never pooled.
    """
    runs, warnings = [], []
    for path in paths:
        try:
            runs.append(load_run(path))
        except RunError as error:
            warnings.append(str(error))
    label_variants(runs)
    runs.sort(key=lambda r: (r.task, r.method, r.seed, str(r.path)))
    return runs, warnings


# Settings that change from run to run of one grid: not what makes a variant.
PER_RUN_SETTINGS = frozenset({"seed", "oracle.seed"})


def label_variants(runs: Sequence[RunRecord]) -> None:
    """Name each run's variant in its ``method`` where runs of a (task, method) differ.

    Among the runs of one task and method, the settings whose values differ (other than
    the seeds; settings some runs do not record are left out) are added to the method:
    ``early`` runs with and without ``--distinct-queries`` become
    ``early (distinct_queries=False)`` and ``early (distinct_queries=True)``, and each
    is its own group in tables and figures. Runs of one grid share their settings and
    keep the plain method name. :func:`base_method` recovers it.
    """
    groups: dict[tuple[str, str], list[RunRecord]] = {}
    for run in runs:
        groups.setdefault((run.task, run.method), []).append(run)
    for (_, method), group in groups.items():
        shared = set.intersection(*(set(r.settings) for r in group)) - PER_RUN_SETTINGS
        shared = {key for key in shared if _read_by(key, method)}
        differing = sorted(k for k in shared if len({repr(r.settings[k]) for r in group}) > 1)
        if not differing:
            continue
        for run in group:
            run.method += " (" + ", ".join(f"{k}={run.settings[k]}" for k in differing) + ")"


def _read_by(setting: str, method: str) -> bool:
    """Whether ``method`` reads ``setting`` (a baseline's section is its method's alone)."""
    section, dot, _ = setting.partition(".")
    return not dot or BASELINE_SECTIONS.get(section, method) == method


def base_method(label: str) -> str:
    """The method of a label, without the variant :func:`label_variants` may have added."""
    return label.split(" (", 1)[0]


def _flat(settings: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """Nested settings as one level: ``{"sac": {"alpha": 0.2}}`` -> ``{"sac.alpha": 0.2}``."""
    flat: dict[str, Any] = {}
    for key, value in settings.items():
        if isinstance(value, dict):
            flat.update(_flat(value, f"{prefix}{key}."))
        else:
            flat[f"{prefix}{key}"] = value
    return flat


def _curve(metrics: Path) -> tuple[list[int], list[float]]:
    if not metrics.is_file():
        return [], []
    rows = read_csv(metrics)
    return [int(r["env_step"]) for r in rows], [float(r["success_rate"]) for r in rows]


def demo_starts(path: Path) -> np.ndarray:
    """The (x, y) start of every demo a run used, ``(n, 2)``.

    ``demos.sqlite`` holds every demo whatever the method (also demos given up
    front, or a takeover from mid-episode), so it is read first; ``queries.csv``
    (the queried starts) stands in for run directories kept without it.
    """
    database = path / "demos.sqlite"
    if database.is_file():
        try:
            # A report must not change a run it looks at: read-only, and "immutable" (no
            # -shm/-wal files created) unless a live writer's WAL holds demos not yet merged.
            wal = database.with_name(database.name + "-wal")
            live = wal.is_file() and wal.stat().st_size > 0
            uri = f"file:{database}?mode=ro" + ("" if live else "&immutable=1")
            with sqlite3.connect(uri, uri=True) as db:
                blobs = db.execute("SELECT observations FROM demos ORDER BY seq").fetchall()
            return np.array(
                [np.frombuffer(blob, dtype=np.float32, count=2) for (blob,) in blobs],
                dtype=float,
            ).reshape(-1, 2)
        except sqlite3.Error:
            pass
    queries = path / "queries.csv"
    if queries.is_file():
        rows = read_csv(queries)
        return np.array([(float(r["x"]), float(r["y"])) for r in rows], dtype=float).reshape(-1, 2)
    return np.zeros((0, 2))


def mean_sd(values: Sequence[float]) -> tuple[float | None, float | None]:
    """Mean and sample sd (n - 1); ``None`` where undefined (no values, or one for the sd)."""
    if not values:
        return None, None
    mean = statistics.fmean(values)
    return mean, (statistics.stdev(values) if len(values) > 1 else None)


@dataclass
class GroupSummary:
    """The figures of one (task, method): one row of ``summary.csv``."""

    task: str
    method: str
    runs: int
    completed: int
    converged: int
    steps_budget: int
    steps_to_converge_mean: float | None  # over the runs that converged
    steps_to_converge_sd: float | None
    steps_to_converge_mean_never_as_budget: float | None  # never-converged runs = budget
    final_success_mean: float | None
    final_success_sd: float | None
    best_success_mean: float | None
    best_success_sd: float | None
    demos_used_mean: float | None
    expert_success_rate: float | None
    seeds: list[int] = field(default_factory=list)
    steps_to_converge: list[int | None] = field(default_factory=list)  # per run, for plots


SUMMARY_FIELDS = (
    "task",
    "method",
    "runs",
    "completed",
    "converged",
    "steps_budget",
    "steps_to_converge_mean",
    "steps_to_converge_sd",
    "steps_to_converge_mean_never_as_budget",
    "final_success_mean",
    "final_success_sd",
    "best_success_mean",
    "best_success_sd",
    "demos_used_mean",
    "expert_success_rate",
    "seeds",
)


def summarize(runs: Sequence[RunRecord], method_order: Sequence[str] = ()) -> list[GroupSummary]:
    """One :class:`GroupSummary` per (task, method), tasks sorted, methods in ``method_order``.

    Methods not in ``method_order`` follow in alphabetical order.
    """
    groups: dict[tuple[str, str], list[RunRecord]] = {}
    for run in runs:
        groups.setdefault((run.task, run.method), []).append(run)
    order = {name: i for i, name in enumerate(method_order)}
    keys = sorted(groups, key=lambda k: (k[0], order.get(k[1], len(order)), k[1]))
    return [_summarize_group(task, method, groups[task, method]) for task, method in keys]


def _summarize_group(task: str, method: str, runs: list[RunRecord]) -> GroupSummary:
    # The budget a never-converged run is counted as: the longest of the group's,
    # which is every run's when they come from one experiment.
    budget = max(r.steps for r in runs)
    converged = [float(r.steps_to_converge) for r in runs if r.steps_to_converge is not None]
    never_as_budget = [
        float(r.steps_to_converge) if r.steps_to_converge is not None else float(r.steps)
        for r in runs
    ]
    stc_mean, stc_sd = mean_sd(converged)
    final_mean, final_sd = mean_sd(
        [r.final_success_rate for r in runs if _known(r.final_success_rate)]
    )
    best_mean, best_sd = mean_sd([r.best_success_rate for r in runs if _known(r.best_success_rate)])
    experts = [r.expert_success_rate for r in runs if _known(r.expert_success_rate)]
    return GroupSummary(
        task=task,
        method=method,
        runs=len(runs),
        completed=sum(r.completed for r in runs),
        converged=len(converged),
        steps_budget=budget,
        steps_to_converge_mean=stc_mean,
        steps_to_converge_sd=stc_sd,
        steps_to_converge_mean_never_as_budget=mean_sd(never_as_budget)[0],
        final_success_mean=final_mean,
        final_success_sd=final_sd,
        best_success_mean=best_mean,
        best_success_sd=best_sd,
        demos_used_mean=mean_sd([float(r.demos_used) for r in runs])[0],
        expert_success_rate=mean_sd(experts)[0],
        seeds=[r.seed for r in runs],
        steps_to_converge=[r.steps_to_converge for r in runs],
    )


def _known(value: float | None) -> bool:
    return value is not None and not math.isnan(value)


def write_summary_csv(rows: Sequence[GroupSummary], path: Path) -> Path:
    """``summary.csv``: one row per (task, method), the columns of :data:`SUMMARY_FIELDS`.

    An undefined figure (no run converged, an sd of one run) is an empty cell.
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", newline="") as file:
        writer = csv.DictWriter(file, fieldnames=SUMMARY_FIELDS)
        writer.writeheader()
        for row in rows:
            record = {name: getattr(row, name) for name in SUMMARY_FIELDS}
            record["seeds"] = " ".join(str(s) for s in row.seeds)
            writer.writerow({k: _cell(v) for k, v in record.items()})
    return path


def _cell(value: Any) -> Any:
    if value is None:
        return ""
    if isinstance(value, float):
        return f"{value:.6g}"
    return value


TLX_SCALES = ("mental", "physical", "temporal", "performance", "effort", "frustration")


@dataclass
class HumanSummary:
    """Human teaching time and NASA-TLX task load of one (task, method).

    Times are per run (one teaching session each): ``demo_minutes`` sums the
    ``seconds`` of ``human_demos.csv`` (request shown -> demo accepted), and
    ``session_minutes`` sums ``session_seconds`` of ``task_load.csv`` (the whole
    session). TLX scales (0-20) are averaged over the rows of ``task_load.csv``
    (one per station and session).
    """

    task: str
    method: str
    runs: int  # runs with human data
    converged: int  # of those runs
    steps_to_converge_mean: float | None  # over those that converged
    steps_to_converge_sd: float | None
    demos_mean: float | None  # human demos per run
    retries_mean: float | None  # retries per run
    seconds_per_demo_mean: float | None
    demo_minutes_mean: float | None
    demo_minutes_sd: float | None
    session_minutes_mean: float | None
    session_minutes_sd: float | None
    tlx_mean: dict[str, float | None] = field(default_factory=dict)
    tlx_sd: dict[str, float | None] = field(default_factory=dict)
    responses: int = 0  # rows of task_load.csv


def summarize_human(runs: Sequence[RunRecord]) -> list[HumanSummary]:
    """One :class:`HumanSummary` per (task, method) that has any human data, in run order."""
    groups: dict[tuple[str, str], list[RunRecord]] = {}
    for run in runs:
        if run.human_demos is not None or run.task_load is not None:
            groups.setdefault((run.task, run.method), []).append(run)
    return [_summarize_human(task, method, group) for (task, method), group in groups.items()]


def _summarize_human(task: str, method: str, runs: list[RunRecord]) -> HumanSummary:
    with_demos = [r.human_demos for r in runs if r.human_demos is not None]
    with_load = [r.task_load for r in runs if r.task_load is not None]
    seconds = [float(row["seconds"]) for rows in with_demos for row in rows]
    demo_minutes = [sum(float(row["seconds"]) for row in rows) / 60 for rows in with_demos]
    session_minutes = [
        sum(float(row["session_seconds"]) for row in rows) / 60 for rows in with_load
    ]
    responses = [row for rows in with_load for row in rows]
    tlx = {scale: mean_sd([float(row[scale]) for row in responses]) for scale in TLX_SCALES}
    converged = [float(r.steps_to_converge) for r in runs if r.steps_to_converge is not None]
    stc_mean, stc_sd = mean_sd(converged)
    return HumanSummary(
        task=task,
        method=method,
        runs=len(runs),
        converged=len(converged),
        steps_to_converge_mean=stc_mean,
        steps_to_converge_sd=stc_sd,
        demos_mean=mean_sd([float(len(rows)) for rows in with_demos])[0],
        retries_mean=mean_sd(
            [float(sum(int(row["retries"] or 0) for row in rows)) for rows in with_demos]
        )[0],
        seconds_per_demo_mean=mean_sd(seconds)[0],
        demo_minutes_mean=mean_sd(demo_minutes)[0],
        demo_minutes_sd=mean_sd(demo_minutes)[1],
        session_minutes_mean=mean_sd(session_minutes)[0],
        session_minutes_sd=mean_sd(session_minutes)[1],
        tlx_mean={scale: value[0] for scale, value in tlx.items()},
        tlx_sd={scale: value[1] for scale, value in tlx.items()},
        responses=len(responses),
    )
