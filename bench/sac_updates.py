"""SAC gradient updates per second: ours against stable-baselines3's, and against arithmetic.

Both agents get the same 256x256 networks, Adam at 3e-4, a 1e6-transition replay
holding the same 20 000 nav-1 transitions, the same batch, tau and gamma, and
an autotuned temperature. They are timed in alternating rounds in this one
process (so a busy machine slows both alike) and the medians compared. The
arithmetic limit is the FLOPs of one of our updates (counted by torch's
``FlopCounterMode``) divided by the throughput of the same matmul shapes,
probed in the same rounds::

    python bench/sac_updates.py                # batch 128 and 256, 2 torch threads
    python bench/sac_updates.py --threads 1 --rounds 9
    python bench/sac_updates.py --no-compiled  # without the torch.compile run (10-80 s of compile)

The last line is ``ours/sb3 at batch 128: R.RRx ...``.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
import warnings
from collections.abc import Callable

import numpy as np
import torch
from sb3_yardstick import sb3_sac

import early  # noqa: F401  (registers the early/Nav*-v0 environments)
from early.envs import BatchedNavEnv, load_task
from early.replay import DualReplay
from early.sac import SAC, Batch, SACConfig
from early.torch_setup import configure_torch

TRANSITIONS = 20_000
CAPACITY = 1_000_000


def nav_transitions(n: int, seed: int = 0) -> tuple[np.ndarray, ...]:
    """``n`` nav-1 transitions under uniform random actions, from the batched env."""
    task = load_task("nav-1")
    env = BatchedNavEnv(task, num_envs=1000, seed=seed)
    rng = np.random.default_rng(seed)
    parts: list[tuple[np.ndarray, ...]] = []
    obs = env.reset()
    while sum(len(p[2]) for p in parts) < n:
        if env.done.all():
            obs = env.reset()
        running = ~env.done
        actions = rng.uniform(-1, 1, (env.num_envs, 2)).astype(np.float32)
        next_obs, rewards, terminated, _ = env.step(actions)
        columns = (obs, actions, rewards, next_obs, terminated)
        parts.append(tuple(column[running] for column in columns))
        obs = next_obs
    return tuple(np.concatenate(column)[:n] for column in zip(*parts, strict=True))


def our_agent(
    batch_size: int, data: tuple[np.ndarray, ...], layer_norm: bool = True, compile: bool = False
) -> tuple[SAC, Callable[[], Batch]]:
    """Our SAC, seeded, and ``sample()``: its next batch of ``data`` in a 1e6 replay,
    drawn as the learner draws them."""
    torch.manual_seed(0)
    config = SACConfig(batch_size=batch_size, critic_layer_norm=layer_norm, compile=compile)
    sac = SAC(4, 2, np.full(4, 20.0), config)
    replay = DualReplay(4, 2, CAPACITY)
    obs, actions, rewards, next_obs, terminated = data
    replay.add_agent(obs, actions, rewards, next_obs, terminated.astype(np.float32))
    generator = torch.Generator().manual_seed(0)
    return sac, lambda: replay.sample(batch_size, generator)


def ours(
    batch_size: int, data: tuple[np.ndarray, ...], layer_norm: bool, compile: bool = False
) -> Callable[[int], None]:
    """``run(n)`` does n of our updates, sampling like the learner does."""
    sac, sample = our_agent(batch_size, data, layer_norm, compile)

    def run(n: int) -> None:
        for _ in range(n):
            sac.update(sample())

    return run


def stable_baselines(batch_size: int, data: tuple[np.ndarray, ...]) -> Callable[[int], None]:
    """``run(n)`` does n stable-baselines3 SAC gradient steps (``SAC.train``) on the same data."""
    model = sb3_sac(batch_size, buffer_size=CAPACITY, seed=0)
    obs, actions, rewards, next_obs, terminated = data
    buffer = model.replay_buffer
    for i in range(len(rewards)):  # the buffer's public add(), one env step at a time
        buffer.add(
            obs[i : i + 1], next_obs[i : i + 1], actions[i : i + 1], rewards[i : i + 1],
            terminated[i : i + 1], [{}],
        )  # fmt: skip

    def run(n: int) -> None:
        model.train(gradient_steps=n, batch_size=batch_size)

    return run


def update_flops(batch_size: int, layer_norm: bool) -> int:
    """The FLOPs (matmuls) of one of our updates, counted by torch."""
    from torch.utils.flop_counter import FlopCounterMode

    run = ours(batch_size, nav_transitions(1000), layer_norm)
    run(1)
    counter = FlopCounterMode(display=False)
    with counter:
        run(1)
    return counter.get_total_flops()


def matmul_probe(batch_size: int, hidden: int = 256) -> Callable[[int], float]:
    """``probe(n)`` runs n hidden-layer matmuls of an update's shapes; returns the FLOPs done.

    The twin critics' batched (2, B, H) x (2, H, H) and the actor's (B, H) x (H, H),
    in the 2:1 proportion an update has them: the best a network of this shape can do.
    """
    x2, w2 = torch.randn(2, batch_size, hidden), torch.randn(2, hidden, hidden)
    x1, w1 = torch.randn(batch_size, hidden), torch.randn(hidden, hidden)
    out2, out1 = torch.empty(2, batch_size, hidden), torch.empty(batch_size, hidden)
    flops_each = 2 * batch_size * hidden * hidden * 3

    def probe(n: int) -> float:
        for _ in range(n):
            torch.bmm(x2, w2, out=out2)
            torch.mm(x1, w1, out=out1)
        return float(n * flops_each)

    return probe


def probe_flops_of(batch_size: int, hidden: int = 256) -> Callable[[int], float]:
    """The FLOPs :func:`matmul_probe` does in ``n`` iterations."""
    return lambda n: float(n * 2 * batch_size * hidden * hidden * 3)


def timed(fn: Callable[[], object]) -> tuple[float, float]:
    """(wall seconds, CPU seconds of this process) that ``fn()`` took.

    On a machine shared with other jobs the wall clock also counts the time this
    process waited for a core; its CPU time does not, so it is the steadier figure.
    """
    wall, cpu = time.perf_counter(), time.process_time()
    fn()
    return time.perf_counter() - wall, time.process_time() - cpu


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--batches", default="128,256")
    parser.add_argument("--rounds", type=int, default=7)
    parser.add_argument("--updates", type=int, default=60, help="updates per round and agent")
    default_threads = int(os.environ.get("EARLY_TORCH_THREADS", 2))
    parser.add_argument("--threads", type=int, default=default_threads)
    parser.add_argument(
        "--compiled",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="also time our update with --compile (torch.compile of the whole update)",
    )
    args = parser.parse_args()
    threads = configure_torch(args.threads)
    warnings.filterwarnings("ignore")
    print(f"torch {torch.__version__}, {threads} threads, {os.cpu_count()} cpus")
    data = nav_transitions(TRANSITIONS)
    summary = []
    for batch_size in (int(b) for b in args.batches.split(",")):
        runners = {
            "ours": ours(batch_size, data, layer_norm=True),
            "ours-no-ln": ours(batch_size, data, layer_norm=False),
            "sb3": stable_baselines(batch_size, data),
        }
        ours_names = ["ours", "ours-no-ln"]
        if args.compiled:
            runners["ours-compiled"] = ours(batch_size, data, layer_norm=True, compile=True)
            ours_names.append("ours-compiled")
        probe = matmul_probe(batch_size)
        probe_flops = probe_flops_of(batch_size)
        flops = {name: update_flops(batch_size, name == "ours") for name in ("ours", "ours-no-ln")}
        flops["ours-compiled"] = flops["ours"]  # the same maths; the counter runs eager
        for name, run in runners.items():
            wall, _ = timed(lambda r=run: r(10))  # warm up: allocator, first-call dispatch
            if name == "ours-compiled":
                print(f"batch {batch_size}: compiling our update took {wall:.0f} s (wall)")
        # Per clock ("wall", "cpu"), per runner, the rate of each round.
        rates = {c: {name: [] for name in [*runners, "probe"]} for c in ("wall", "cpu")}
        n = args.updates
        for _ in range(args.rounds):
            for name, run in runners.items():
                wall, cpu = timed(lambda r=run, n=n: r(n))
                rates["wall"][name].append(n / wall)
                rates["cpu"][name].append(n / cpu)
            wall, cpu = timed(lambda p=probe, n=n: p(4 * n))
            rates["wall"]["probe"].append(probe_flops(4 * n) / wall)
            rates["cpu"]["probe"].append(probe_flops(4 * n) / cpu)
        parts = []
        for clock in ("cpu", "wall"):
            med = {name: statistics.median(r) for name, r in rates[clock].items()}
            for name in ours_names:
                limit = med["probe"] / flops[name]
                print(
                    f"batch {batch_size} {name} ({clock} clock): {med[name]:.0f} updates/s, "
                    f"{med[name] / med['sb3']:.2f}x sb3 ({med['sb3']:.0f}/s), "
                    f"{flops[name] / 1e6:.0f} MFLOP/update, limit {limit:.0f}/s "
                    f"({med['probe'] / 1e9:.0f} GFLOP/s probe) -> {med[name] / limit:.0%} of limit"
                )
            limit = med["probe"] / flops["ours"]
            part = f"{med['ours'] / med['sb3']:.2f}x sb3, {med['ours'] / limit:.0%} of limit"
            if args.compiled:
                compiled = med["ours-compiled"]
                part += f", compiled {compiled / med['sb3']:.2f}x sb3, {compiled / limit:.0%}"
            parts.append(f"{part} ({clock})")
        summary.append(f"batch {batch_size}: " + ", ".join(parts))
    print("ours/sb3 at " + "; ".join(summary))


if __name__ == "__main__":
    main()
