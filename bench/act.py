"""One roll-out action for one observation: ``SAC.act`` against the action out of ``Actor.sample``.

A roll-out, inline or in an actor, draws one stochastic action per env step. ``SAC.act``
draws it by :meth:`early.sac.Actor.draw`, which leaves out the log-probability that
``Actor.sample`` also computes (the update needs it, acting does not); both give the
same bits for the same noise (``tests/test_sac.py``). Rounds of each alternate in
this one process, medians taken::

    python bench/act.py
    python bench/act.py --threads 1 --rounds 15

The last line is ``act: R.RRx faster by draw than by sample (X us against Y us ...)``.
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable

import numpy as np
import torch

from early.sac import SAC, SACConfig
from early.torch_setup import configure_torch

CALLS = 3000  # per round


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: all)")
    parser.add_argument("--rounds", type=int, default=9)
    args = parser.parse_args()
    threads = configure_torch(args.threads)
    torch.manual_seed(0)
    sac = SAC(4, 2, np.full(4, 20.0), SACConfig())
    obs = np.array([3.0, 4.0, 10.0, 16.0], dtype=np.float32)

    @torch.no_grad()
    def by_sample() -> np.ndarray:
        """The roll-out action as it was drawn before ``Actor.draw``."""
        action, _ = sac.actor.sample(torch.as_tensor(obs)[None])
        return action[0].numpy()

    kinds: dict[str, Callable[[], np.ndarray]] = {
        "sample": by_sample,
        "draw": lambda: sac.act(obs),
    }
    times: dict[str, list[float]] = {name: [] for name in kinds}
    for _ in range(args.rounds):
        for name, act in kinds.items():
            start = time.perf_counter()
            for _ in range(CALLS):
                act()
            times[name].append((time.perf_counter() - start) / CALLS * 1e6)
    for name, t in times.items():
        print(f"{name}: median {statistics.median(t):.1f} us per action")
    ratio = statistics.median(s / d for s, d in zip(times["sample"], times["draw"], strict=True))
    print(
        f"act: {ratio:.2f}x faster by draw than by sample ({statistics.median(times['draw']):.1f} "
        f"us against {statistics.median(times['sample']):.1f} us per action; {threads} torch "
        f"threads, median over {args.rounds} rounds)"
    )


if __name__ == "__main__":
    main()
