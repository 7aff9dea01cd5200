"""A zenoh router from Python, for sites without the `zenohd` binary.

    .venv/bin/python deploy/router.py --config deploy/zenoh-router.json5
    .venv/bin/python deploy/router.py --listen tcp/127.0.0.1:7447

Runs until Ctrl-C or SIGTERM. The services of a run connect to it as clients.
"""

from __future__ import annotations

import argparse
import json
import signal
import threading
from pathlib import Path

import zenoh


def main() -> None:
    parser = argparse.ArgumentParser(description="Run a zenoh router.")
    parser.add_argument("--config", type=Path, help="a zenoh JSON5 config (mode router)")
    parser.add_argument("--listen", action="append", default=[], help="endpoint(s) to listen on")
    args = parser.parse_args()
    config = zenoh.Config.from_file(str(args.config)) if args.config else zenoh.Config()
    config.insert_json5("mode", json.dumps("router"))
    if args.listen:
        config.insert_json5("listen/endpoints", json.dumps(args.listen))
    if not args.config:
        config.insert_json5("scouting/multicast/enabled", "false")
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    with zenoh.open(config) as session:
        print(f"zenoh router {session.zid()} up", flush=True)
        stop.wait()


if __name__ == "__main__":
    main()
