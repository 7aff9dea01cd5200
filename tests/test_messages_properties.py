"""Properties of the codec, for every message type, on generated and mutated payloads.

For each type in :data:`services.messages.MESSAGE_TYPES`:

- ``round_trip``: a generated valid message survives ``encode``/``decode`` unchanged,
  and encoding it again gives the same bytes;
- ``random_bytes``: arbitrary bytes, any msgpack value, a map of the type's kind
  and version with random values for some of its fields;
- ``mutated``: a valid message's wire map with fields dropped, added, retyped, set
  out of range, arrays reshaped, retyped or cut, meta values of the wrong kind, a
  value nested past the unpacker's stack;
- ``damaged``: a valid payload truncated, with bytes flipped, inserted or deleted.

For every payload the decoder either returns a valid message (it encodes again and
decodes to the same) or raises :class:`~services.messages.BadMessage` with one of
its :data:`~services.messages.REASONS`: never anything else.

``HYPOTHESIS_EXAMPLES`` is the examples per type, shared evenly by its four properties
(default 400; about 30 s in all on a busy two-core machine); a long run::

    HYPOTHESIS_EXAMPLES=10000 .venv/bin/python -m pytest -q tests/test_messages_properties.py

``bench/message_fuzz.py`` runs the same properties and counts the examples. Neither
keeps an example database (hypothesis's ``.hypothesis/`` holds only its caches, which
it git-ignores itself): a failure prints its smallest example and the
``@reproduce_failure`` line that replays it.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Callable
from typing import Any

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from services.messages import (
    DIMENSIONS,
    MAX_COUNT,
    MAX_META,
    MAX_TEXT,
    MESSAGE_TYPES,
    META_KEYS,
    REASONS,
    ArraySpec,
    BadMessage,
    LearnerStatus,
    Message,
    MetaValue,
    TaskLoad,
    TextsSpec,
    TransitionBatch,
    Weights,
    decode,
    encode,
)


def _flushing_denormals() -> bool:
    """Whether the CPU flushes subnormal floats to zero (process-wide state)."""
    return bool(np.float64(5e-324) * np.float64(1.0) == 0.0)


@pytest.fixture(autouse=True)
def subnormal_floats():
    """Hypothesis draws subnormal floats and refuses to run where the CPU flushes them,
    which ``early.torch_setup.configure_torch`` turns on for the whole process when an
    earlier test in the same run configured torch; off here, as it was, after."""
    import torch

    flushing = _flushing_denormals()
    if flushing:
        torch.set_flush_denormal(False)
    yield
    if flushing:
        torch.set_flush_denormal(True)


DEFAULT_EXAMPLES = 400  # per message type, over its properties
TYPES = sorted(MESSAGE_TYPES.values(), key=lambda cls: cls.KIND)
SMALL_ROWS = 24  # the largest named dimension generated (the bounds have their own tests)


def examples_per_property(per_type: int) -> int:
    """Each property's share of ``per_type`` examples (at least one)."""
    return max(1, -(-per_type // len(PROPERTIES)))


# --------------------------------------------------------------------------- valid messages

FINITE = st.floats(allow_nan=False, allow_infinity=False)
FINITE_F32 = st.floats(width=32, allow_nan=False, allow_infinity=False)
TEXT = st.text(max_size=MAX_TEXT) | st.text(min_size=MAX_TEXT, max_size=MAX_TEXT)
KEY = st.text(min_size=1, max_size=24) | st.text(min_size=MAX_TEXT, max_size=MAX_TEXT)
META_VALUE: st.SearchStrategy[Any] = (
    FINITE | st.integers(-(2**63), 2**64 - 1) | st.text(max_size=MAX_TEXT) | st.booleans()
)
META_KIND = {
    "seconds": st.floats(min_value=0, allow_infinity=False) | st.integers(0, MAX_COUNT),
    "number": FINITE | st.integers(-(2**63), 2**64 - 1),
    "count": st.integers(0, MAX_COUNT),
    "flag": st.booleans(),
    "text": st.text(max_size=MAX_TEXT),
}


def float32s(shape: tuple[int, ...]) -> st.SearchStrategy[np.ndarray]:
    return hnp.arrays(np.float32, shape, elements=FINITE_F32)


@st.composite
def metas(draw: st.DrawFn) -> dict[str, MetaValue]:
    """A demo's meta: some of the known keys, each of its kind, and other keys of any kind."""
    known = draw(st.lists(st.sampled_from(sorted(META_KEYS)), unique=True))
    meta = {key: draw(META_KIND[META_KEYS[key]]) for key in known}
    others = draw(
        st.dictionaries(
            KEY.filter(lambda k: k not in META_KEYS), META_VALUE, max_size=MAX_META - len(meta)
        )
    )
    return {**meta, **others}


TENSORS = st.dictionaries(
    KEY, hnp.array_shapes(min_dims=0, max_dims=3, min_side=0, max_side=6).flatmap(float32s)
)


def field_values(cls: type[Message], name: str, spec: Any, dims: dict[str, int]) -> Any:
    """The strategy of one field of a valid ``cls``."""
    if isinstance(spec, ArraySpec):
        shape = tuple(dims[d] if isinstance(d, str) else d for d in spec.shape)
        return float32s(shape)
    if isinstance(spec, TextsSpec):
        return st.lists(TEXT, min_size=dims[spec.length], max_size=dims[spec.length])
    if spec is int:
        low, high = cls._RANGES[name]
        return st.integers(low, high)
    if spec is float:
        if (cls, name) in ((TaskLoad, "session_seconds"), (LearnerStatus, "no_demonstrator")):
            return st.floats(min_value=0, allow_infinity=False)
        return FINITE
    if spec is bool:
        return st.booleans()
    if spec is str:
        return TEXT
    if spec == dict[str, np.ndarray]:
        return TENSORS
    if spec == dict[str, MetaValue]:
        return metas()
    raise AssertionError(f"no strategy for {cls.__name__}.{name}: {spec!r}")


@st.composite
def messages(draw: st.DrawFn, cls: type[Message]) -> Message:
    """A valid ``cls``: every field in its bounds, named dimensions that agree."""
    dims = {
        name: draw(st.integers(low, min(high, SMALL_ROWS)))
        for name, (low, high) in DIMENSIONS.items()
    }
    dims["T+1"] = dims["T"] + 1
    values = {
        name: draw(field_values(cls, name, spec, dims))
        for name, spec in cls._FIELDS.items()
        if name != "version"
    }
    if cls is TransitionBatch:  # only the last step can be terminal, and then it ends
        terminated = np.zeros(dims["N"], np.float32)
        if draw(st.booleans()):
            terminated[-1] = 1.0
            values["episode_end"] = True
        values["terminated"] = terminated
    return cls(**values)


def assert_same(a: Message, b: Message) -> None:
    assert type(a) is type(b)
    for f in dataclasses.fields(a):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if isinstance(x, np.ndarray):
            assert y.dtype == x.dtype and y.shape == x.shape, f.name
            np.testing.assert_array_equal(y, x, err_msg=f.name)
        elif f.name == "tensors":
            assert list(x) == list(y)
            for name in x:
                assert y[name].shape == x[name].shape, name
                np.testing.assert_array_equal(y[name], x[name], err_msg=name)
        else:
            assert x == y and type(x) is type(y), f.name


# --------------------------------------------------------------------------- bad payloads

# Integers around every bound the codec has, and msgpack's extremes.
EDGE_INTS = st.sampled_from(
    [-(2**63), -(2**53), -2, -1, 0, 1, 20, 21, 10_000, 10_001, MAX_COUNT, MAX_COUNT + 1]
) | st.sampled_from([2**63 - 1, 2**63, 2**64 - 1])
WIRE_VALUE: st.SearchStrategy[Any] = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(-(2**63), 2**64 - 1)
    | EDGE_INTS
    | st.floats()
    | st.text(max_size=MAX_TEXT + 2)
    | st.binary(max_size=64),
    lambda inner: (
        st.lists(inner, max_size=4)
        | st.dictionaries(st.text(max_size=8) | st.binary(max_size=8), inner, max_size=4)
    ),
    max_leaves=12,
)
DTYPES = st.sampled_from([">f4", "<f8", "<f2", "|u1", "<i4", "f4", "float32", "", "<f4 ", "<f4"])
SHAPES = st.lists(st.integers(0, 2**64 - 1) | EDGE_INTS.filter(lambda i: i >= 0), max_size=70)
HUGE_SIDES = st.sampled_from([2**64 - 1, 2**63, 2**63 - 1, 2**62, 2**31])
HUGE_SIDES |= st.integers(2**31, 2**64 - 1)
DEEP = "\x00deep\x00"  # a placeholder, spliced into the payload as a list nested this deep


def array_slots(wire: dict[str, Any], cls: type[Message]) -> list[tuple[dict[str, Any], str]]:
    """Where the array maps of a message's wire are: (the map that holds one, its key)."""
    slots = [(wire, n) for n, s in cls._FIELDS.items() if isinstance(s, ArraySpec) and n in wire]
    if cls is Weights and isinstance(wire.get("tensors"), dict):
        slots += [(wire["tensors"], name) for name in wire["tensors"]]
    return [(holder, key) for holder, key in slots if isinstance(holder[key], dict)]


def mutate_array(draw: st.DrawFn, a: dict[str, Any]) -> None:
    how = draw(st.sampled_from(["rank", "shape", "data", "nan", "dtype", "keys"]))
    if how == "dtype":
        a["dtype"] = draw(DTYPES | WIRE_VALUE)
    elif how == "shape":
        a["shape"] = draw(SHAPES | WIRE_VALUE)
    elif how == "data":
        data = a.get("data", b"")
        if isinstance(data, bytes) and data and draw(st.booleans()):
            a["data"] = data[: draw(st.integers(0, len(data) - 1))]
        else:
            a["data"] = draw(st.binary(max_size=256) | WIRE_VALUE)
    elif how == "nan":  # well-formed, not finite
        data = bytearray(a.get("data", b"")) if isinstance(a.get("data"), bytes) else bytearray()
        if len(data) >= 4:
            at = 4 * draw(st.integers(0, len(data) // 4 - 1))
            data[at : at + 4] = np.float32(
                draw(st.sampled_from([np.nan, np.inf, -np.inf]))
            ).tobytes()
        a["data"] = bytes(data)
    elif how == "keys":
        if draw(st.booleans()) and a:
            del a[draw(st.sampled_from(sorted(a)))]
        else:
            a[draw(st.text(max_size=8))] = draw(WIRE_VALUE)
    else:  # a consistent array of the wrong rank or size: zero-size ones with huge sides too
        many = st.lists(st.just(1), min_size=60, max_size=70)  # numpy's limit is 64
        shape = draw(st.lists(st.integers(0, 5), max_size=10) | many)
        if draw(st.booleans()):
            shape.append(0)
            shape.insert(0, draw(HUGE_SIDES))
        a["shape"] = shape
        elements = int(np.prod(shape, dtype=object)) if shape else 1
        a["data"] = bytes(4 * elements) if elements < 10_000 else b""


# The array ones first: hypothesis draws the first choice most, and they reach deepest.
MUTATIONS = ["array", "int", "meta", "retype", "array", "text", "int", "deep", "add", "drop"]
MUTATIONS += ["header", "texts"]


def can(mutation: str, wire: dict[str, Any], cls: type[Message]) -> bool:
    """Whether ``mutation`` changes something in ``wire`` (a message of ``cls``)."""
    if mutation == "array":
        return bool(array_slots(wire, cls))
    if mutation == "meta":
        return isinstance(wire.get("meta"), dict)
    if mutation == "text":
        return any(s is str for s in cls._FIELDS.values())
    if mutation == "texts":
        return any(isinstance(s, TextsSpec) for s in cls._FIELDS.values())
    if mutation == "int":
        return any(s is int and n != "version" for n, s in cls._FIELDS.items())
    if mutation in ("drop", "retype"):
        return bool(set(wire) - {"kind", "version"})
    return True


def random_payloads(cls: type[Message]) -> st.SearchStrategy[bytes]:
    """Random bytes; a random msgpack value; a map of ``cls``'s kind with random fields."""
    maps = st.fixed_dictionaries(
        {"kind": st.just(cls.KIND), "version": st.just(1)},
        optional={name: WIRE_VALUE for name in cls._FIELDS if name != "version"},
    )
    return st.one_of(st.binary(max_size=512), WIRE_VALUE, maps).map(
        lambda value: value if isinstance(value, bytes) else msgpack.packb(value)
    )


@st.composite
def mutated_payloads(draw: st.DrawFn, cls: type[Message]) -> bytes:
    """A valid message's wire with one to three things wrong (or, rarely, nothing)."""
    wire = msgpack.unpackb(encode(draw(messages(cls))), raw=False)
    deep = 0
    for _ in range(draw(st.sampled_from([1, 1, 1, 2, 3]))):  # mostly one: it goes deeper
        keys = sorted(set(wire) - {"kind", "version"})  # those two: "header"
        how = draw(st.sampled_from([m for m in MUTATIONS if can(m, wire, cls)]))
        if how == "header":
            key = draw(st.sampled_from(["kind", "version"]))
            if draw(st.booleans()):
                wire.pop(key, None)
            else:
                wire[key] = draw(WIRE_VALUE | st.sampled_from(sorted(MESSAGE_TYPES)))
        elif how == "drop" and keys:
            del wire[draw(st.sampled_from(keys))]
        elif how == "add":
            wire[draw(st.text(max_size=12))] = draw(WIRE_VALUE)
        elif how == "retype" and keys:
            wire[draw(st.sampled_from(keys))] = draw(WIRE_VALUE)
        elif how == "int":
            ints = [n for n, s in cls._FIELDS.items() if s is int and n != "version"]
            if ints:
                wire[draw(st.sampled_from(ints))] = draw(
                    EDGE_INTS | st.integers(-(2**63), 2**64 - 1)
                )
        elif how == "array" and (slots := array_slots(wire, cls)):
            holder, key = draw(st.sampled_from(slots))
            mutate_array(draw, holder[key])
        elif how == "meta" and isinstance(wire.get("meta"), dict):
            key = draw(st.sampled_from(sorted(META_KEYS)) | KEY)
            wire["meta"][key] = draw(WIRE_VALUE)
            if draw(st.booleans()):
                wire["meta"].update({f"k{i}": i for i in range(MAX_META)})
        elif how == "text":
            texts = [n for n, s in cls._FIELDS.items() if s is str]
            if texts:
                size = draw(st.integers(MAX_TEXT - 1, MAX_TEXT + 2))
                wire[draw(st.sampled_from(texts))] = "x" * size
        elif how == "texts":
            lists = [n for n, s in cls._FIELDS.items() if isinstance(s, TextsSpec) and n in wire]
            if lists and isinstance(items := wire[draw(st.sampled_from(lists))], list):
                change = draw(st.sampled_from(["drop", "append", "long"]))
                if change == "drop" and items:
                    del items[draw(st.integers(0, len(items) - 1))]
                elif change == "append":
                    items.append(draw(WIRE_VALUE))
                else:
                    items.append("x" * draw(st.integers(MAX_TEXT - 1, MAX_TEXT + 2)))
        elif how == "deep":
            wire[draw(st.sampled_from(sorted(wire)))] = DEEP
            # str() of a list recurses out near 1000 deep; the unpacker stops at 1024.
            deep = draw(st.sampled_from([1023, 1024, 1000, 1025]) | st.integers(400, 1100))
    payload = msgpack.packb(wire, use_bin_type=True)
    if deep:
        payload = payload.replace(msgpack.packb(DEEP), b"\x91" * deep + b"\xc0")
    return payload


@st.composite
def damaged_payloads(draw: st.DrawFn, cls: type[Message]) -> bytes:
    """A valid payload cut short, or with bytes flipped, inserted or deleted."""
    payload = bytearray(encode(draw(messages(cls))))
    for _ in range(draw(st.integers(1, 3))):
        how = draw(st.sampled_from(["truncate", "flip", "insert", "delete"]))
        at = draw(st.integers(0, max(0, len(payload) - 1)))
        if how == "truncate":
            del payload[at:]
        elif how == "flip" and payload:
            payload[at] ^= draw(st.integers(1, 255))
        elif how == "insert":
            payload[at:at] = draw(st.binary(min_size=1, max_size=9))
        else:
            del payload[at : at + draw(st.integers(1, 9))]
    return bytes(payload)


# --------------------------------------------------------------------------- the properties


def check_round_trip(msg: Message) -> None:
    payload = encode(msg)
    back = decode(payload, type(msg))
    assert_same(back, msg)
    assert encode(back) == payload


def check_decoder(cls: type[Message], payload: bytes) -> None:
    """``decode`` gives a valid message or a :class:`BadMessage` with a known reason."""
    try:
        msg = decode(payload, cls)
    except BadMessage as err:
        assert err.reason in REASONS, err
        return
    assert type(msg) is cls
    assert_same(decode(encode(msg), cls), msg)  # valid: what a sender may send, unchanged


PROPERTIES: dict[str, Callable[[type[Message]], tuple[st.SearchStrategy[Any], Callable]]] = {
    "round_trip": lambda cls: (messages(cls), check_round_trip),
    "random_bytes": lambda cls: (random_payloads(cls), lambda p: check_decoder(cls, p)),
    "mutated": lambda cls: (mutated_payloads(cls), lambda p: check_decoder(cls, p)),
    "damaged": lambda cls: (damaged_payloads(cls), lambda p: check_decoder(cls, p)),
}


def run_property(
    cls: type[Message], name: str, examples: int, tally: list[int] | None = None
) -> int:
    """Run property ``name`` on ``cls`` for ``examples`` examples; how many ran, also
    counted in ``tally[0]`` as they run (a failure raises, with hypothesis's smallest
    failing example in its notes)."""
    strategy, check = PROPERTIES[name](cls)
    ran = [0] if tally is None else tally

    @settings(
        max_examples=examples,
        deadline=None,  # the machine is shared: a slow example is not a failure
        database=None,  # no examples saved in the work tree
        print_blob=True,  # but say how to replay a failure
        suppress_health_check=[
            HealthCheck.too_slow,
            HealthCheck.data_too_large,
            HealthCheck.filter_too_much,
            HealthCheck.large_base_example,
        ],
    )
    @given(strategy)
    def prop(value: Any) -> None:
        ran[0] += 1
        check(value)

    prop()
    return ran[0]


@pytest.mark.parametrize("name", list(PROPERTIES))
@pytest.mark.parametrize("cls", TYPES, ids=lambda cls: cls.KIND)
def test_the_codec_property_holds(cls: type[Message], name: str):
    per_type = int(os.environ.get("HYPOTHESIS_EXAMPLES", DEFAULT_EXAMPLES))
    assert run_property(cls, name, examples_per_property(per_type)) > 0
