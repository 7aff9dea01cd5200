"""``early report`` and the statistics behind it, on hand-made run directories of known numbers."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from early.cli import app
from early.demo_store import DemoStore
from early.envs import load_task
from early.run_dir import METRICS_FIELDS, QUERIES_FIELDS
from early.summary import load_run
from early.trajectory import Trajectory

PNG = b"\x89PNG\r\n\x1a\n"
BUDGET = 3000


def make_run(
    root: Path,
    method: str,
    seed: int,
    converge: int | None,
    final: float,
    best: float,
    demos: int,
    task: str = "nav-1",
    **settings: object,
) -> Path:
    """A run directory as `early train` writes it, with the figures and train settings given."""
    path = root / f"{task}-{method}-{seed}"
    path.mkdir(parents=True)
    config = {"task": task, "method": method, "seed": seed, "steps": BUDGET, **settings}
    task_map = load_task(task).to_dict()
    (path / "config.json").write_text(json.dumps({"config": config, "task": task_map}))
    summary = {
        "task": task,
        "method": method,
        "seed": seed,
        "status": "completed",
        "env_steps": BUDGET,
        "demos_used": demos,
        "expert_success_rate": 1.0,
        "final_success_rate": final,
        "best_success_rate": best,
        "steps_to_converge": converge,
        "wall_seconds": 10.0,
    }
    (path / "summary.json").write_text(json.dumps(summary))
    with (path / "metrics.csv").open("w", newline="") as file:
        writer = csv.DictWriter(file, fieldnames=METRICS_FIELDS)
        writer.writeheader()
        for step, rate in ((1000, best / 2), (2000, best), (3000, final)):
            writer.writerow({"env_step": step, "success_rate": rate, "demos_used": demos})
    with (path / "queries.csv").open("w", newline="") as file:
        writer = csv.DictWriter(file, fieldnames=QUERIES_FIELDS)
        writer.writeheader()
        for i in range(demos):
            writer.writerow({"query_id": f"q{i:04d}", "x": 1.0 + 0.3 * i, "y": 4.0})
    return path


@pytest.fixture()
def runs(tmp_path: Path) -> list[Path]:
    """nav-1: early x3 (converged at 1000 and 2000, one never), sac x1 (never)."""
    root = tmp_path / "runs"
    return [
        make_run(root, "early", 0, 1000, final=0.9, best=1.0, demos=60),
        make_run(root, "early", 1, 2000, final=0.8, best=0.9, demos=60),
        make_run(root, "early", 2, None, final=0.4, best=0.5, demos=40),
        make_run(root, "sac", 0, None, final=0.0, best=0.1, demos=0),
    ]


def run_report(paths: list[Path], out: Path) -> str:
    result = CliRunner().invoke(app, ["report", *map(str, paths), "--out", str(out)])
    assert result.exit_code == 0, result.output
    return result.output


def read_summary(out: Path) -> dict[str, dict[str, str]]:
    return {row["method"]: row for row in csv.DictReader((out / "summary.csv").open())}


def test_summary_statistics_match_the_hand_computed_ones(runs: list[Path], tmp_path: Path):
    out = tmp_path / "report"
    run_report(runs, out)
    rows = read_summary(out)
    early, sac = rows["early"], rows["sac"]
    assert (early["task"], early["runs"], early["completed"], early["converged"]) == (
        "nav-1",
        "3",
        "3",
        "2",
    )
    # Over the converged runs: mean (1000 + 2000) / 2, sample sd sqrt(2 * 500^2 / 1).
    assert float(early["steps_to_converge_mean"]) == pytest.approx(1500)
    assert float(early["steps_to_converge_sd"]) == pytest.approx(math.sqrt(500_000), rel=1e-5)
    # The never-converged run counted at the budget of 3000.
    assert float(early["steps_to_converge_mean_never_as_budget"]) == pytest.approx(2000)
    assert float(early["final_success_mean"]) == pytest.approx(0.7)
    assert float(early["final_success_sd"]) == pytest.approx(np.std([0.9, 0.8, 0.4], ddof=1))
    assert float(early["best_success_mean"]) == pytest.approx(0.8)
    assert float(early["best_success_sd"]) == pytest.approx(np.std([1.0, 0.9, 0.5], ddof=1))
    assert float(early["demos_used_mean"]) == pytest.approx(160 / 3, rel=1e-5)
    assert early["seeds"] == "0 1 2"
    # One run that never converged: no mean or sd over converged runs, budget as the bound.
    assert (sac["runs"], sac["converged"]) == ("1", "0")
    assert sac["steps_to_converge_mean"] == "" and sac["steps_to_converge_sd"] == ""
    assert float(sac["steps_to_converge_mean_never_as_budget"]) == BUDGET
    assert sac["final_success_sd"] == ""  # the sd of one run is undefined, not 0


def test_report_writes_table_and_figures(runs: list[Path], tmp_path: Path):
    out = tmp_path / "report"
    run_report(runs, out)
    for name in ("success-nav-1.png", "demo-starts-nav-1.png", "steps-to-converge.png"):
        figure = out / "figures" / name
        assert figure.read_bytes()[:8] == PNG, name
        assert f"(figures/{name})" in (out / "report.md").read_text()
    report = (out / "report.md").read_text()
    assert "| nav-1 | early | 3 | 2/3 | 1.5k ± 0.7k | ≥ 2.0k | 0.700 ± 0.265 |" in report
    assert "≈40k, expert level" in report  # the paper's figure beside ours
    assert "| nav-1 | sac | 1 | 0/1 | never | ≥ 3.0k |" in report
    assert "Human teaching" not in report


def test_runs_of_one_method_with_other_settings_are_told_apart(tmp_path: Path):
    plain, variant = tmp_path / "plain", tmp_path / "variant"
    runs = [
        make_run(plain, "early", 0, 1000, final=1.0, best=1.0, demos=60, distinct_queries=False),
        make_run(plain, "early", 1, 2000, final=1.0, best=1.0, demos=60, distinct_queries=False),
        make_run(variant, "early", 0, None, final=0.2, best=0.3, demos=60, distinct_queries=True),
        make_run(plain, "sac", 0, None, final=0.0, best=0.1, demos=0, distinct_queries=False),
    ]
    out = tmp_path / "report"
    run_report(runs, out)
    rows = read_summary(out)
    # Never pooled: each setting of the early runs is its own row; sac's runs agree.
    assert set(rows) == {"early (distinct_queries=False)", "early (distinct_queries=True)", "sac"}
    assert rows["early (distinct_queries=False)"]["seeds"] == "0 1"
    assert rows["early (distinct_queries=True)"]["converged"] == "0"
    report = (out / "report.md").read_text()
    # Both keep the paper's EARLY figure beside them, and the seeds alone make no variant.
    assert "| nav-1 | early (distinct_queries=True) | 1 | 0/1 |" in report
    assert report.count("≈40k, expert level") == 2


def test_a_baselines_own_settings_tell_apart_only_runs_of_that_baseline(tmp_path: Path):
    # DDPG-LfD's discount follows SAC's default; SAC-LfD never reads it.
    runs = [
        make_run(tmp_path / folder, method, seed, 1000, 1.0, 1.0, 60, ddpg_lfd={"gamma": gamma})
        for method in ("sac-lfd", "ddpg-lfd")
        for folder, seed, gamma in (("a", 0, 0.99), ("b", 1, 0.95))
    ]
    out = tmp_path / "report"
    run_report(runs, out)
    rows = read_summary(out)
    assert set(rows) == {
        "sac-lfd",
        "ddpg-lfd (ddpg_lfd.gamma=0.95)",
        "ddpg-lfd (ddpg_lfd.gamma=0.99)",
    }
    assert rows["sac-lfd"]["seeds"] == "0 1"


def test_report_takes_a_folder_of_runs_and_skips_unfinished_ones(runs: list[Path], tmp_path):
    unfinished = runs[0].parent / "nav-1-early-9"
    unfinished.mkdir()
    (unfinished / "config.json").write_text("{}")  # started, no summary yet
    out = tmp_path / "report"
    output = run_report([runs[0].parent], out)
    assert "nav-1-early-9" in " ".join(output.split())
    assert read_summary(out)["early"]["runs"] == "3"


def test_demo_starts_come_from_the_demo_store_without_touching_it(runs: list[Path]):
    run = runs[0]
    store = DemoStore(run / "demos.sqlite")
    for i, x in enumerate((2.0, 7.5)):
        observations = np.array([[x, 4.0, 10.0, 16.0], [x, 4.5, 10.0, 16.0]], dtype=np.float32)
        demo = Trajectory(
            observations,
            np.zeros((1, 2), np.float32),
            np.zeros(1, np.float32),
            terminated=False,
            truncated=True,
        )
        store.add(f"u{i}", demo, env_step=0, source="rrt")
    store.close()
    files = sorted(p.name for p in run.iterdir())
    starts = load_run(run).demo_starts
    np.testing.assert_array_equal(starts, [[2.0, 4.0], [7.5, 4.0]])  # not queries.csv's 60
    assert sorted(p.name for p in run.iterdir()) == files  # no -wal/-shm left by the reader


def write_human(run: Path, seconds: list[float], retries: list[int], load: list[dict]) -> None:
    with (run / "human_demos.csv").open("w", newline="") as file:
        writer = csv.writer(file)
        writer.writerow(["query_id", "station_id", "seconds", "retries"])
        for i, (s, r) in enumerate(zip(seconds, retries, strict=True)):
            writer.writerow([f"q{i:04d}", "station-1", s, r])
    fields = ["station_id", "session_seconds", "demos", "mental", "physical", "temporal",
              "performance", "effort", "frustration"]  # fmt: skip
    with (run / "task_load.csv").open("w", newline="") as file:
        writer = csv.DictWriter(file, fieldnames=fields)
        writer.writeheader()
        for row in load:
            writer.writerow({"station_id": "station-1", "demos": len(seconds), **row})


def tlx(mental: float, session: float) -> dict:
    scales = dict.fromkeys(("physical", "temporal", "performance", "effort", "frustration"), 2)
    return {"session_seconds": session, "mental": mental, **scales}


def test_human_tables_appear_with_human_data(runs: list[Path], tmp_path: Path):
    # Two taught early runs (seeds 1 and 2: converged at 2000, and never): 3 and 5 min of
    # demos, sessions of 4 and 6 min, mental demand 4 and 6. Seed 0 was not taught.
    write_human(runs[1], [60, 60, 60], [0, 1, 0], [tlx(4, 240)])
    write_human(runs[2], [100, 100, 100], [2, 0, 0], [tlx(6, 360)])
    out = tmp_path / "report"
    run_report(runs, out)
    report = (out / "report.md").read_text()
    assert "## Human teaching" in report
    # demos/run 3, s/demo 80, retries/run 1.5, minutes 4 ± 1.41, session length 5 ± 1.41,
    # converged 1 of the 2 taught runs at 2000, and the paper's 3.22 minutes and 53.9k
    # steps for EARLY beside them.
    assert (
        "| nav-1 | early | 2 | 3.0 | 80.0 | 1.5 | 4.00 ± 1.41 | 5.00 ± 1.41 | 2.0k (1/2) "
        "| 3.22 | 53.9k ± 19.2k |" in report
    )
    assert "| nav-1 | early | 2 | 5.00 ± 1.41 | 2.00 ± 0.00 |" in report  # TLX: mental, physical
    assert report.rstrip().count("| 4.56 |") == 1  # the paper's mental demand for EARLY
    assert "| nav-1 | sac |" not in report.split("## Human teaching")[1].split("## ")[0]
