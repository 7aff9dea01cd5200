"""Environment steps per second: the batched numpy env against gymnasium's SyncVectorEnv.

Both step B = 1000 nav-1 episodes with the same uniform random actions, restarting
episodes as they end (the vector env by its autoreset, the batched env by a masked
reset), in alternating rounds in this one process, and the medians are compared.
Then the learner's 1000-episode evaluation (an untrained policy, so most episodes
run to the step limit) is timed whole, with the share spent in the policy::

    python bench/env_steps.py
    python bench/env_steps.py --envs 1000 --steps 50 --rounds 7

The last line is ``batched/SyncVectorEnv at B=1000: R.Rx ...``.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import gymnasium as gym
import numpy as np
import torch

import early  # noqa: F401  (registers the early/Nav*-v0 environments)
from early.envs import BatchedNavEnv, load_task
from early.evaluate import Evaluator
from early.sac import SAC, SACConfig
from early.torch_setup import configure_torch


def batched_rate(env: BatchedNavEnv, actions: np.ndarray) -> float:
    """Env steps per second over ``len(actions)`` batched steps."""
    started = time.perf_counter()
    for a in actions:
        if env.done.any():
            env.reset(mask=env.done)
        env.step(a)
    return actions.size // 2 / (time.perf_counter() - started)


def vector_rate(env: gym.vector.SyncVectorEnv, actions: np.ndarray) -> float:
    started = time.perf_counter()
    for a in actions:
        env.step(a)
    return actions.size // 2 / (time.perf_counter() - started)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--envs", type=int, default=1000)
    parser.add_argument("--steps", type=int, default=40, help="vector steps per round")
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument(
        "--threads", type=int, default=int(os.environ.get("EARLY_TORCH_THREADS", 2))
    )
    args = parser.parse_args()
    configure_torch(args.threads)
    task = load_task("nav-1")
    rng = np.random.default_rng(0)
    b = args.envs

    batched = BatchedNavEnv(task, num_envs=b, seed=0)
    batched.reset()
    vector = gym.vector.SyncVectorEnv([lambda: gym.make("early/Nav1-v0") for _ in range(b)])
    vector.reset(seed=0)
    ours, theirs = [], []
    for _ in range(args.rounds):
        actions = rng.uniform(-1, 1, (args.steps, b, 2)).astype(np.float32)
        ours.append(batched_rate(batched, actions))
        theirs.append(vector_rate(vector, actions))
    ours_rate, their_rate = statistics.median(ours), statistics.median(theirs)
    print(f"batched env: {ours_rate:,.0f} env steps/s (median of {args.rounds} rounds)")
    print(f"SyncVectorEnv: {their_rate:,.0f} env steps/s")

    # The learner's evaluation, whole: 1000 fixed starts to the end, deterministic policy.
    torch.manual_seed(0)
    sac = SAC(4, 2, np.full(4, 20.0), SACConfig())
    evaluator = Evaluator(task, episodes=1000)
    policy_seconds = 0.0

    def policy(obs: np.ndarray) -> np.ndarray:
        nonlocal policy_seconds
        started = time.perf_counter()
        action = sac.act(obs, deterministic=True)
        policy_seconds += time.perf_counter() - started
        return action

    walls = []
    for _ in range(3):
        policy_seconds = 0.0
        started = time.perf_counter()
        result = evaluator.evaluate(policy)
        walls.append((time.perf_counter() - started, policy_seconds))
    wall, in_policy = sorted(walls)[1]
    print(
        f"1000-episode evaluation: {wall:.2f} s (median of 3; policy {in_policy:.2f} s, "
        f"env {wall - in_policy:.2f} s; mean length {result.mean_length:.0f} steps)"
    )
    print(f"batched/SyncVectorEnv at B={b}: {ours_rate / their_rate:.1f}x; evaluation {wall:.2f} s")


if __name__ == "__main__":
    main()
