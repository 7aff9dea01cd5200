"""What publishing the policy after every update costs the learner, inside its update loop.

The distributed learner does what the inline loop does plus one thing per update:
it publishes the policy for the actors to act with. This benchmark times that
where it runs, between compiled updates, with a real subscriber in a second
process that decodes every message and loads it into an actor's networks, as an
actor does, two ways:

- ``encode``: ``sac_tensors`` then ``Publisher.send`` of a ``Weights`` (the
  learner's way until session 12; about 0.15 ms timed alone);
- ``wire``: a :class:`~services.learner.weights.WeightsWire` payload, the same
  bytes, put as the learner now does.

Rounds of updates alone and of updates each followed by a publish of each kind
alternate in this one process, so a busy machine slows all alike::

    python bench/publish_cost.py
    python bench/publish_cost.py --rounds 12 --batch 256 --no-compile

The last line is ``publishing: +X.XXX ms per update with the wire, +Y.YYY with
encode (R.RRx less) ...``.
"""

from __future__ import annotations

import argparse
import itertools
import statistics
import subprocess
import sys
import threading
import time
from collections.abc import Callable

import numpy as np
import zenoh
from sac_updates import nav_transitions, our_agent

from early.sac import SACConfig, build_networks
from early.torch_setup import configure_torch
from services.bus import (
    BusConfig,
    Keys,
    RejectCounter,
    loopback_endpoint,
    open_session,
    publisher,
    subscribe,
)
from services.learner.weights import WeightsWire, load_tensors, sac_tensors
from services.messages import Weights

KEYS = Keys("bench-publish")
UPDATES = 200  # per round


def child(endpoint: str) -> None:
    """The actor's side: decode each policy and load it into a copy of the networks."""
    configure_torch(1)
    session = open_session(BusConfig.spoke(endpoint))
    actor, critic = build_networks(4, 2, np.full(4, 20.0), SACConfig())

    def on_weights(msg: Weights) -> None:
        load_tensors(actor, critic, msg.tensors, ("actor",))

    subscribe(session, KEYS.weights, Weights, on_weights, RejectCounter("bench"))
    threading.Event().wait(3600)  # killed by the parent


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rounds", type=int, default=8, help="rounds of each kind")
    parser.add_argument("--batch", type=int, default=128)
    parser.add_argument("--no-compile", action="store_true", help="time the eager update")
    parser.add_argument("--role", default="parent", help=argparse.SUPPRESS)
    parser.add_argument("--endpoint", default="", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.role == "child":
        child(args.endpoint)
        return
    configure_torch(1)  # as the learner runs beside its actor on this 2-core machine
    data = nav_transitions(20_000)
    sac, sample = our_agent(args.batch, data, compile=not args.no_compile)

    endpoint = loopback_endpoint()
    session = open_session(BusConfig.hub(endpoint))
    weights_out = publisher(session, KEYS.weights, reliable=True)
    proc = subprocess.Popen([sys.executable, __file__, "--role", "child", "--endpoint", endpoint])
    try:
        if not weights_out.wait_matching(60):
            raise TimeoutError("the subscriber process did not come up")
        versions = itertools.count(1)

        def updates(n: int) -> None:
            for _ in range(n):
                sac.update(sample())

        def updates_and_encode(n: int) -> None:
            for _ in range(n):
                sac.update(sample())
                tensors = sac_tensors(sac, ("actor",))
                weights_out.send(Weights(policy_version=next(versions), tensors=tensors))

        wire = WeightsWire(sac, ("actor",))

        def updates_and_wire(n: int) -> None:
            for _ in range(n):
                sac.update(sample())
                weights_out.put(zenoh.ZBytes(wire.payload(next(versions))))  # as the learner

        print(f"warming up ({'eager' if args.no_compile else 'compiling the update'}) ...")
        updates_and_encode(150)
        updates_and_wire(150)
        kinds: dict[str, Callable[[int], None]] = {
            "updates alone": updates,
            "updates, each then publishing by encode": updates_and_encode,
            "updates, each then publishing by the wire": updates_and_wire,
        }
        times: dict[str, list[float]] = {name: [] for name in kinds}
        for r in range(args.rounds):
            for name, run in kinds.items():
                start = time.perf_counter()
                run(UPDATES)
                times[name].append((time.perf_counter() - start) / UPDATES * 1e3)
            print(f"round {r}: " + ", ".join(f"{n} {t[-1]:.3f} ms" for n, t in times.items()))
    finally:
        proc.kill()
        proc.wait()
        session.close()
    alone, encoded, wired = (times[name] for name in kinds)
    for name, t in times.items():
        print(f"{name}: median {statistics.median(t):.3f} ms per update")
    extra = {
        kind: statistics.median(p - a for p, a in zip(run, alone, strict=True))
        for kind, run in (("encode", encoded), ("wire", wired))
    }
    ratio = statistics.median(w / a for w, a in zip(wired, alone, strict=True))
    print(
        f"publishing: +{extra['wire']:.3f} ms per update with the wire "
        f"({ratio:.2f}x an update alone), +{extra['encode']:.3f} with encode "
        f"({extra['encode'] / max(extra['wire'], 1e-9):.2f}x less; batch {args.batch}, "
        f"{'eager' if args.no_compile else 'compiled'}, median over {args.rounds} rounds)"
    )


if __name__ == "__main__":
    main()
