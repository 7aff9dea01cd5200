"""Evaluation on a fixed test set of starts, and the expert level it is judged by.

Every method is scored on the same 1000 starts of a task, drawn with
:data:`EVAL_SEED` (separate from any training seed), with the deterministic
policy, all episodes stepped at once::

    evaluator = Evaluator(task, episodes=1000)
    result = evaluator.evaluate(lambda obs: sac.act(obs, deterministic=True))
    expert = expert_success_rate(task, oracle, evaluator.starts)
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from early.envs import BatchedNavEnv, Task
from early.oracle import OracleError
from early.trajectory import Trajectory

EVAL_SEED = 20_240_613  # fixed, and never used for training
CONVERGENCE_TOLERANCE = 0.05
CONVERGENCE_HOLD = 2  # evaluations after the first that must stay within tolerance

Policy = Callable[[np.ndarray], np.ndarray]


def test_starts(task: Task, episodes: int, seed: int = EVAL_SEED) -> np.ndarray:
    """The task's fixed evaluation starts, float32 ``(episodes, 4)``."""
    return task.sample_initial_states(np.random.default_rng(seed), episodes)


OUTCOMES = ("goal", "crash", "time limit")
"""How a test episode ended, by index: ``EvalResult.outcomes`` holds these indices."""


@dataclass
class EvalResult:
    success_rate: float
    mean_return: float
    mean_length: float
    # Per test episode, in the order of the starts: how it ended (an index of OUTCOMES)
    # and, when asked for, the positions it went through, (steps + 1, episodes, 2).
    starts: np.ndarray | None = None
    outcomes: np.ndarray | None = None
    paths: np.ndarray | None = None

    def outcome_counts(self) -> dict[str, int]:
        """Test episodes per way of ending, e.g. ``{"goal": 912, "crash": 3, ...}``."""
        assert self.outcomes is not None
        counts = np.bincount(self.outcomes, minlength=len(OUTCOMES))
        return {name: int(n) for name, n in zip(OUTCOMES, counts, strict=True)}


class Evaluator:
    """Runs a policy from every test start to the end of its episode, in one batch."""

    def __init__(self, task: Task, episodes: int = 1000, seed: int = EVAL_SEED):
        self.task = task
        self.starts = test_starts(task, episodes, seed)
        self.env = BatchedNavEnv(task, num_envs=episodes)

    def evaluate(self, policy: Policy, record_paths: bool = False) -> EvalResult:
        """Every test episode to its end; ``record_paths`` keeps where each one went."""
        obs = self.env.reset(initial_states=self.starts)
        returns = np.zeros(len(self.starts))
        success = np.zeros(len(self.starts), dtype=bool)
        crashed = np.zeros(len(self.starts), dtype=bool)
        paths = [obs[:, :2].copy()] if record_paths else []
        while not self.env.done.all():
            running = ~self.env.done
            actions = np.zeros((len(obs), 2), dtype=np.float32)
            actions[running] = policy(obs[running])
            obs, rewards, terminated, _ = self.env.step(actions)
            returns += rewards
            success |= terminated & (rewards > 0)
            crashed |= terminated & (rewards <= 0)
            if record_paths:
                paths.append(obs[:, :2].copy())  # ended episodes keep their last position
        outcomes = np.where(success, 0, np.where(crashed, 1, 2)).astype(np.int64)
        return EvalResult(
            success_rate=float(success.mean()),
            mean_return=float(returns.mean()),
            mean_length=float(self.env.steps.mean()),
            starts=self.starts,
            outcomes=outcomes,
            paths=np.stack(paths) if record_paths else None,
        )


def steps_to_converge(
    env_steps: Sequence[int], success_rates: Sequence[float], expert_level: float
) -> int | None:
    """The first evaluation step within tolerance of expert level that stays there.

    "Stays" means the next :data:`CONVERGENCE_HOLD` evaluations are within tolerance
    too; a run whose last evaluations cannot confirm it has not converged.
    """
    good = [rate >= expert_level - CONVERGENCE_TOLERANCE for rate in success_rates]
    for i in range(len(good) - CONVERGENCE_HOLD):
        if all(good[i : i + CONVERGENCE_HOLD + 1]):
            return int(env_steps[i])
    return None


def _cache_dir() -> Path:
    root = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(root) / "early" / "expert"


def expert_success_rate(
    task: Task,
    demonstrate: Callable[[np.ndarray], Trajectory],
    starts: np.ndarray,
    cache_key: str,
    progress: Callable[[int, int], None] | None = None,
) -> float:
    """The demonstrator's success rate on ``starts``: the "expert level".

    Planning 1000 demos takes about 20 s, so the figure is cached per machine under
    ``~/.cache/early/expert`` keyed by task, starts and ``cache_key`` (the
    demonstrator's configuration). A query the oracle cannot answer counts as a failure.
    """
    digest = f"{task.fingerprint}-{hashlib.sha256(starts.tobytes()).hexdigest()[:12]}"
    path = _cache_dir() / f"{digest}-{cache_key}.json"
    if path.is_file():
        return float(json.loads(path.read_text())["success_rate"])
    successes = 0
    for i, start in enumerate(starts):
        # A query the oracle cannot answer is an expert failure, not a crash.
        with contextlib.suppress(OracleError):
            successes += demonstrate(start).success
        if progress is not None:
            progress(i + 1, len(starts))
    rate = successes / len(starts)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps({"task": task.name, "episodes": len(starts), "success_rate": rate}))
    tmp.replace(path)
    return rate
