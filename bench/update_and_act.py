"""One inline step's update and next action: ``SAC.update_and_act`` against ``update`` then ``act``.

The inline loop updates once per env step and then needs the next action from the
updated policy. Drawn by its own call right after a compiled update, that action
costs about three times what it costs warm (bench/act.py); ``update_and_act`` draws
it inside the update's compiled graph instead. Each way runs steps of a batch draw,
an env step and the update with its action, as the loop does, in rounds that
alternate in this one process; medians taken::

    python bench/update_and_act.py
    python bench/update_and_act.py --threads 1 --rounds 21

The last line is ``one inline step: R.RRx faster by update_and_act (X ms against Y ms
a step ...)``.
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable

import numpy as np
from sac_updates import nav_transitions, our_agent

from early.envs import NavEnv, load_task
from early.torch_setup import configure_torch

STEPS = 200  # per round


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: all)")
    parser.add_argument("--rounds", type=int, default=15)
    parser.add_argument("--batch", type=int, default=128)
    args = parser.parse_args()
    threads = configure_torch(args.threads)
    sac, sample = our_agent(args.batch, nav_transitions(20_000), compile=True)
    env = NavEnv(load_task("nav-1"))
    env.reset(seed=0)
    still = np.zeros(2, dtype=np.float32)

    def env_step() -> np.ndarray:
        next_obs, *_ = env.step(still)
        env._steps[:] = 0  # never truncated: every step is a step of one episode
        return next_obs

    def apart() -> np.ndarray:
        batch = sample()
        next_obs = env_step()
        sac.update(batch)
        return sac.act(next_obs)

    def together() -> np.ndarray:
        batch = sample()
        next_obs = env_step()
        _, action = sac.update_and_act(batch, next_obs)
        return action

    ways: dict[str, Callable[[], np.ndarray]] = {"apart": apart, "together": together}
    print("compiling both ...")
    for step in ways.values():
        for _ in range(50):
            step()
    times: dict[str, list[float]] = {name: [] for name in ways}
    for _ in range(args.rounds):
        for name, step in ways.items():
            start = time.perf_counter()
            for _ in range(STEPS):
                step()
            times[name].append((time.perf_counter() - start) / STEPS * 1e3)
    ratio = statistics.median(a / t for a, t in zip(times["apart"], times["together"], strict=True))
    apart_ms, together_ms = (statistics.median(times[name]) for name in ways)
    print(
        f"one inline step: {ratio:.3f}x faster by update_and_act ({together_ms:.3f} ms against "
        f"{apart_ms:.3f} ms a step by update then act; batch {args.batch}, {threads} torch "
        f"threads, median over {args.rounds} rounds of {STEPS} steps)"
    )


if __name__ == "__main__":
    main()
