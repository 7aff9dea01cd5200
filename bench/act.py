"""One roll-out action for one observation: ``SAC.act`` against the action out of ``Actor.sample``.

A roll-out, inline or in an actor, draws one stochastic action per env step. ``SAC.act``
draws it by :meth:`early.sac.Actor.draw`, which leaves out the log-probability that
``Actor.sample`` also computes (the update needs it, acting does not); both give the
same bits for the same noise (``tests/test_sac.py``). Each is timed two ways, in
rounds that alternate in this one process, medians taken:

- **back to back**: actions one after another, everything warm in the caches;
- **after an update**: each action follows a compiled SAC update (batch 128) and an
  env step, as in the inline loop, where an action costs about three times what
  it costs warm.

::

    python bench/act.py
    python bench/act.py --threads 1 --rounds 15

The last line is ``act after an update: R.RRx faster by draw than by sample (X us
against Y us ...); back to back R.RRx ...``.
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable

import numpy as np
import torch
from sac_updates import nav_transitions, our_agent

from early.envs import NavEnv, load_task
from early.torch_setup import configure_torch

CALLS = 3000  # per round, back to back
STEPS = 150  # per round, each an update, an env step and an action


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: all)")
    parser.add_argument("--rounds", type=int, default=9)
    args = parser.parse_args()
    threads = configure_torch(args.threads)
    sac, sample = our_agent(128, nav_transitions(20_000), compile=True)
    env = NavEnv(load_task("nav-1"))
    obs, _ = env.reset(seed=0)
    still = np.zeros(2, dtype=np.float32)

    @torch.no_grad()
    def by_sample() -> np.ndarray:
        """The roll-out action as it was drawn before ``Actor.draw``."""
        action, _ = sac.actor.sample(torch.as_tensor(obs)[None])
        return action[0].numpy()

    kinds: dict[str, Callable[[], np.ndarray]] = {
        "sample": by_sample,
        "draw": lambda: sac.act(obs),
    }

    def back_to_back(act: Callable[[], np.ndarray]) -> float:
        start = time.perf_counter()
        for _ in range(CALLS):
            act()
        return (time.perf_counter() - start) / CALLS * 1e6

    def after_an_update(act: Callable[[], np.ndarray]) -> float:
        spent = 0.0
        for _ in range(STEPS):
            sac.update(sample())
            env.step(still)
            env._steps[:] = 0  # never truncated: every step is a step of one episode
            start = time.perf_counter()
            act()
            spent += time.perf_counter() - start
        return spent / STEPS * 1e6

    print("compiling the update ...")
    for _ in range(50):
        sac.update(sample())
    ways = {"back to back": back_to_back, "after an update": after_an_update}
    times = {(way, name): [] for way in ways for name in kinds}
    for _ in range(args.rounds):
        for way, timed in ways.items():
            for name, act in kinds.items():
                times[way, name].append(timed(act))
    ratios = {}
    for way in ways:
        by_sample_t, by_draw_t = times[way, "sample"], times[way, "draw"]
        ratios[way] = statistics.median(s / d for s, d in zip(by_sample_t, by_draw_t, strict=True))
        print(
            f"{way}: sample {statistics.median(by_sample_t):.1f} us, draw "
            f"{statistics.median(by_draw_t):.1f} us per action ({ratios[way]:.2f}x)"
        )
    loop = "after an update"
    print(
        f"act after an update: {ratios[loop]:.2f}x faster by draw than by sample "
        f"({statistics.median(times[loop, 'draw']):.1f} us against "
        f"{statistics.median(times[loop, 'sample']):.1f} us per action); back to back "
        f"{ratios['back to back']:.2f}x ({threads} torch threads, median over {args.rounds} rounds)"
    )


if __name__ == "__main__":
    main()
