"""Plots a person would rather look at than read: learning curves, demo starts, failures."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib
import matplotlib.ticker

matplotlib.use("Agg")  # files only; never needs a display
import matplotlib.pyplot as plt
import numpy as np

from early.envs import Task
from early.evaluate import CONVERGENCE_TOLERANCE, OUTCOMES, EvalResult
from early.run_dir import read_csv
from early.summary import GroupSummary, RunRecord


def draw_map(ax: plt.Axes, task: Task) -> None:
    """The task's walls, border and goal region on ``ax``, in map units."""
    width, height = task.size
    ax.plot([0, width, width, 0, 0], [0, 0, height, height, 0], color="0.2", lw=1.5)
    for (x1, y1), (x2, y2) in task.walls:
        ax.plot([x1, x2], [y1, y2], color="0.15", lw=3, solid_capstyle="butt")
    goal = task.goal
    if goal.x.lo == goal.x.hi and goal.y.lo == goal.y.hi:
        ax.add_patch(
            plt.Circle((goal.x.lo, goal.y.lo), task.goal_radius, color="tab:green", alpha=0.5)
        )
    else:
        ax.add_patch(
            plt.Rectangle(
                (goal.x.lo, goal.y.lo),
                goal.x.hi - goal.x.lo,
                max(goal.y.hi - goal.y.lo, 0.15),
                color="tab:green",
                alpha=0.3,
            )
        )
    ax.set_xlim(-0.5, width + 0.5)
    ax.set_ylim(-0.5, height + 0.5)
    ax.set_aspect("equal")


def plot_learning_curve(run_path: Path) -> Path | None:
    """``learning_curve.png`` in the run directory: success rate and demos vs env steps."""
    import json

    metrics_path = run_path / "metrics.csv"
    if not metrics_path.is_file():
        return None
    rows = read_csv(metrics_path)
    if not rows:
        return None
    summary_path = run_path / "summary.json"
    summary = json.loads(summary_path.read_text()) if summary_path.is_file() else {}
    steps = [int(r["env_step"]) for r in rows]
    success = [float(r["success_rate"]) for r in rows]
    demos = [int(r["demos_used"]) for r in rows]
    fig, ax = plt.subplots(figsize=(7, 4))
    ax.plot(steps, success, color="tab:blue", label="success rate")
    expert = summary.get("expert_success_rate")
    if expert is not None:
        ax.axhline(expert, color="tab:green", ls="--", lw=1, label="expert level")
    converged = summary.get("steps_to_converge")
    if converged is not None:
        ax.axvline(converged, color="tab:red", ls=":", lw=1, label=f"converged at {converged}")
    ax.set_xlabel("environment steps")
    ax.set_ylabel("success rate (test starts)")
    ax.set_ylim(-0.02, 1.02)
    ax2 = ax.twinx()
    ax2.plot(steps, demos, color="tab:orange", lw=1, alpha=0.7, label="demos used")
    ax2.set_ylabel("demos used")
    lines = ax.get_legend_handles_labels()[0] + ax2.get_legend_handles_labels()[0]
    labels = ax.get_legend_handles_labels()[1] + ax2.get_legend_handles_labels()[1]
    ax.legend(lines, labels, loc="lower right", fontsize=8)
    title = f"{summary.get('task', '')} {summary.get('method', '')} seed {summary.get('seed', '')}"
    ax.set_title(title.strip())
    fig.tight_layout()
    out = run_path / "learning_curve.png"
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def plot_success_curves(runs: dict[str, Path], out: Path, title: str = "") -> Path:
    """Success rate against env steps for several runs, one line each (``label -> run dir``)."""
    fig, ax = plt.subplots(figsize=(10, 4.5))
    for label, run_path in runs.items():
        rows = read_csv(run_path / "metrics.csv")
        ax.plot(
            [int(r["env_step"]) for r in rows],
            [float(r["success_rate"]) for r in rows],
            label=label,
            lw=1.3,
        )
    ax.axhline(0.95, color="0.5", ls=":", lw=1, label="expert level - 0.05")
    ax.set_xlabel("environment steps")
    ax.set_ylabel("success rate (test starts)")
    ax.set_ylim(-0.02, 1.02)
    ax.set_title(title)
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0))  # beside, not over
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


# Figures over many runs (``early report`` / ``early experiment``): each takes the runs'
# records from early.summary, so any set of run directories can be drawn the same way.


# Env steps as the paper quotes them: 40k, not 4e4 with an offset label.
_THOUSANDS = matplotlib.ticker.FuncFormatter(lambda v, _: f"{v / 1000:g}k" if v else "0")


def method_colors(methods: Sequence[str]) -> dict[str, str]:
    """A fixed colour per method, so one method looks the same in every figure."""
    palette = [f"tab:{c}" for c in ("blue", "orange", "green", "red", "purple", "brown")]
    palette += [f"tab:{c}" for c in ("pink", "gray", "olive", "cyan")]
    return {method: palette[i % len(palette)] for i, method in enumerate(methods)}


def _mean_curve(runs: Sequence[RunRecord]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Steps, mean and sd of success over runs, at every evaluation step any run reached.

    A run that stopped early simply stops contributing; the sd of one run is 0.
    """
    by_step: dict[int, list[float]] = {}
    for run in runs:
        for step, rate in zip(run.curve_steps, run.curve_success, strict=True):
            by_step.setdefault(step, []).append(rate)
    steps = np.array(sorted(by_step))
    values = [np.array(by_step[s]) for s in steps]
    mean = np.array([v.mean() for v in values])
    sd = np.array([v.std(ddof=1) if len(v) > 1 else 0.0 for v in values])
    return steps, mean, sd


def plot_method_success(
    runs: Sequence[RunRecord], out: Path, methods: Sequence[str], title: str = ""
) -> Path:
    """Success rate vs env steps, a line per method (mean over seeds) and a band of one sd.

    The paper's Figure 3 for one task; ``methods`` fixes the order and colours.
    """
    colors = method_colors(methods)
    fig, ax = plt.subplots(figsize=(8, 4.5))
    for method in methods:
        group = [r for r in runs if r.method == method and r.curve_steps]
        if not group:
            continue
        steps, mean, sd = _mean_curve(group)
        color = colors[method]
        ax.plot(steps, mean, color=color, lw=1.8, label=f"{method} (n={len(group)})")
        ax.fill_between(
            steps, np.clip(mean - sd, 0, 1), np.clip(mean + sd, 0, 1), color=color, alpha=0.18, lw=0
        )
    experts = [r.expert_success_rate for r in runs if r.expert_success_rate is not None]
    if experts:
        expert = float(np.mean(experts))
        ax.axhline(expert, color="0.25", ls="--", lw=1, label=f"expert level ({expert:.2f})")
        ax.axhspan(expert - CONVERGENCE_TOLERANCE, expert, color="0.5", alpha=0.08, lw=0)
    ax.set_xlabel("environment steps")
    ax.set_ylabel("success rate (test starts)")
    ax.set_ylim(-0.02, 1.04)
    ax.set_xlim(left=0)
    ax.xaxis.set_major_formatter(_THOUSANDS)
    ax.grid(alpha=0.25)
    ax.set_title(title)
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0), frameon=False)
    fig.tight_layout()
    return _save(fig, out)


def _draw_start_region(ax: plt.Axes, task: Task) -> None:
    start = task.start
    ax.add_patch(
        plt.Rectangle(
            (start.x.lo, start.y.lo),
            start.x.hi - start.x.lo,
            max(start.y.hi - start.y.lo, 0.15),  # a fixed y still shows as a thin band
            color="tab:blue",
            alpha=0.15,
            lw=0,
        )
    )


def plot_demo_starts(
    runs: Sequence[RunRecord], task: Task, out: Path, methods: Sequence[str], title: str = ""
) -> Path | None:
    """Where the demos each method used started, on the task's map: one panel per method.

    The paper's Figure 5. Seeds have their own marker colour; the light band is the
    task's start distribution, the green disc the goal. Methods that used no demo
    get no panel; ``None`` if none did.
    """
    shown = [m for m in methods if any(len(r.demo_starts) for r in runs if r.method == m)]
    if not shown:
        return None
    cols = min(3, len(shown))
    rows = (len(shown) + cols - 1) // cols
    width = max(3.6 * cols, 4.6)  # room for the title's notes over a single panel
    fig, axes = plt.subplots(rows, cols, figsize=(width, 3.7 * rows + 0.3), squeeze=False)
    seeds = sorted({r.seed for r in runs})
    seed_colors = {
        s: plt.get_cmap("viridis")(0.85 * i / max(len(seeds) - 1, 1)) for i, s in enumerate(seeds)
    }
    # On a task whose starts share one y (nav-1: a line), the seeds' dots would hide
    # each other; each seed then gets its own row just around that line, said in the title.
    stacked = task.start.y.lo == task.start.y.hi
    offsets = {s: (i - (len(seeds) - 1) / 2) * 0.8 if stacked else 0.0 for i, s in enumerate(seeds)}
    repeated = False
    for ax, method in zip(axes.flat, shown, strict=False):
        _draw_start_region(ax, task)
        draw_map(ax, task)
        group = [r for r in runs if r.method == method]
        for run in group:
            if len(run.demo_starts):
                # EARLY may ask for the same start again: one dot per start, its area
                # growing with the demos from it, or repeats would hide in one dot.
                starts, counts = np.unique(run.demo_starts.round(3), axis=0, return_counts=True)
                repeated |= bool((counts > 1).any())
                ax.scatter(
                    starts[:, 0],
                    starts[:, 1] + offsets[run.seed],
                    s=14 * counts,
                    color=seed_colors[run.seed],
                    alpha=0.7,
                    lw=0,
                    label=f"seed {run.seed}",
                )
        total = sum(len(r.demo_starts) for r in group)
        runs_word = "run" if len(group) == 1 else "runs"
        ax.set_title(f"{method}: {total} demos, {len(group)} {runs_word}", fontsize=9)
        ax.set_xticks([])
        ax.set_yticks([])
        for spine in ax.spines.values():
            spine.set_visible(False)  # the map draws its own border
    for ax in list(axes.flat)[len(shown) :]:
        ax.axis("off")
    # One legend entry per seed, at one size (the dots' sizes vary with repeats).
    handles = [
        plt.Line2D([], [], marker="o", ls="", color=seed_colors[s], label=f"seed {s}")
        for s in seeds
    ]
    fig.legend(handles=handles, loc="lower center", ncol=min(len(handles), 6), fontsize=8,
               frameon=False)  # fmt: skip
    notes = ["seeds drawn in rows around the start line"] if stacked and len(seeds) > 1 else []
    if repeated:
        notes.append("dot area: demos from that start")
    fig.suptitle("\n".join([title, *notes]), fontsize=9)
    fig.tight_layout(rect=(0, 0.06, 1, 1), h_pad=1.5)
    return _save(fig, out)


def plot_steps_to_converge(
    groups: Sequence[GroupSummary], out: Path, methods: Sequence[str], title: str = ""
) -> Path:
    """Steps-to-converge per method as a box plot, one panel per task.

    Each run is a dot over its method's box (of the runs that converged); runs that
    never converged are crosses at the step budget, counted under the method's name.
    """
    tasks = sorted({g.task for g in groups})
    colors = method_colors(methods)
    # Tasks side by side while that stays readable, else one row of panels each.
    side = len(tasks) * len(methods) <= 8
    shape = (1, len(tasks)) if side else (len(tasks), 1)
    width = max(4.5, 0.95 * len(methods) + 1.6)
    size = (width * len(tasks), 4.2) if side else (width, 3.4 * len(tasks))
    fig, axes = plt.subplots(*shape, figsize=size, squeeze=False)
    rng = np.random.default_rng(0)  # jitter only; fixed so the figure is reproducible
    for ax, task in zip(axes.flat, tasks, strict=True):
        row = {g.method: g for g in groups if g.task == task}
        order = [m for m in methods if m in row]
        budget = max(row[m].steps_budget for m in order)
        converged = [[float(s) for s in row[m].steps_to_converge if s is not None] for m in order]
        positions = np.arange(1, len(order) + 1)
        boxes = ax.boxplot(
            [c if c else [np.nan] for c in converged],
            positions=positions,
            widths=0.55,
            patch_artist=True,
            showfliers=False,
            medianprops={"color": "0.1"},
        )
        for patch, method in zip(boxes["boxes"], order, strict=True):
            patch.set_facecolor(colors[method])
            patch.set_alpha(0.35)
        for pos, method, values in zip(positions, order, converged, strict=True):
            jitter = rng.uniform(-0.12, 0.12, size=len(values))
            ax.scatter(pos + jitter, values, s=18, color=colors[method], zorder=3)
            never = sum(s is None for s in row[method].steps_to_converge)
            if never:
                ax.scatter(
                    pos + rng.uniform(-0.12, 0.12, size=never),
                    [budget] * never,
                    marker="x",
                    s=30,
                    color=colors[method],
                    zorder=3,
                )
        ax.axhline(budget, color="0.5", ls=":", lw=1)
        ax.text(
            0.02,
            budget,
            " budget: x = never",
            va="bottom",
            fontsize=7,
            color="0.35",
            transform=ax.get_yaxis_transform(),
        )
        labels = [f"{m}\n{row[m].converged}/{row[m].runs}" for m in order]
        ax.set_xticks(positions, labels, fontsize=8)
        ax.set_ylim(0, budget * 1.08)
        ax.yaxis.set_major_formatter(_THOUSANDS)
        ax.set_ylabel("steps to converge")
        ax.set_title(task)
        ax.grid(axis="y", alpha=0.25)
    fig.suptitle(title or "steps to converge (converged / runs)", fontsize=10)
    fig.tight_layout()
    return _save(fig, out)


OUTCOME_COLORS = {"goal": "tab:green", "crash": "tab:red", "time limit": "tab:orange"}


def plot_eval_outcomes(
    result: EvalResult, task: Task, out: Path, title: str = "", max_paths: int = 40
) -> Path:
    """Where a policy fails: each test start coloured by how its episode ended.

    The paths of up to ``max_paths`` failed episodes are drawn (a cross where each
    ended), so a crash into one wall or a stop short of the goal shows as a bundle.
    ``result`` must come from ``Evaluator.evaluate(policy, record_paths=True)``.
    """
    if result.outcomes is None or result.starts is None or result.paths is None:
        raise ValueError("plot_eval_outcomes needs an evaluation with record_paths=True")
    fig, ax = plt.subplots(figsize=(6.4, 6.4 * task.size[1] / task.size[0] + 0.9))
    _draw_start_region(ax, task)
    draw_map(ax, task)
    failed = np.flatnonzero(result.outcomes != 0)
    for episode in failed[:max_paths]:
        color = OUTCOME_COLORS[OUTCOMES[result.outcomes[episode]]]
        path = result.paths[:, episode]
        ax.plot(path[:, 0], path[:, 1], color=color, lw=0.7, alpha=0.6)
        ax.plot(*path[-1], marker="x", color=color, ms=5, mew=1.2)
    counts = result.outcome_counts()
    for index, name in enumerate(OUTCOMES):  # successes first, so failures lie on top
        starts = result.starts[result.outcomes == index]
        ax.scatter(
            starts[:, 0],
            starts[:, 1],
            s=6 if name == "goal" else 14,
            color=OUTCOME_COLORS[name],
            alpha=0.35 if name == "goal" else 0.9,
            lw=0,
            label=f"{name}: {counts[name]}",
        )
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.02), ncol=3, fontsize=8, frameon=False)
    ax.set_xticks([])
    ax.set_yticks([])
    for spine in ax.spines.values():
        spine.set_visible(False)
    shown = min(len(failed), max_paths)
    note = f"{len(result.outcomes)} test starts; paths of {shown} of {len(failed)} failures"
    ax.set_title("\n".join(t for t in (title, note) if t), fontsize=9)
    fig.tight_layout()
    return _save(fig, out)


def _save(fig: plt.Figure, out: Path) -> Path:
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return out
