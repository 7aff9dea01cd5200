"""Evaluation on a fixed test set of starts, and the expert level it is judged by.

Every method is scored on the same starts of a task, all episodes stepped at once.
Two protocols say which starts and which policy (:data:`PROTOCOLS`):

- ``task``: 1000 starts drawn from the task's own start distribution with
  :data:`EVAL_SEED` (separate from any training seed), the deterministic policy;
- ``reference``: the test set of the paper's published code, for nav-1, nav-2 and
  nav-3 only (:func:`reference_test_starts`), with the stochastic policy.

::

    evaluator = Evaluator(task, episodes=1000, protocol="task")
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
import torch

from early.config import PROTOCOLS
from early.demonstrator import OracleError
from early.envs import BatchedNavEnv, Task
from early.run_dir import write_json_atomic
from early.trajectory import Trajectory

EVAL_SEED = 20_240_613  # fixed, and never used for training
CONVERGENCE_TOLERANCE = 0.05
CONVERGENCE_HOLD = 2  # evaluations after the first that must stay within tolerance

Policy = Callable[[np.ndarray], np.ndarray]


REFERENCE_SEEDS = 10  # the reference test set: seeds 0-9, episodes / 10 starts each
_REFERENCE_X = (0.01, 19.9)  # its start and goal x range (narrower than the map's)
_REFERENCE_BANDS = {"y": (1.0, 8.0), "goal y": (12.0, 19.0)}  # nav-3's start and goal y
# Per task: which coordinates the reference test set draws, the rest being fixed.
_REFERENCE_DRAWN = {
    "nav-1": ("x",),
    "nav-2": ("x", "goal x"),
    "nav-3": ("x", "y", "goal x", "goal y"),
}


class ProtocolError(ValueError):
    """An evaluation protocol that does not exist, or is not defined for this task."""


def protocol_problem(protocol: str, task: Task, episodes: int | None = None) -> str | None:
    """What stops ``protocol`` from scoring ``task`` (on ``episodes`` starts), or ``None``."""
    if protocol not in PROTOCOLS:
        return f"unknown evaluation protocol '{protocol}'; choose one of {', '.join(PROTOCOLS)}"
    if protocol == "reference" and task.name not in _REFERENCE_DRAWN:
        return (
            f"the reference protocol is defined for {', '.join(_REFERENCE_DRAWN)} only, "
            f"not for task '{task.name}'"
        )
    uneven = episodes is not None and (episodes < REFERENCE_SEEDS or episodes % REFERENCE_SEEDS)
    if protocol == "reference" and uneven:
        return (
            f"the reference protocol takes a multiple of {REFERENCE_SEEDS} episodes, got {episodes}"
        )
    return None


def reference_test_starts(task: Task, episodes: int = 1000) -> np.ndarray:
    """The published code's test starts for nav-1, nav-2 or nav-3, float32 ``(episodes, 4)``.

    For each seed 0-9 in order, ``episodes / 10`` starts. Each drawn coordinate
    comes from its own ``default_rng(seed)``, all seeded alike, so within an episode
    they are the same uniform number mapped onto different ranges: on nav-2 the
    goal's x equals the start's x, and on nav-3 the goal is also 11 above the start.
    Every test episode goes straight up past the walls; the task's own starts
    (``protocol="task"``) do not. Coordinates not drawn take the task's fixed value.
    """
    if problem := protocol_problem("reference", task, episodes):
        raise ProtocolError(problem)
    per_seed = episodes // REFERENCE_SEEDS
    drawn = _REFERENCE_DRAWN[task.name]
    ranges = {"x": _REFERENCE_X, "goal x": _REFERENCE_X, **_REFERENCE_BANDS}
    fixed = {"x": task.start.x, "y": task.start.y, "goal x": task.goal.x, "goal y": task.goal.y}
    columns = []
    for name in ("x", "y", "goal x", "goal y"):
        if name in drawn:
            low, high = ranges[name]
            per = [np.random.default_rng(s).uniform(low, high, per_seed) for s in range(10)]
            columns.append(np.concatenate(per))
        else:
            columns.append(np.full(episodes, fixed[name].lo))
    return np.stack(columns, axis=1).astype(np.float32)


def test_starts(
    task: Task, episodes: int = 1000, protocol: str = "task", seed: int = EVAL_SEED
) -> np.ndarray:
    """A protocol's fixed evaluation starts, float32 ``(episodes, 4)``.

    ``task``: drawn from the task's start distribution with ``seed``;
    ``reference``: :func:`reference_test_starts` (``seed`` is not used).
    """
    if problem := protocol_problem(protocol, task):
        raise ProtocolError(problem)
    if protocol == "reference":
        return reference_test_starts(task, episodes)
    return task.sample_initial_states(np.random.default_rng(seed), episodes)


def samples_actions(protocol: str) -> bool:
    """Whether a protocol scores the sampled (stochastic) policy rather than its mean."""
    return protocol == "reference"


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
    """Runs a policy from every test start to the end of its episode, in one batch.

    ``protocol`` picks the starts (:func:`test_starts`); the caller picks the policy
    it asks for (:func:`samples_actions`). A sampling policy draws from torch's
    global generator: each evaluation draws from :data:`EVAL_SEED` and restores the
    generator afterwards, so evaluating never changes what training draws.
    """

    def __init__(
        self, task: Task, episodes: int = 1000, seed: int = EVAL_SEED, protocol: str = "task"
    ):
        self.task = task
        self.protocol = protocol
        self.starts = test_starts(task, episodes, protocol, seed)
        self.env = BatchedNavEnv(task, num_envs=episodes)

    def evaluate(self, policy: Policy, record_paths: bool = False) -> EvalResult:
        """Every test episode to its end; ``record_paths`` keeps where each one went."""
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(EVAL_SEED)
            return self._run(policy, record_paths)

    def _run(self, policy: Policy, record_paths: bool) -> EvalResult:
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
    write_json_atomic(path, {"task": task.name, "episodes": len(starts), "success_rate": rate})
    return rate
