"""Wall time of a nav-1 training run: EARLY distributed and inline, against a plain SB3 loop.

Three commands, one after another in this one call, each timed whole (start-up
included) and by the run's own clock. ``--repeats`` runs them again, each round
in the reverse order of the one before (SB3, inline, distributed, then
distributed, inline, SB3), so that a machine that drifts over the call slows
both sides of a ratio alike; the figures are medians over rounds of each
round's own ratio:

- ``early train --actors 1``: the embedded distributed system (learner, broker,
  one RRT* worker, one actor as processes on loopback zenoh);
- ``early train --inline``: the same pieces in one process;
- the same loop written plainly on stable-baselines3's SAC (this file's
  :func:`sb3_loop`): a ``gymnasium`` nav-1 env stepped one step at a time with the
  stochastic policy, each step into SB3's replay buffer and followed by one
  ``SAC.train`` gradient step (batch 128, 256x256 networks, Adam 3e-4, tau 0.01,
  autotuned temperature, 1e6 buffer), and the same 1000-episode evaluation every
  1000 steps. No demos and no uncertainty: SB3 has neither, so this loop does
  less work than EARLY's.

Every run makes one SAC update per env step once a batch is there, so all three
do the same number of updates::

    python bench/train_wall.py                  # 1e5 steps each (hours on 2 cores)
    python bench/train_wall.py --steps 5000 --threads 1
    python bench/train_wall.py --threads 1 --windows 1,2   # the actor in lockstep, and 2 ahead
    python bench/train_wall.py --threads 1 --train-ahead 0,1 --no-sb3   # the learner ahead

The last line is ``sb3/inline R.RRx, distributed/inline R.RRx ...``.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from learner_settings import learner_settings

BATCH = 128


def sb3_loop(steps: int, seed: int, eval_every: int, eval_episodes: int) -> dict:
    """The plain SB3 loop; returns its own wall time and update count."""
    import gymnasium as gym
    import torch
    from sb3_yardstick import sb3_sac

    import early  # noqa: F401  (registers early/Nav1-v0)
    from early.envs import load_task
    from early.evaluate import Evaluator
    from early.torch_setup import configure_torch

    configure_torch()
    started = time.perf_counter()
    torch.manual_seed(seed)
    env = gym.make("early/Nav1-v0")
    model = sb3_sac(BATCH, buffer_size=1_000_000, seed=seed)
    evaluator = Evaluator(load_task("nav-1"), episodes=eval_episodes)
    buffer = model.replay_buffer
    updates, success = 0, []
    obs, _ = env.reset(seed=seed)
    for step in range(1, steps + 1):
        action, _ = model.predict(obs, deterministic=False)
        next_obs, reward, terminated, truncated, info = env.step(action)
        buffer.add(obs[None], next_obs[None], action[None], np.array([reward]),
                   np.array([terminated]), [info])  # fmt: skip
        if buffer.size() >= BATCH:
            model.train(gradient_steps=1, batch_size=BATCH)
            updates += 1
        obs = next_obs
        if terminated or truncated:
            obs, _ = env.reset()
        if step % eval_every == 0:
            result = evaluator.evaluate(lambda o: model.predict(o, deterministic=True)[0])
            success.append(result.success_rate)
    return {
        "wall_seconds": time.perf_counter() - started,
        "updates": updates,
        "success": success,
    }


def child_cpu() -> float:
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def run(command: list[str], env: dict[str, str], log: Path) -> tuple[float, float]:
    """(wall seconds, CPU seconds of the command and the processes it waited for).

    The CPU figure is what the run cost the machine, whatever else shared it.
    """
    started, cpu = time.perf_counter(), child_cpu()
    with log.open("w") as out:
        subprocess.run(command, check=True, stdout=out, stderr=subprocess.STDOUT, env=env)
    return time.perf_counter() - started, child_cpu() - cpu


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=100_000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--eval-every", type=int, default=1000)
    parser.add_argument("--eval-episodes", type=int, default=1000)
    parser.add_argument("--repeats", type=int, default=1)
    parser.add_argument(
        "--windows",
        default="",
        help="distributed runs at these --window values, e.g. 1,2 (default: one run at "
        "the learner's default)",
    )
    parser.add_argument(
        "--train-ahead",
        default="",
        help="distributed runs at these learner --train-ahead values, e.g. 0,1 (each window)",
    )
    parser.add_argument(
        "--no-sb3",
        action="store_true",
        help="leave out the SB3 loop (20 minutes at 1e5 steps) when only distributed/inline "
        "is wanted",
    )
    parser.add_argument(
        "--threads", type=int, default=0, help="EARLY_TORCH_THREADS for all (0: each its default)"
    )
    parser.add_argument("--out", type=Path, default=None, help="where the runs go (default: tmp)")
    parser.add_argument("--role", default="bench", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.role == "sb3":
        result = sb3_loop(args.steps, args.seed, args.eval_every, args.eval_episodes)
        print(json.dumps(result))
        return

    out = args.out or Path(tempfile.mkdtemp(prefix="train-wall-"))
    out.mkdir(parents=True, exist_ok=True)
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    if args.threads:
        env["EARLY_TORCH_THREADS"] = str(args.threads)
    common = ["--task", "nav-1", "--method", "early", "--steps", str(args.steps)]
    common += ["--seed", str(args.seed), "--eval-every", str(args.eval_every)]
    common += ["--eval-episodes", str(args.eval_episodes)]
    early_cmd = [sys.executable, "-m", "early", "train", *common]
    sb3_cmd = [sys.executable, __file__, "--role", "sb3", "--steps", str(args.steps)]
    sb3_cmd += ["--seed", str(args.seed), "--eval-every", str(args.eval_every)]
    sb3_cmd += ["--eval-episodes", str(args.eval_episodes)]

    variants = [("inline", ["--inline"])]
    for tags, settings in learner_settings(args.windows, args.train_ahead):
        variants.append(("-".join(["distributed", *tags]), ["--actors", "1", *settings]))
    yardsticks = [] if args.no_sb3 else ["sb3"]
    whole: dict[str, list[float]] = {y: [] for y in yardsticks} | {n: [] for n, _ in variants}
    own: dict[str, list[float]] = {name: [] for name in whole}
    cpu: dict[str, list[float]] = {name: [] for name in whole}
    updates: dict[str, int] = {}
    order = [*yardsticks, *(name for name, _ in variants)]
    settings = dict(variants)
    for r in range(args.repeats):
        for name in order if r % 2 == 0 else order[::-1]:
            if name == "sb3":
                log = out / f"sb3-{r}.log"
                wall, seconds = run(sb3_cmd, env, log)
                result = json.loads(log.read_text().strip().splitlines()[-1])
            else:
                run_dir = out / f"{name}-{r}"
                command = [*early_cmd, *settings[name], "--run-dir", str(run_dir)]
                wall, seconds = run(command, env, out / f"{name}-{r}.log")
                result = json.loads((run_dir / "summary.json").read_text())
            whole[name].append(wall)
            cpu[name].append(seconds)
            own[name].append(result["wall_seconds"])
            updates[name] = result["updates"]
        print(f"round {r}: " + ", ".join(f"{k} {v[-1]:.0f} s" for k, v in whole.items()))

    for name in whole:
        median_own = statistics.median(own[name])
        print(
            f"{name}: {statistics.median(whole[name]):.1f} s whole command, {median_own:.1f} s "
            f"by the run's clock, {statistics.median(cpu[name]):.1f} CPU s, {updates[name]} "
            f"updates ({updates[name] / median_own:.0f} updates/s)"
        )
    print(f"runs in {out}")
    others = yardsticks + [name for name, _ in variants if name != "inline"]

    def ratio(of: dict[str, list[float]], name: str) -> float:
        """The median over rounds of each round's ``name``/inline."""
        return statistics.median(a / b for a, b in zip(of[name], of["inline"], strict=True))

    def ratios(of: dict[str, list[float]]) -> str:
        return " and ".join(f"{ratio(of, name):.2f}x" for name in others)

    if args.repeats > 1:
        for name in others:
            rounds = zip(whole[name], whole["inline"], strict=True)
            each = ", ".join(f"{a / b:.2f}x" for a, b in rounds)
            print(f"{name}/inline by round: {each}")
    print(
        ", ".join(f"{name}/inline {ratio(whole, name):.2f}x" for name in others)
        + f" (whole commands, {args.steps} steps; by the runs' clocks {ratios(own)}; "
        f"CPU seconds {ratios(cpu)}; medians over {args.repeats} rounds of each round's ratio)"
    )


if __name__ == "__main__":
    main()
