"""Chaos: an embedded run whose services are SIGKILLed at random, beside an undisturbed one.

Two ``early train`` runs of the same task, seed and settings start side by side (so
they share the machine alike); while they run, a random service of the first one
(learner, broker, RRT* worker or actor) is SIGKILLed every ``--gap`` seconds, until
each role has had ``--kills-per-role`` kills or the run is over. A service is spared
while it has not come back from its last kill, and once it has had 3 kills within a
minute (5 would be a crash loop, which stops the run by design)::

    python bench/chaos.py --steps 20000 --kills-per-role 20 --out /tmp/chaos

It prints what it ran, then per run: whether it completed, kills and restarts per
role, demos asked (query ids the broker issued), stored (in ``demos.sqlite``),
stored twice, lost (answered per the broker but not stored, or stored unasked),
the budget spent against the budget, and steps-to-converge; and exits 1 unless
both runs completed with no demo lost, none stored twice and the budget kept.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import signal
import sqlite3
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path
from typing import Any

ROLES = ("learner", "broker", "demonstrator", "actor")


def train_command(args: argparse.Namespace, run_dir: Path) -> list[str]:
    return [
        sys.executable,
        "-m",
        "services",
        "train",
        *("--task", args.task, "--steps", str(args.steps), "--seed", str(args.seed)),
        *("--actors", str(args.actors), "--demo-budget", str(args.demo_budget)),
        *("--eval-every", str(args.eval_every), "--eval-episodes", str(args.eval_episodes)),
        *("--checkpoint-every", str(args.checkpoint_every)),
        "--compile" if args.compile else "--no-compile",
        *("--run-dir", str(run_dir), "--overwrite"),
    ]


def listed(run_dir: Path) -> list[dict[str, Any]]:
    try:
        return json.loads((run_dir / "services.json").read_text())["services"]
    except (OSError, ValueError, KeyError):
        return []


def alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except OSError:
        return False
    return True


class Chaos:
    """Picks and kills; remembers what it killed, per role and per service."""

    def __init__(self, run_dir: Path, kills_per_role: int, rng: random.Random):
        self.run_dir = run_dir
        self.limit = kills_per_role
        self.rng = rng
        self.kills: Counter[str] = Counter()
        self.killed_pids: set[int] = set()
        self.times: dict[str, list[float]] = {}

    def done(self) -> bool:
        return all(self.kills[role] >= self.limit for role in ROLES)

    def strike(self, now: float) -> str | None:
        """Kill one service of a role still short of its kills; its name, or None."""
        candidates: dict[str, list[dict[str, Any]]] = {}
        for service in listed(self.run_dir):
            pid, name = service.get("pid"), service["name"]
            recent = [t for t in self.times.get(name, []) if now - t < 60.0]
            if (
                service["role"] in ROLES
                and self.kills[service["role"]] < self.limit
                and pid
                and pid not in self.killed_pids
                and alive(pid)
                and len(recent) < 3
            ):
                candidates.setdefault(service["role"], []).append(service)
        if not candidates:
            return None
        role = self.rng.choice(sorted(candidates))
        victim = self.rng.choice(candidates[role])
        try:
            os.kill(victim["pid"], signal.SIGKILL)
        except ProcessLookupError:
            return None
        self.killed_pids.add(victim["pid"])
        self.kills[role] += 1
        self.times.setdefault(victim["name"], []).append(now)
        return victim["name"]


def demo_figures(run_dir: Path) -> dict[str, Any]:
    """Asked, stored, stored twice and lost, from the broker's snapshot and the demo store."""
    state = json.loads((run_dir / "broker_state.json").read_text())
    answered = {a["query_id"] for a in state.get("answered", [])}
    pending = {p["query_id"] for p in state.get("pending", [])}
    with sqlite3.connect(run_dir / "demos.sqlite") as db:
        ids = [row[0] for row in db.execute("SELECT query_id FROM demos")]
    stored = set(ids)
    return {
        "asked": len(answered | pending),
        "stored": len(stored),
        "stored_twice": len(ids) - len(stored),
        "lost": len(answered - stored) + len(stored - answered - pending),
        "pending_at_end": len(pending - stored),
    }


def report(name: str, run_dir: Path, code: int | None, chaos: Chaos | None) -> dict[str, Any]:
    summary_path = run_dir / "summary.json"
    summary = json.loads(summary_path.read_text()) if summary_path.is_file() else {}
    roles = {s["name"]: s["role"] for s in listed(run_dir)}
    restarts: Counter[str] = Counter()
    for service, count in summary.get("restarts", {}).items():
        restarts[roles.get(service, service)] += count
    figures = {
        "run": name,
        "exit_code": code,
        "completed": code == 0 and summary.get("status") == "completed",
        "env_steps": summary.get("env_steps"),
        "kills": {role: chaos.kills[role] for role in ROLES} if chaos else {},
        "restarts": {role: restarts[role] for role in ROLES},
        "budget": summary.get("demo_budget"),
        "demos_used": summary.get("demos_used"),
        "steps_to_converge": summary.get("steps_to_converge"),
        "final_success_rate": summary.get("final_success_rate"),
        "wall_seconds": summary.get("wall_seconds"),
    }
    try:
        figures |= demo_figures(run_dir)
    except (OSError, ValueError, KeyError, sqlite3.Error) as error:
        figures["demo_figures_error"] = repr(error)
    return figures


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="nav-1")
    parser.add_argument("--steps", type=int, default=20_000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--actors", type=int, default=2)
    parser.add_argument("--demo-budget", type=int, default=60)
    parser.add_argument("--eval-every", type=int, default=1000)
    parser.add_argument("--eval-episodes", type=int, default=100)
    parser.add_argument("--checkpoint-every", type=int, default=1000)
    parser.add_argument(
        "--compile", action="store_true", help="compile SAC's update (each learner start compiles)"
    )
    parser.add_argument("--kills-per-role", type=int, default=20)
    parser.add_argument("--gap", type=float, nargs=2, default=(10.0, 30.0), metavar=("MIN", "MAX"))
    parser.add_argument("--first-kill-after", type=float, default=300.0, help="seconds")
    parser.add_argument("--timeout", type=float, default=1500.0, help="seconds for both runs")
    parser.add_argument("--out", type=Path, default=Path("/tmp/early-chaos"))
    args = parser.parse_args(argv)
    rng = random.Random(args.seed)
    args.out.mkdir(parents=True, exist_ok=True)
    runs = {"chaos": args.out / "chaos", "undisturbed": args.out / "undisturbed"}
    print("ran: " + " ".join(["python", *sys.argv]), flush=True)
    for name, run_dir in runs.items():
        print(f"{name}: {' '.join(train_command(args, run_dir)[1:])}", flush=True)
    processes = {}
    for name, run_dir in runs.items():
        log = (args.out / f"{name}.log").open("w")
        processes[name] = subprocess.Popen(
            train_command(args, run_dir), stdout=log, stderr=subprocess.STDOUT
        )
    chaos = Chaos(runs["chaos"], args.kills_per_role, rng)
    started = time.monotonic()
    next_kill = started + args.first_kill_after
    try:
        while any(p.poll() is None for p in processes.values()):
            now = time.monotonic()
            if now - started > args.timeout:
                print(f"timeout after {args.timeout:.0f} s: stopping the runs", flush=True)
                break
            if processes["chaos"].poll() is None and now >= next_kill and not chaos.done():
                victim = chaos.strike(now)
                if victim is not None:
                    print(f"{now - started:7.1f} s: SIGKILL {victim}", flush=True)
                next_kill = now + rng.uniform(*args.gap)
            time.sleep(0.5)
    finally:
        for process in processes.values():
            if process.poll() is None:
                process.send_signal(signal.SIGINT)
        for process in processes.values():
            try:
                process.wait(timeout=120)
            except subprocess.TimeoutExpired:
                process.kill()
    results = [
        report(name, run_dir, processes[name].returncode, chaos if name == "chaos" else None)
        for name, run_dir in runs.items()
    ]
    for figures in results:
        print(json.dumps(figures), flush=True)
    print(f"wall: {time.monotonic() - started:.0f} s", flush=True)
    ok = all(
        r["completed"]
        and r.get("lost") == 0
        and r.get("stored_twice") == 0
        and r.get("asked", 0) <= (r["budget"] or 0)
        for r in results
    )
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
