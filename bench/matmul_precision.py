"""Lower matmul precision: our SAC update with float32 matmuls done in bfloat16, against float32.

This CPU has AMX, which multiplies bfloat16 several times faster than AVX-512
does float32; ``torch.set_float32_matmul_precision("medium")`` lets oneDNN use it
for float32 tensors (products rounded to bfloat16, sums kept in float32). The
benchmark times a matmul of the critics' shape and our SAC update (the code of
``bench/sac_updates.py``) both ways, alternating in rounds in this one process,
with SB3's update at full precision as the yardstick, by CPU clock::

    python bench/matmul_precision.py
    python bench/matmul_precision.py --batches 256 --rounds 9

The last line is ``medium/highest: matmul R.RRx, update at batch B R.RRx ...``.
"""

from __future__ import annotations

import argparse
import statistics
import warnings
from collections.abc import Callable

import torch
from sac_updates import nav_transitions, ours, stable_baselines, timed

from early.torch_setup import configure_torch

PRECISIONS = ("highest", "medium")


def cpu_rate(fn: Callable[[int], object], n: int) -> float:
    """``n`` calls' worth of ``fn(n)`` per CPU second of this process (sac_updates' clock)."""
    _, cpu = timed(lambda: fn(n))
    return n / cpu


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--batches", default="128,256")
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--updates", type=int, default=60, help="updates per round and run")
    args = parser.parse_args()
    configure_torch(1)
    warnings.filterwarnings("ignore")
    a, b = torch.randn(2, 128, 256), torch.randn(2, 256, 256)

    def matmuls(n: int) -> None:
        for _ in range(n):
            torch.bmm(a, b)

    matmul = {p: [] for p in PRECISIONS}
    for _ in range(args.rounds):
        for precision in PRECISIONS:
            torch.set_float32_matmul_precision(precision)
            matmul[precision].append(cpu_rate(matmuls, 2000))
    torch.set_float32_matmul_precision("highest")
    flops = 2 * 2 * 128 * 256 * 256
    med = {p: statistics.median(r) for p, r in matmul.items()}
    for precision in PRECISIONS:
        print(
            f"bmm (2,128,256)x(2,256,256), {precision}: {med[precision] * flops / 1e9:.0f} GFLOP/s"
        )
    parts = [f"matmul {med['medium'] / med['highest']:.2f}x"]

    data = nav_transitions(20_000)
    for batch in (int(x) for x in args.batches.split(",")):
        run, sb3 = ours(batch, data, layer_norm=True), stable_baselines(batch, data)
        run(10)
        sb3(10)  # warm up
        rates = {name: [] for name in (*PRECISIONS, "sb3")}
        for _ in range(args.rounds):
            for precision in PRECISIONS:
                torch.set_float32_matmul_precision(precision)
                rates[precision].append(cpu_rate(run, args.updates))
            torch.set_float32_matmul_precision("highest")
            rates["sb3"].append(cpu_rate(sb3, args.updates))
        med = {name: statistics.median(r) for name, r in rates.items()}
        for name in rates:
            print(f"batch {batch}, {name}: {med[name]:.0f} updates/s (CPU clock)")
        ratio, vs_sb3 = med["medium"] / med["highest"], med["medium"] / med["sb3"]
        parts.append(f"update at batch {batch} {ratio:.2f}x ({vs_sb3:.2f}x sb3)")
    print("medium/highest: " + ", ".join(parts))


if __name__ == "__main__":
    main()
