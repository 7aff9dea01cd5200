"""Plots a person would rather look at than read: learning curves and demo starts."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only; never needs a display
import matplotlib.pyplot as plt

from early.envs import Task
from early.run_dir import read_csv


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
