"""Fuzz the bus codec: the properties of ``tests/test_messages_properties.py``, at length.

For every message type of :mod:`services.messages` (or those named with ``--kind``)
it runs ``--examples`` examples, shared evenly by the properties of that test module:

- ``round_trip``: generated valid messages survive ``encode``/``decode`` unchanged;
- ``random_bytes``: random bytes, msgpack values and maps of the type's kind;
- ``mutated``: valid messages with fields dropped, added, retyped, out of range,
  arrays reshaped, retyped or cut, meta of the wrong kind, values nested deep;
- ``damaged``: valid payloads truncated, with bytes flipped, inserted or deleted;

where ``decode`` must give a valid message or raise ``BadMessage``, and nothing
else. The default, 10 000 examples per type (2 500 of each property), is 110 000
examples: about 15 minutes on a busy two-core machine (8 ms an example)::

    python bench/message_fuzz.py
    python bench/message_fuzz.py --examples 500 --kind demo --kind weights

It prints one line per type, ``<kind>: <examples> examples (<property> <n>, ..)``,
hypothesis's smallest failing example for any property that fails, and last
``total: <examples> examples over <types> types, <failures> failed``. It exits 1
if any property failed, 0 otherwise. It needs the dev dependencies (``hypothesis``).
"""

from __future__ import annotations

import argparse
import sys
import time
import traceback
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))

import test_messages_properties as properties

DEFAULT_EXAMPLES = 10_000


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--examples",
        type=int,
        default=DEFAULT_EXAMPLES,
        help="examples per message type, shared by its properties (default %(default)s)",
    )
    kinds = [cls.KIND for cls in properties.TYPES]
    parser.add_argument(
        "--kind", action="append", choices=kinds, help="only this message kind (repeatable)"
    )
    parser.add_argument(
        "--property",
        action="append",
        choices=list(properties.PROPERTIES),
        help="only this property (repeatable)",
    )
    args = parser.parse_args(argv)
    if args.examples < 1:
        parser.error("--examples must be at least 1")
    types = [cls for cls in properties.TYPES if not args.kind or cls.KIND in args.kind]
    names = args.property or list(properties.PROPERTIES)
    each = max(1, -(-args.examples // len(names)))  # every property's share, rounded up
    total = failures = 0
    started = time.perf_counter()
    for cls in types:
        counts = {}
        for name in names:
            tally = [0]
            try:
                properties.run_property(cls, name, each, tally)
            except Exception as err:  # a property failed: say how, go on with the rest
                failures += 1
                print(f"{cls.KIND}: {name} FAILED", flush=True)
                traceback.print_exception(err)
            counts[name] = tally[0]  # shrinking a failure runs examples too
        examples = sum(counts.values())
        total += examples
        detail = ", ".join(f"{name} {n}" for name, n in counts.items())
        print(f"{cls.KIND}: {examples} examples ({detail})", flush=True)
    seconds = time.perf_counter() - started
    print(f"total: {total} examples over {len(types)} types, {failures} failed ({seconds:.0f} s)")
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
