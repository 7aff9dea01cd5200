"""An experiment: every (task, method, seed) of a grid trained, then reported.

Each run is one ``early train --inline`` process writing ``OUT/runs/<task>-<method>-<seed>/``;
``jobs`` of them run at once on this machine (torch threads split between them),
or as Ray tasks on a cluster. A run already complete in ``OUT`` (its
``summary.json`` says ``completed`` and it was trained with the same options)
is skipped, so an interrupted experiment resumes where it stopped; a
half-finished run goes on from its checkpoint (``early train --resume``) when
it has one and runs on this machine, else it is deleted and redone. At the end ``OUT/summary.csv``,
``OUT/report.md`` and ``OUT/figures/`` describe the grid's runs::

    config = ExperimentConfig(tasks=["nav-1"], methods=["early", "sac-lfd"], seeds=[0, 1, 2],
                              steps=100_000, out=Path("experiments/nav1"), jobs=2)
    result = run_experiment(config)
    print(result.report.report, result.failed)
"""

from __future__ import annotations

import io
import json
import os
import shutil
import signal
import subprocess
import sys
import tarfile
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Protocol

from early.checkpoint import CHECKPOINT_FILE
from early.interrupts import sigterm_as_interrupt
from early.report import ReportConfig, ReportFiles, write_report

__all__ = [
    "ExperimentConfig",
    "ExperimentError",
    "ExperimentInterrupted",
    "ExperimentResult",
    "GridRun",
    "LocalRunner",
    "RayRunner",
    "run_experiment",
    "run_state",
]

RUN_MARKER = "experiment.json"  # in each run dir: the `early train` options it was started with
INTERRUPT_GRACE_SECONDS = 30.0  # an interrupted run gets this long to write its summary


class ExperimentError(ValueError):
    """A grid that cannot be run as asked; the message says what to change."""


class ExperimentInterrupted(RuntimeError):
    """The experiment was stopped (Ctrl-C, SIGTERM); finished runs are kept for a resume."""


@dataclass(frozen=True)
class GridRun:
    """One cell of the grid."""

    task: str
    method: str
    seed: int

    @property
    def name(self) -> str:
        """The run directory's name, ``nav-1-early-0`` (a task file's stem for a path)."""
        return f"{Path(self.task).stem}-{self.method}-{self.seed}"


@dataclass
class ExperimentConfig:
    """The grid and how to run it.

    ``train_args`` are further ``early train`` options passed to every run as
    they are (``["--alpha", "0.1"]``). ``torch_threads`` per run defaults to
    ``$EARLY_TORCH_THREADS`` split between the ``jobs`` runs, else to what ``early
    train`` gives a learner (half the cores) within a run's share of the cores, and
    to 1 on Ray, where each task reserves that many CPUs.
    """

    tasks: list[str]
    methods: list[str]
    seeds: list[int]
    steps: int = 100_000
    out: Path = Path("experiments/default")
    jobs: int = 1
    ray_address: str | None = None
    eval_every: int = 1000
    eval_episodes: int = 1000
    demo_budget: int = 60
    train_args: list[str] = field(default_factory=list)
    torch_threads: int | None = None

    def grid(self) -> list[GridRun]:
        """Every (task, method, seed), task-major: one task's runs finish together."""
        return [GridRun(t, m, s) for t in self.tasks for m in self.methods for s in self.seeds]

    def validate(self) -> None:
        """Check everything before any run starts.

        :class:`ExperimentError` names every problem at once, so one fix-and-retry does.
        """
        from early.envs import TaskError, load_task
        from early.methods import METHODS

        problems = []
        for name, values in (
            ("tasks", self.tasks),
            ("methods", self.methods),
            ("seeds", self.seeds),
        ):
            if not values:
                problems.append(f"no {name} given")
            elif len(set(values)) != len(values):
                problems.append(f"{name} listed twice: {', '.join(map(str, values))}")
        unknown = [m for m in self.methods if m not in METHODS]
        if unknown:
            problems.append(
                f"unknown method(s) {', '.join(unknown)}; choose from {', '.join(METHODS)}"
            )
        for task in self.tasks:
            try:
                load_task(task)
            except TaskError as error:
                problems.append(f"task {task!r}: {error}")
        stems = [Path(t).stem for t in self.tasks]
        if len(set(stems)) != len(stems):
            problems.append(f"two tasks would share run names: {', '.join(self.tasks)}")
        for name in ("steps", "jobs", "eval_every", "eval_episodes"):
            if getattr(self, name) < 1:
                problems.append(f"{name} must be at least 1, got {getattr(self, name)}")
        if self.demo_budget < 0:
            problems.append(f"demo_budget must not be negative, got {self.demo_budget}")
        if self.torch_threads is not None and self.torch_threads < 1:
            problems.append(f"torch_threads must be at least 1, got {self.torch_threads}")
        reserved = {
            "--run-dir", "--task", "--method", "--seed", "--steps", "--inline",
            "--eval-every", "--eval-episodes", "--demo-budget",
        }  # fmt: skip
        clash = sorted({a.split("=")[0] for a in self.train_args} & reserved)
        if clash:
            problems.append(
                f"train option(s) {', '.join(clash)} are the experiment's own options; use those"
            )
        if problems:
            raise ExperimentError("; ".join(problems))

    def train_args_of(self, run: GridRun) -> list[str]:
        """The ``early train`` arguments of one run, without ``--run-dir``."""
        return [
            "--inline",
            "--task",
            run.task,
            "--method",
            run.method,
            "--seed",
            str(run.seed),
            "--steps",
            str(self.steps),
            "--eval-every",
            str(self.eval_every),
            "--eval-episodes",
            str(self.eval_episodes),
            "--demo-budget",
            str(self.demo_budget),
            *self.train_args,
        ]

    def threads_per_run(self) -> int | None:
        """Torch threads for each run, or ``None`` for a lone local run's learner to choose
        while it runs (early.thread_tuner), as ``early train`` does."""
        if self.torch_threads is not None:
            return self.torch_threads
        if self.ray_address is not None:
            return 1
        # Here, not at the top: the torch_setup module loads torch, which the CLI's
        # checks of an experiment's options do without.
        from early.torch_setup import (
            default_threads,
            threads_from_environment,
            tunes_threads,
            usable_cores,
        )

        chosen = threads_from_environment()
        if chosen is not None:
            return max(1, chosen // self.jobs)
        if self.jobs == 1 and tunes_threads("learner"):
            return None
        # What `early train` gives a learner, within this run's share of the cores.
        return max(1, min(default_threads("learner"), usable_cores() // self.jobs))

    @property
    def runs_dir(self) -> Path:
        return self.out / "runs"


def run_state(run_dir: Path, train_args: Sequence[str]) -> str:
    """``"missing"``, ``"complete"``, ``"partial"`` or ``"conflict"``.

    Complete: ``summary.json`` says ``completed`` and the run was started with
    exactly ``train_args``. Conflict: complete, but with other options; it is
    neither redone nor reused, the caller decides. Anything else is partial.
    """
    if not run_dir.exists():
        return "missing"
    try:
        summary = json.loads((run_dir / "summary.json").read_text())
        marker = json.loads((run_dir / RUN_MARKER).read_text())
    except (OSError, json.JSONDecodeError):
        return "partial"
    if summary.get("status") != "completed":
        return "partial"
    return "complete" if marker.get("train_args") == list(train_args) else "conflict"


def resumable(run_dir: Path, train_args: Sequence[str]) -> bool:
    """Whether a half-finished run has a checkpoint to go on from, with these options."""
    try:
        marker = json.loads((run_dir / RUN_MARKER).read_text())
    except (OSError, json.JSONDecodeError):
        return False
    return (run_dir / CHECKPOINT_FILE).is_file() and marker.get("train_args") == list(train_args)


# --- runners: where a run's `early train` process lives ----------------------------------


class Runner(Protocol):
    """Starts runs and reports the ones that ended; at most :attr:`slots` at once."""

    slots: int

    def start(self, run: GridRun, args: list[str], run_dir: Path) -> None: ...

    def finished(self) -> list[tuple[GridRun, int]]:
        """The runs that ended since the last call, with their exit codes."""
        ...

    def running(self) -> list[GridRun]: ...

    def stop(self) -> None:
        """Interrupt every running run and wait for it to go."""
        ...


def _train_command(args: Sequence[str], run_dir: Path) -> list[str]:
    return [sys.executable, "-m", "early", "train", *args, "--run-dir", str(run_dir)]


class LocalRunner:
    """Each run an ``early train`` subprocess on this machine, its output in ``train.log``."""

    resumes = True  # a run's directory stays here, so a half-finished run can go on

    def __init__(self, jobs: int, threads: int | None):
        self.slots = jobs
        self.threads = threads  # None: each run's learner chooses
        self._procs: dict[GridRun, subprocess.Popen[bytes]] = {}

    def start(self, run: GridRun, args: list[str], run_dir: Path) -> None:
        env = dict(os.environ)
        if self.threads is not None:
            env["EARLY_TORCH_THREADS"] = str(self.threads)
        with (run_dir / "train.log").open("ab") as log:  # a resumed run's goes on
            # Own session: a Ctrl-C at the terminal reaches only the experiment, which
            # then interrupts each run once (a second SIGINT could break its clean exit).
            self._procs[run] = subprocess.Popen(
                _train_command(args, run_dir),
                stdout=log,
                stderr=subprocess.STDOUT,
                stdin=subprocess.DEVNULL,
                env=env,
                start_new_session=True,
            )

    def finished(self) -> list[tuple[GridRun, int]]:
        done = [
            (run, proc.returncode) for run, proc in self._procs.items() if proc.poll() is not None
        ]
        for run, _ in done:
            del self._procs[run]
        return done

    def running(self) -> list[GridRun]:
        return list(self._procs)

    def stop(self) -> None:
        for proc in self._procs.values():
            proc.send_signal(signal.SIGINT)  # `early train` then writes an "interrupted" summary
        deadline = time.monotonic() + INTERRUPT_GRACE_SECONDS
        for proc in self._procs.values():
            try:
                proc.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        self._procs.clear()


def _train_on_worker(args: list[str], threads: int) -> tuple[int, bytes]:
    """A Ray task: train into a scratch run dir on the worker, return it as a tar.gz.

    Sending the files back means the cluster needs no shared file system; a run
    directory is a few MB (demos, checkpoint).
    """
    with tempfile.TemporaryDirectory(prefix="early-run-") as scratch:
        run_dir = Path(scratch) / "run"
        run_dir.mkdir()
        env = {**os.environ, "EARLY_TORCH_THREADS": str(threads)}
        with (run_dir / "train.log").open("wb") as log:
            code = subprocess.run(
                _train_command(args, run_dir), stdout=log, stderr=subprocess.STDOUT, env=env
            ).returncode
        buffer = io.BytesIO()
        with tarfile.open(fileobj=buffer, mode="w:gz") as archive:
            archive.add(run_dir, arcname=".")
        return code, buffer.getvalue()


class RayRunner:
    """Each run a Ray task (reserving ``threads`` CPUs) on the cluster at ``address``.

    Every node needs this project's environment (``early`` importable), as for
    ``early train --ray-address``; ``address="local"`` starts a Ray on this machine.
    """

    def __init__(self, address: str, jobs: int, threads: int):
        import ray

        if not ray.is_initialized():
            ray.init(
                address=address,
                include_dashboard=False,
                log_to_driver=False,
                configure_logging=False,
            )
        self._ray = ray
        self._task = ray.remote(num_cpus=threads, max_retries=0)(_train_on_worker)
        self.slots = jobs
        self.threads = threads
        self._refs: dict[GridRun, tuple[Any, Path]] = {}

    def start(self, run: GridRun, args: list[str], run_dir: Path) -> None:
        self._refs[run] = (self._task.remote(args, self.threads), run_dir)

    def finished(self) -> list[tuple[GridRun, int]]:
        if not self._refs:
            return []
        refs = [ref for ref, _ in self._refs.values()]
        ready, _ = self._ray.wait(refs, num_returns=len(refs), timeout=0)
        done = []
        for run, (ref, run_dir) in list(self._refs.items()):
            if ref not in ready:
                continue
            del self._refs[run]
            try:
                code, archive = self._ray.get(ref)
            except Exception as error:  # a lost node or worker: the run failed, not the grid
                (run_dir / "train.log").write_text(f"ray task failed: {error}\n")
                done.append((run, 1))
                continue
            with tarfile.open(fileobj=io.BytesIO(archive), mode="r:gz") as tar:
                tar.extractall(run_dir, filter="data")
            done.append((run, code))
        return done

    def running(self) -> list[GridRun]:
        return list(self._refs)

    def stop(self) -> None:
        for ref, _ in self._refs.values():
            self._ray.cancel(ref)  # KeyboardInterrupt in the task; its subprocess is killed
        self._refs.clear()


# --- the grid ----------------------------------------------------------------------------


@dataclass
class ExperimentResult:
    """How the grid went; ``report`` is ``None`` if no run is complete."""

    completed: list[GridRun]  # trained now
    skipped: list[GridRun]  # complete from before
    failed: list[GridRun]  # exited with an error (see their train.log)
    report: ReportFiles | None


@dataclass
class Status:
    """What the progress display is told, every half second while the grid runs."""

    total: int
    done: int
    failed: int
    running: dict[str, int | None]  # run name -> env step reached (None: not known)
    steps: int
    ended: list[EndedRun] = field(default_factory=list)  # since the last status


@dataclass
class EndedRun:
    """A run that has just finished, and one line on how it went (for logs of long grids)."""

    name: str
    completed: bool
    outcome: str  # e.g. "converged at 14000 steps, final success 0.994, 1650 s"


def _outcome(run_dir: Path) -> str:
    """The line ``early experiment`` prints when a run ends, from its summary.json."""
    try:
        summary = json.loads((run_dir / "summary.json").read_text())
    except (OSError, ValueError):
        return f"no summary; see {run_dir / 'train.log'}"
    converge = summary.get("steps_to_converge")
    parts = [f"converged at {converge} steps" if converge is not None else "never converged"]
    if summary.get("final_success_rate") is not None:
        parts.append(f"final success {summary['final_success_rate']:.3f}")
    if summary.get("wall_seconds") is not None:
        parts.append(f"{summary['wall_seconds']:.0f} s")
    return ", ".join(parts)


def _last_env_step(run_dir: Path) -> int | None:
    """The env step of the last evaluation in ``metrics.csv`` (cheap: the file's tail)."""
    path = run_dir / "metrics.csv"
    try:
        with path.open("rb") as file:
            file.seek(max(0, path.stat().st_size - 512))
            lines = file.read().decode(errors="replace").strip().splitlines()
    except OSError:
        return None
    first = lines[-1].split(",")[0] if lines else ""
    return int(first) if first.isdigit() else None


def run_experiment(
    config: ExperimentConfig,
    runner: Runner | None = None,
    on_status: Callable[[Status], None] | None = None,
    command: str | None = None,
) -> ExperimentResult:
    """Train the grid's missing runs, then write the report of all its complete runs.

    Raises :class:`ExperimentError` before starting anything if the grid is invalid
    or a complete run in ``out`` was trained with other options, and
    :class:`ExperimentInterrupted` (after interrupting the runs in flight) on
    Ctrl-C or SIGTERM.
    """
    config.validate()
    grid = config.grid()
    runs_dir = config.runs_dir
    states = {run: run_state(runs_dir / run.name, config.train_args_of(run)) for run in grid}
    conflicts = [run.name for run in grid if states[run] == "conflict"]
    if conflicts:
        raise ExperimentError(
            f"run(s) {', '.join(conflicts)} in {runs_dir} were completed with other train options;"
            " choose another --out, or delete them to redo them"
        )
    skipped = [run for run in grid if states[run] == "complete"]
    todo = [run for run in grid if states[run] != "complete"]
    runs_dir.mkdir(parents=True, exist_ok=True)
    (config.out / "experiment.json").write_text(
        json.dumps(asdict(config), indent=2, default=str) + "\n"
    )
    if runner is None and todo:
        threads = config.threads_per_run()
        if config.ray_address is not None:
            runner = RayRunner(config.ray_address, config.jobs, threads or 1)
        else:
            runner = LocalRunner(config.jobs, threads)

    completed: list[GridRun] = []
    failed: list[GridRun] = []
    ended: list[EndedRun] = []

    def report_status() -> None:
        if on_status is not None and runner is not None:
            running = {r.name: _last_env_step(runs_dir / r.name) for r in runner.running()}
            done = len(skipped) + len(completed)
            on_status(Status(len(grid), done, len(failed), running, config.steps, list(ended)))
        ended.clear()

    pending = list(todo)
    with sigterm_as_interrupt():  # a SIGTERM stops cleanly, like Ctrl-C
        try:
            while pending or (runner is not None and runner.running()):
                while pending and len(runner.running()) < runner.slots:
                    run = pending.pop(0)
                    run_dir = runs_dir / run.name
                    args = config.train_args_of(run)
                    if getattr(runner, "resumes", False) and resumable(run_dir, args):
                        runner.start(run, ["--resume", str(run_dir)], run_dir)
                        continue
                    if run_dir.exists():
                        shutil.rmtree(run_dir)  # half-finished: start again from nothing
                    run_dir.mkdir(parents=True)
                    (run_dir / RUN_MARKER).write_text(json.dumps({"train_args": args}) + "\n")
                    runner.start(run, args, run_dir)
                for run, code in runner.finished():
                    state = run_state(runs_dir / run.name, config.train_args_of(run))
                    ok = code == 0 and state == "complete"
                    (completed if ok else failed).append(run)
                    ended.append(EndedRun(run.name, ok, _outcome(runs_dir / run.name)))
                report_status()
                time.sleep(0.5)
            report_status()
        except KeyboardInterrupt:
            if runner is not None:
                runner.stop()
            raise ExperimentInterrupted(
                f"{len(skipped) + len(completed)} of {len(grid)} runs complete in {runs_dir}"
            ) from None

    finished = [
        runs_dir / r.name
        for r in grid
        if run_state(runs_dir / r.name, config.train_args_of(r)) == "complete"
    ]
    report = None
    if finished:
        title = (
            f"EARLY experiment: {', '.join(config.tasks)}; {', '.join(config.methods)}; "
            f"seeds {', '.join(map(str, config.seeds))}"
        )
        report = write_report(
            finished,
            ReportConfig(out=config.out, title=title, methods=config.methods, command=command),
        )
    return ExperimentResult(completed, skipped, failed, report)
