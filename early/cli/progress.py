"""Progress as people and logs see it: a run's bars or lines, an experiment's grid."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from rich.progress import BarColumn, Progress, TaskProgressColumn, TextColumn, TimeRemainingColumn

from early.cli.shared import console

if TYPE_CHECKING:
    from early.learner import Progress as LearnerProgress


def _duration(seconds: float) -> str:
    """``1h02m``, ``3m05s`` or ``42s``: an ETA that reads at a glance."""
    seconds = max(0, round(seconds))
    hours, rest = divmod(seconds, 3600)
    minutes, secs = divmod(rest, 60)
    if hours:
        return f"{hours}h{minutes:02d}m"
    return f"{minutes}m{secs:02d}s" if minutes else f"{secs}s"


class TrainProgress:
    """The learner's :class:`early.learner.Progress` reports, for a person or a log.

    On a terminal, rich bars: the expert level's counts the test starts planned,
    training's the environment steps. Elsewhere (a pipe, a file, a batch job) one
    plain line per evaluation, which a log keeps and ``grep`` reads.
    """

    def __init__(self, eval_every: int = 1, plain: bool | None = None) -> None:
        self.plain = not console.is_terminal if plain is None else plain
        self.eval_every = max(1, eval_every)
        self.last_line: int | None = None  # the evaluation the last plain line reported
        self.note = ""  # the last note a plain line said
        self.expert_started = False
        self.bar = Progress(
            TextColumn("[bold]{task.description}"),
            BarColumn(),
            TaskProgressColumn(),
            TextColumn("{task.completed:>7.0f}/{task.total:.0f} {task.fields[unit]}"),
            TextColumn("{task.fields[detail]}"),
            TimeRemainingColumn(),
            console=console,
            disable=self.plain,
        )
        self.expert = self.bar.add_task(
            "expert level", total=1, visible=False, unit="starts planned", detail=""
        )
        self.job = self.bar.add_task("training", total=1, visible=False, unit="steps", detail="")

    def __enter__(self) -> TrainProgress:
        self.bar.__enter__()
        return self

    def __exit__(self, *exc: object) -> None:
        self.bar.__exit__(*exc)

    def __call__(self, report: LearnerProgress) -> None:
        if report.phase == "expert":
            if self.plain and not self.expert_started:
                console.print(
                    f"expert level: planning the demonstrator's paths from "
                    f"{report.total_steps} test starts (cached afterwards)",
                    soft_wrap=True,
                )
            self.expert_started = True
            self.bar.update(
                self.expert, visible=True, total=report.total_steps, completed=report.env_step
            )
            return
        success = "-" if report.success_rate is None else f"{report.success_rate:.3f}"
        demos = f"{report.demos_used}/{report.demo_budget}"
        speed = f"{report.steps_per_second:.0f}"
        self.bar.update(
            self.job,
            visible=True,
            total=report.total_steps,
            completed=report.env_step,
            detail=f"success {success}  demos {demos}  {speed} steps/s"
            + (f"  [red]{report.note}[/red]" if report.note else ""),
        )
        if self.plain:
            self._line(report, success, demos)
            if report.note and not self.note:  # at once: a stuck run has no evaluations
                console.print(f"step {report.env_step}: {report.note}", soft_wrap=True)
            self.note = report.note

    def _line(self, report: LearnerProgress, success: str, demos: str) -> None:
        """One line per evaluation: distributed runs report more often than they evaluate."""
        evaluation = report.env_step // self.eval_every
        if report.success_rate is None or evaluation == self.last_line:
            return
        self.last_line = evaluation
        left = report.total_steps - report.env_step
        eta = _duration(left / report.steps_per_second) if report.steps_per_second > 0 else "?"
        console.print(
            f"step {report.env_step}/{report.total_steps}  success {success}  demos {demos}  "
            f"{report.steps_per_second:.0f} steps/s  ETA {eta}",
            soft_wrap=True,
            highlight=False,
        )


class ExperimentProgress:
    """The grid's progress bar, plus one bar per run in flight (its last evaluation)."""

    def __init__(self) -> None:
        self.bar = Progress(
            TextColumn("[bold]{task.description:<28}"),
            BarColumn(),
            TaskProgressColumn(),
            TextColumn("{task.fields[detail]}"),
            TimeRemainingColumn(),
            console=console,
        )
        self.grid = self.bar.add_task("grid", total=1, detail="")
        self.rows: dict[str, Any] = {}

    def __enter__(self) -> ExperimentProgress:
        self.bar.__enter__()
        return self

    def __exit__(self, *exc: object) -> None:
        self.bar.__exit__(*exc)

    def __call__(self, status: Any) -> None:
        failed = f", [red]{status.failed} failed[/red]" if status.failed else ""
        # Runs in flight count by their share of steps, so the grid's time left moves too.
        partial = sum((step or 0) / status.steps for step in status.running.values())
        self.bar.update(
            self.grid,
            total=status.total,
            completed=status.done + partial,
            detail=f"{status.done}/{status.total} runs{failed}",
        )
        for run in status.ended:  # a line per run, kept in logs where no bar is drawn
            word = "done" if run.completed else "[red]failed[/red]"
            self.bar.console.print(f"{word} {run.name}: {run.outcome}", soft_wrap=True)
        for name in [n for n in self.rows if n not in status.running]:
            self.bar.remove_task(self.rows.pop(name))
        for name, step in status.running.items():
            if name not in self.rows:
                self.rows[name] = self.bar.add_task(name, total=status.steps, detail="starting")
            detail = "starting" if step is None else f"{step}/{status.steps} steps"
            self.bar.update(self.rows[name], completed=step or 0, detail=detail)
