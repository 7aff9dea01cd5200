"""Learning runs. CI runs the short one; the full reproduction is ``pytest -m slow``."""

from __future__ import annotations

from pathlib import Path

import pytest

from early.config import TrainConfig
from early.train import train


@pytest.fixture(autouse=True)
def private_cache(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))


def test_short_early_run_spends_its_budget_and_starts_learning(tmp_path: Path):
    """6000 steps: EARLY asks for its whole budget of 20 demos, never more, and the policy
    starts to succeed (60 demos take 7 000-10 000 steps on the defaults)."""
    config = TrainConfig(
        task="nav-1", method="early", steps=6000, seed=0, eval_episodes=200, demo_budget=20
    )
    summary = train(config, tmp_path / "run")
    assert summary["demos_used"] == 20
    assert summary["expert_success_rate"] >= 0.995
    assert summary["best_success_rate"] > 0.0


@pytest.mark.slow
def test_full_nav1_early_reaches_expert_level(tmp_path: Path):
    """The paper's nav-1 claim: EARLY converges to expert level within 1e5 steps."""
    config = TrainConfig(task="nav-1", method="early", steps=100_000, seed=0)
    summary = train(config, tmp_path / "run")
    assert summary["steps_to_converge"] is not None
    assert summary["demos_used"] <= 60
