"""The report of a set of runs: ``summary.csv``, ``report.md`` and its figures.

Runs are grouped by task and method (from each run's ``config.json``); the
table puts the paper's figures (SPEC section 5) beside ours, and the figures are
the paper's Figure 3 (success vs env steps, mean and one sd over seeds), Figure
5 (the demos' start positions on the map) and a box plot of steps-to-converge.
Runs taught by people (``human_demos.csv``, ``task_load.csv``) add a table of
human time and NASA-TLX task load::

    files = write_report(sorted(Path("exp/runs").iterdir()), ReportConfig(out=Path("exp")))
    print(files.report)          # exp/report.md, figures under exp/figures/
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from early.envs import TaskError, load_task, parse_task
from early.summary import (
    TLX_SCALES,
    GroupSummary,
    HumanSummary,
    RunRecord,
    base_method,
    load_runs,
    summarize,
    summarize_human,
    write_summary_csv,
)

__all__ = [
    "PAPER_HUMAN",
    "PAPER_ORDER",
    "PAPER_RESULTS",
    "ReportConfig",
    "ReportFiles",
    "write_report",
]

# The order the paper lists its methods in; methods it does not have follow.
PAPER_ORDER = ("early", "sac-lfd", "ddpg-lfd", "i-arld", "gail", "bc")

# SPEC section 5: the paper's oracle-demonstrator results, 60 demos, 1e5 steps.
PAPER_RESULTS: dict[tuple[str, str], str] = {
    ("nav-1", "early"): "≈40k, expert level",
    ("nav-2", "early"): "expert level",
    ("nav-3", "early"): "expert level",
    ("nav-1", "ddpg-lfd"): "97k",
    ("nav-2", "ddpg-lfd"): "sub-optimal",
    ("nav-3", "ddpg-lfd"): "sub-optimal",
    ("nav-1", "i-arld"): "80k",
    ("nav-2", "i-arld"): "sub-optimal",
    ("nav-3", "i-arld"): "sub-optimal",
    **{
        (task, m): "none within 100k"
        for task in ("nav-1", "nav-2", "nav-3")
        for m in ("gail", "bc")
    },
}


@dataclass(frozen=True)
class PaperHuman:
    """The paper's human study on nav-1 (N=18), SPEC section 5."""

    steps_to_converge_k: float  # thousands of env steps
    steps_to_converge_sd_k: float
    human_minutes: float
    mental_demand: float  # NASA-TLX, 0-20


PAPER_HUMAN: dict[str, PaperHuman] = {
    "early": PaperHuman(53.9, 19.2, 3.22, 4.56),
    "i-arld": PaperHuman(69.1, 20.1, 11.48, 8.33),
    "ddpg-lfd": PaperHuman(93.3, 10.2, 7.07, 9.06),
}


@dataclass
class ReportConfig:
    """Where the report goes and how it is titled.

    ``methods`` fixes the order of methods in tables and figures (default: the
    paper's, then any other in order of appearance); ``command`` is quoted in the
    report so it says how it was made.
    """

    out: Path
    title: str = "EARLY: results"
    methods: Sequence[str] = ()
    command: str | None = None


@dataclass
class ReportFiles:
    """What :func:`write_report` wrote, and the folders it could not read as runs."""

    report: Path
    summary_csv: Path
    figures: list[Path] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    groups: list[GroupSummary] = field(default_factory=list)
    human: list[HumanSummary] = field(default_factory=list)


def write_report(run_paths: Sequence[Path], config: ReportConfig) -> ReportFiles:
    """Read the runs at ``run_paths`` and write ``summary.csv``, ``report.md`` and figures.

    Folders that are not readable runs are skipped and named in ``warnings``;
    :class:`ValueError` if none is readable.
    """
    from early.plots import plot_demo_starts, plot_method_success, plot_steps_to_converge

    runs, warnings = load_runs(run_paths)
    if not runs:
        raise ValueError("no readable run directory among: " + ", ".join(map(str, run_paths)))
    methods = _method_order(runs, config.methods)
    groups = summarize(runs, methods)
    human = summarize_human(runs)
    out = config.out
    out.mkdir(parents=True, exist_ok=True)
    summary_csv = write_summary_csv(groups, out / "summary.csv")

    figures_dir = out / "figures"
    figures: dict[str, list[Path]] = {"success": [], "starts": [], "converge": []}
    for task_name in sorted({r.task for r in runs}):
        task_runs = [r for r in runs if r.task == task_name]
        slug = _slug(task_name)
        figures["success"].append(
            plot_method_success(
                task_runs,
                figures_dir / f"success-{slug}.png",
                methods,
                title=f"{task_name}: success rate (mean ± 1 sd over seeds)",
            )
        )
        task = _task_of(task_runs)
        if task is not None:
            starts = plot_demo_starts(
                task_runs,
                task,
                figures_dir / f"demo-starts-{slug}.png",
                methods,
                title=f"{task_name}: where the demos started",
            )
            if starts is not None:
                figures["starts"].append(starts)
    figures["converge"].append(
        plot_steps_to_converge(groups, figures_dir / "steps-to-converge.png", methods)
    )

    report = out / "report.md"
    report.write_text(_markdown(config, runs, groups, human, figures, warnings, out))
    every = [path for paths in figures.values() for path in paths]
    return ReportFiles(report, summary_csv, every, warnings, groups, human)


def _method_order(runs: Sequence[RunRecord], wanted: Sequence[str]) -> list[str]:
    """The methods present, ``wanted``'s (or the paper's) first; a method's variants together."""
    present = list(dict.fromkeys(r.method for r in runs))
    first = list(wanted) if wanted else list(PAPER_ORDER)
    ordered = [label for m in first for label in present if base_method(label) == m]
    return ordered + [label for label in present if label not in ordered]


def _slug(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", name)


def _task_of(runs: Sequence[RunRecord]):
    """The task's map from a run's ``config.json`` (the map it was trained on), else by name."""
    for run in runs:
        if run.task_map:
            try:
                return parse_task(run.task_map, where=str(run.path / "config.json"))
            except TaskError:
                continue
    try:
        return load_task(runs[0].task)
    except TaskError:
        return None


# --- report.md ---------------------------------------------------------------------------

NONE = "-"  # an empty cell: no figure


def _k(steps: float | None) -> str:
    """Env steps in thousands, as the paper quotes them (``40k``)."""
    return NONE if steps is None else f"{steps / 1000:.1f}k"


def _pm(mean: float | None, sd: float | None, fmt: str = "{:.3f}") -> str:
    if mean is None:
        return NONE
    return fmt.format(mean) + ("" if sd is None else " ± " + fmt.format(sd))


def _results_table(groups: Sequence[GroupSummary]) -> list[str]:
    lines = [
        "| task | method | runs | converged | steps to converge (converged runs) "
        "| mean, never = budget | final success | best success | demos | paper |",
        "| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | --- |",
    ]
    for g in groups:
        stc = "never" if g.converged == 0 else _k(g.steps_to_converge_mean)
        if g.converged and g.steps_to_converge_sd is not None:
            stc += f" ± {_k(g.steps_to_converge_sd)}"
        bound = _k(g.steps_to_converge_mean_never_as_budget)
        if g.converged < g.runs:
            bound = "≥ " + bound  # a never-converged run counted at the budget: a lower bound
        runs = (
            str(g.runs)
            if g.completed == g.runs
            else f"{g.runs} ({g.runs - g.completed} unfinished)"
        )
        lines.append(
            f"| {g.task} | {g.method} | {runs} | {g.converged}/{g.runs} | {stc} | {bound} "
            f"| {_pm(g.final_success_mean, g.final_success_sd)} "
            f"| {_pm(g.best_success_mean, g.best_success_sd)} "
            f"| {_pm(g.demos_used_mean, None, '{:.0f}')} "
            f"| {PAPER_RESULTS.get((g.task, base_method(g.method)), NONE)} |"
        )
    return lines


def _human_tables(human: Sequence[HumanSummary]) -> list[str]:
    lines = [
        "## Human teaching",
        "",
        "Per run (one teaching session each): demo time is the sum of `seconds` in "
        "`human_demos.csv` (request shown to demo accepted), session time the sum of "
        "`session_seconds` in `task_load.csv`. The paper's figures are its nav-1 study "
        "(N=18, SPEC section 5).",
        "",
        "| task | method | runs | demos / run | s / demo | retries / run | demo minutes "
        "| session minutes | steps to converge (converged) | paper: minutes "
        "| paper: steps to converge |",
        "| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for h in human:
        paper = PAPER_HUMAN.get(base_method(h.method)) if h.task == "nav-1" else None
        # Of the taught runs only: the runs a person taught are the ones to set beside
        # the paper's human study.
        if h.converged == 0:
            stc = f"never (0/{h.runs})"
        else:
            stc = _k(h.steps_to_converge_mean)
            if h.steps_to_converge_sd is not None:
                stc += f" ± {_k(h.steps_to_converge_sd)}"
            stc += f" ({h.converged}/{h.runs})"
        paper_minutes, paper_stc = NONE, NONE
        if paper is not None:
            paper_minutes = f"{paper.human_minutes:.2f}"
            paper_stc = f"{paper.steps_to_converge_k:.1f}k ± {paper.steps_to_converge_sd_k:.1f}k"
        lines.append(
            f"| {h.task} | {h.method} | {h.runs} | {_pm(h.demos_mean, None, '{:.1f}')} "
            f"| {_pm(h.seconds_per_demo_mean, None, '{:.1f}')} "
            f"| {_pm(h.retries_mean, None, '{:.1f}')} "
            f"| {_pm(h.demo_minutes_mean, h.demo_minutes_sd, '{:.2f}')} "
            f"| {_pm(h.session_minutes_mean, h.session_minutes_sd, '{:.2f}')} | {stc} "
            f"| {paper_minutes} | {paper_stc} |"
        )
    with_load = [h for h in human if h.responses]
    if with_load:
        header = " | ".join(TLX_SCALES)
        lines += [
            "",
            "NASA-TLX task load (0-20, lower is less load; mean ± sd over the responses in "
            "`task_load.csv`):",
            "",
            f"| task | method | responses | {header} | paper: mental |",
            "| --- | --- | ---: |" + " ---: |" * len(TLX_SCALES) + " ---: |",
        ]
        for h in with_load:
            paper = PAPER_HUMAN.get(base_method(h.method)) if h.task == "nav-1" else None
            scales = " | ".join(_pm(h.tlx_mean[s], h.tlx_sd[s], "{:.2f}") for s in TLX_SCALES)
            lines.append(
                f"| {h.task} | {h.method} | {h.responses} | {scales} "
                f"| {NONE if paper is None else f'{paper.mental_demand:.2f}'} |"
            )
    return [*lines, ""]


def _markdown(
    config: ReportConfig,
    runs: Sequence[RunRecord],
    groups: Sequence[GroupSummary],
    human: Sequence[HumanSummary],
    figures: dict[str, list[Path]],
    warnings: Sequence[str],
    out: Path,
) -> str:
    budgets = sorted({r.steps for r in runs})
    lines = [f"# {config.title}", ""]
    if config.command:
        lines += ["Made by:", "", "```", config.command, "```", ""]
    lines += [
        f"{len(runs)} runs, {len({r.task for r in runs})} task(s), "
        f"{len(groups)} (task, method) groups, step budget "
        + ", ".join(f"{b:,}" for b in budgets)
        + ".",
        "",
        "Steps to converge: the first evaluation within 0.05 of the expert level (the "
        "oracle's success on the same test starts) that holds for the next two evaluations. "
        "The mean ± sd (sample sd) is over the runs that converged; *mean, never = budget* "
        "counts a run that never converged as its step budget, so with any such run it is a "
        "lower bound (≥). Final and best success are mean ± sd over runs. `summary.csv` "
        "holds the same figures unrounded.",
        "",
        *_results_table(groups),
        "",
    ]
    if human:
        lines += _human_tables(human)
    titles = {
        "success": "Success rate against env steps (the paper's Figure 3)",
        "starts": "Where the demos started (the paper's Figure 5)",
        "converge": "Steps to converge per method",
    }
    for kind, paths in figures.items():
        if not paths:
            continue
        lines += [f"## {titles[kind]}", ""]
        lines += [f"![{p.stem}]({p.relative_to(out).as_posix()})" for p in paths]
        lines.append("")
    lines += [
        "## Runs",
        "",
        "| task | method | seed | status | env steps | converged at | final | best | demos | run |",
        "| --- | --- | ---: | --- | ---: | ---: | ---: | ---: | ---: | --- |",
    ]
    for r in runs:
        conv = "never" if r.steps_to_converge is None else f"{r.steps_to_converge:,}"
        lines.append(
            f"| {r.task} | {r.method} | {r.seed} | {r.status} | {r.env_steps:,} | {conv} "
            f"| {_pm(r.final_success_rate, None)} | {_pm(r.best_success_rate, None)} "
            f"| {r.demos_used} | `{r.path}` |"
        )
    if warnings:
        lines += ["", "Skipped (not readable as runs):", ""]
        lines += [f"- {w}" for w in warnings]
    return "\n".join(lines) + "\n"
