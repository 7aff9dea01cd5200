"""What goes over the bus: one frozen dataclass per message, a msgpack codec, checks on receipt.

Every message has a class-level ``KIND`` and a ``version`` field. On the wire it is
one msgpack map ``{"kind": KIND, "version": 1, <field>: <value>, ...}``; numpy
arrays travel as ``{"dtype": "<f4", "shape": [N, 4], "data": <raw bytes>}``.
No pickle, ever: a payload from the network is data, never code::

    payload = encode(DemoAck(query_id="q0007", stored=True, duplicate=False))
    ack = decode(payload, DemoAck)         # -> DemoAck, or raises BadMessage
    try:
        decode(b"\\xc1garbage", DemoAck)
    except BadMessage as err:
        err.reason                         # "not_msgpack": a short label for metrics

:func:`decode` trusts nothing: the payload size, the kind, the version, every
field present with its type and no unknown one, array dtypes and shapes (named
dimensions such as ``"N"`` must agree across fields), and every float finite.
:func:`encode` runs the same checks, so a sender learns about a NaN before the
network does, and whatever it sends is something a receiver accepts. Who sent it is
the bus's concern: in a run with a key every payload carries its seal
(:class:`services.seal.Seal`), checked before it is decoded.

Bounds. Whatever a receiver would trip over later is refused here, where it is
counted and dropped before it is stored or acted on:

- every ``int`` field is in ``0 .. MAX_COUNT`` (``2**53 - 1``: a float64, and so
  JSON and a browser, holds it exactly; no run counts that far), except where the
  field says otherwise (``-1`` for "not said", a NASA-TLX scale in ``0 .. 20``, an
  episode's ``length`` in ``1 .. MAX_EPISODE_STEPS``);
- a named dimension is within :data:`DIMENSIONS`: a transition batch or a demo has
  at least one step and at most :data:`MAX_EPISODE_STEPS`. The decoder does not
  know the task, so this is a bound above every task's ``max_steps``; the learner
  also holds batches and demos to its task's ``max_steps``;
- a weights tensor has at most :data:`MAX_TENSOR_RANK` dimensions and at most
  :data:`MAX_TENSOR_ELEMENTS` elements even counting its zero-length dimensions as one;
- a string, a tensor name, a meta key or a meta string is at most :data:`MAX_TEXT`
  characters, and ``meta`` has at most :data:`MAX_META` entries, each of the type
  :data:`META_KEYS` gives its key (any :data:`MetaValue` for other keys).

Whatever the bytes, :func:`decode` returns a valid message or raises
:class:`BadMessage`; ``tests/test_messages_properties.py`` and
``bench/message_fuzz.py`` check that on generated and mutated payloads.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
import operator
import time
import typing
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, ClassVar, TypeVar

import msgpack
import numpy as np

from early.envs import ACTION_DIM, OBS_DIM
from early.trajectory import Trajectory

SCHEMA_VERSION = 1
MiB = 1 << 20
DEFAULT_MAX_BYTES = 8 * MiB

FLOAT32 = "<f4"  # little-endian on the wire whatever the host: dtype.str, not dtype.name

MAX_COUNT = 2**53 - 1  # the largest counter, version or id number: exact as a float64
MAX_EPISODE_STEPS = 10_000  # steps of any task's episode (the shipped tasks stop at 200)
MAX_HISTORY = 10_000  # starts in the broker's shifting history (a run's is about 20)
MAX_TEXT = 256  # characters of a string field, a tensor name, a meta key or meta string
MAX_META = 64  # entries of a demo's meta
MAX_TENSOR_RANK = 8  # dimensions of a weights tensor (a state dict's are 0 to 2)
MAX_TENSOR_ELEMENTS = (64 << 20) // 4  # a weights message's byte limit in float32s

# (lowest, highest) of each named dimension of an array field.
DIMENSIONS: dict[str, tuple[int, int]] = {
    "N": (1, MAX_EPISODE_STEPS),  # a transition batch: an empty one is not a batch
    "T": (1, MAX_EPISODE_STEPS),  # a demo's steps
    "T+1": (2, MAX_EPISODE_STEPS + 1),  # and its observations
    "H": (0, MAX_HISTORY),  # the broker's history is empty until the first episode
    "Q": (0, MAX_HISTORY),  # the queries the broker lists as pending, none most of the time
}

# The reasons a payload is refused; they label the rejected-messages counter, to which
# services.bus.subscribe adds "handler_error" (the receiving code raised) and "decode_error".
REASONS = (
    "too_large",
    "not_msgpack",
    "bad_type",
    "wrong_kind",
    "bad_version",
    "missing_field",
    "unknown_field",
    "bad_dtype",
    "bad_shape",
    "not_finite",
    "bad_value",
    "too_long",
)


class BadMessage(ValueError):
    """A payload that is not a valid message; ``reason`` is one of :data:`REASONS`."""

    def __init__(self, reason: str, detail: str = ""):
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason
        self.detail = detail


@dataclass(frozen=True)
class ArraySpec:
    """An array field: its dtype and shape, ``int`` fixed, ``str`` named, ``None`` free."""

    shape: tuple[int | str | None, ...]
    dtype: str = FLOAT32


def array(*shape: int | str | None, dtype: str = FLOAT32, empty: bool = False) -> Any:
    """Declare a numpy array field of a message: ``obs: np.ndarray = array("N", OBS_DIM)``;
    ``empty``: by default none long along its named dimensions (those that may be 0)."""
    spec = ArraySpec(tuple(shape), dtype)
    if not empty:
        return field(metadata={"array": spec})
    zeros = tuple(0 if isinstance(d, str) else d for d in shape)
    return field(default_factory=lambda: np.zeros(zeros, dtype), metadata={"array": spec})


@dataclass(frozen=True)
class TextsSpec:
    """A list-of-strings field whose length is a named dimension, as an array's can be."""

    length: str


def texts(length: str) -> Any:
    """Declare a list of strings, as long as a named dimension and by default empty:
    ``held_by: list[str] = texts("Q")``."""
    return field(default_factory=list, metadata={"texts": TextsSpec(length)})


def integer(low: int = 0, high: int = MAX_COUNT, **kwargs: Any) -> Any:
    """Declare an ``int`` field with other bounds than ``0 .. MAX_COUNT``:
    ``last_batch: int = integer(-1, default=-1)``."""
    return field(metadata={"range": (low, high)}, **kwargs)


def now() -> float:
    """Wall-clock seconds, the clock of every ``*_at`` field (compared across machines)."""
    return time.time()


class Message:
    """Base of every message; subclasses are frozen, keyword-only dataclasses."""

    KIND: ClassVar[str]
    MAX_BYTES: ClassVar[int] = DEFAULT_MAX_BYTES
    _FIELDS: ClassVar[dict[str, Any]]  # field name -> type hint or ArraySpec
    _RANGES: ClassVar[dict[str, tuple[int, int]]]  # int field name -> (lowest, highest)

    version: int

    def check(self) -> None:
        """Relations between fields that shapes cannot say; raise :class:`BadMessage`."""


M = TypeVar("M", bound=Message)
MESSAGE_TYPES: dict[str, type[Message]] = {}


def message(kind: str) -> typing.Callable[[type[M]], type[M]]:
    """Class decorator: make ``cls`` a frozen message dataclass of ``kind`` and register it."""

    def wrap(cls: type[M]) -> type[M]:
        if kind in MESSAGE_TYPES:
            raise ValueError(f"message kind {kind!r} is declared twice")
        cls = dataclass(frozen=True, kw_only=True)(cls)
        hints = typing.get_type_hints(cls)
        cls.KIND = kind
        cls._FIELDS = {
            f.name: f.metadata.get("array", f.metadata.get("texts", hints[f.name]))
            for f in dataclasses.fields(cls)
        }
        cls._RANGES = {
            f.name: f.metadata.get("range", (0, MAX_COUNT))
            for f in dataclasses.fields(cls)
            if hints[f.name] is int and f.name != "version"  # the version is checked first
        }
        MESSAGE_TYPES[kind] = cls
        return cls

    return wrap


# --------------------------------------------------------------------------- the messages

MetaValue = float | int | str | bool

# The meta keys receivers read, and what each must hold; any other key holds any MetaValue.
# "seconds": a finite int or float, 0 or more; "count": an int in 0 .. MAX_COUNT;
# "number": a finite int or float; "flag": a bool; "text": a string.
META_KEYS: dict[str, str] = {
    "human_seconds": "seconds",  # a person's time on the demo (the learner's human_demos.csv)
    "human_retries": "count",  # their retries (ditto)
    "planning_seconds": "seconds",  # an RRT* worker's planning time
    "request_attempt": "count",  # the DemoRequest.attempt answered
    "guided": "flag",  # a teaching station's guided mode
    "planner": "text",  # "rrt*", "human", ..
    "start_x": "number",  # where a person started, when not guided
    "start_y": "number",
}


@message("transitions")
class TransitionBatch(Message):
    """``N`` consecutive roll-out steps of one actor, numbered by ``seq`` so the learner can
    count losses; ``episode_end`` when they end an episode.

    An actor cuts its episodes into batches of a few steps (and sends what it has
    before it waits for credit), so the learner trains while the episode goes on.
    Sent best-effort (see :func:`services.bus.publisher`): a lost batch is lost
    off-policy data, and the gap in ``seq`` makes the loss visible.
    """

    actor_id: str
    seq: int
    policy_version: int = integer(-1)  # -1: no weights yet (the actor's own)
    obs: np.ndarray = array("N", OBS_DIM)
    actions: np.ndarray = array("N", ACTION_DIM)
    rewards: np.ndarray = array("N")
    next_obs: np.ndarray = array("N", OBS_DIM)
    terminated: np.ndarray = array("N")  # 1.0 where the episode ended (no bootstrap)
    # The actor's total env steps after this batch, lost batches included: what credit
    # counts in (0: unknown, the learner then counts what it received).
    env_steps: int = 0
    episode_end: bool = True  # the last step is the episode's last (terminated or truncated)
    sent_at: float = field(default_factory=now)
    version: int = SCHEMA_VERSION

    def check(self) -> None:
        done = self.terminated
        if not ((done == 0.0) | (done == 1.0)).all():
            raise BadMessage("bad_value", "terminated holds values other than 0 and 1")
        if done[:-1].any():
            raise BadMessage("bad_value", "only the last step of a batch can be terminal")
        if done[-1] and not self.episode_end:
            raise BadMessage("bad_value", "a terminal last step must end the episode")


@message("episode")
class EpisodeSummary(Message):
    """What the query broker needs from one finished episode: ``phi = s0`` and its uncertainty."""

    actor_id: str
    episode: int
    policy_version: int = integer(-1)
    phi: np.ndarray = array(OBS_DIM)
    uncertainty: float
    episode_return: float
    length: int = integer(1, MAX_EPISODE_STEPS)
    success: bool
    env_steps: int  # the actor's total env steps when the episode ended
    # The seq of the episode's last TransitionBatch (-1: not said).
    last_batch: int = integer(-1, default=-1)
    sent_at: float = field(default_factory=now)
    version: int = SCHEMA_VERSION


@message("weights")
class Weights(Message):
    """Policy parameters of ``version``: ``state_dict`` tensors as float32 numpy arrays."""

    MAX_BYTES: ClassVar[int] = 64 * MiB
    MAX_TENSORS: ClassVar[int] = 1024

    policy_version: int = integer(-1)  # -1: a marker, never a policy an actor keeps for long
    tensors: dict[str, np.ndarray]
    sent_at: float = field(default_factory=now)
    version: int = SCHEMA_VERSION


@message("demo_request")
class DemoRequest(Message):
    """The broker asks one demonstrator for an episode from ``feature``; retries keep the id."""

    query_id: str
    feature: np.ndarray = array(OBS_DIM)
    attempt: int
    issued_at: float
    deadline: float  # wall-clock seconds; an answer after it may be ignored
    env_step: int  # the learner's env step when the query was made
    version: int = SCHEMA_VERSION


@message("demo")
class Demo(Message):
    """A demonstrator's answer to ``query_id``: a whole episode from the queried state.

    ``meta`` carries small facts about how it was made, e.g. ``{"human_seconds": 41.0}``:
    at most :data:`MAX_META` of them, each of the type :data:`META_KEYS` gives its key.
    """

    query_id: str
    worker_id: str
    observations: np.ndarray = array("T+1", OBS_DIM)
    actions: np.ndarray = array("T", ACTION_DIM)
    rewards: np.ndarray = array("T")
    terminated: bool
    truncated: bool
    meta: dict[str, MetaValue] = field(default_factory=dict)
    sent_at: float = field(default_factory=now)
    version: int = SCHEMA_VERSION

    def check(self) -> None:
        steps = len(self.actions)
        if steps < 1 or len(self.observations) != steps + 1:
            raise BadMessage(
                "bad_shape", f"observations {len(self.observations)} for {steps} actions"
            )

    @property
    def trajectory(self) -> Trajectory:
        return Trajectory(
            self.observations, self.actions, self.rewards, self.terminated, self.truncated
        )

    @classmethod
    def from_trajectory(
        cls,
        query_id: str,
        worker_id: str,
        trajectory: Trajectory,
        meta: Mapping[str, MetaValue] | None = None,
    ) -> Demo:
        return cls(
            query_id=query_id,
            worker_id=worker_id,
            observations=trajectory.observations,
            actions=trajectory.actions,
            rewards=trajectory.rewards,
            terminated=bool(trajectory.terminated),
            truncated=bool(trajectory.truncated),
            meta=dict(meta or {}),
        )


@message("demo_ack")
class DemoAck(Message):
    """The learner's answer to a :class:`Demo`, sent only after the demo is durably stored.

    ``stored`` is true when the demo is on disk, now or from an earlier copy
    (then ``duplicate`` is true too); ``stored=False`` is a refusal, not a
    transport failure, so a sender stops resending.
    """

    query_id: str
    stored: bool
    duplicate: bool
    sent_at: float = field(default_factory=now)
    version: int = SCHEMA_VERSION


@message("demo_return")
class DemoReturn(Message):
    """A demonstrator gives a request back unanswered, e.g. a person closed the station's page.

    The broker re-sends the same query id (``attempt + 1``) to a free demonstrator; a
    return for a query no longer held by ``worker_id`` changes nothing, so a late or
    repeated return can never send a query twice.
    """

    query_id: str
    worker_id: str
    attempt: int  # the attempt given back
    reason: str  # a short label: "page_closed", "no_teacher", ..
    sent_at: float = field(default_factory=now)
    version: int = SCHEMA_VERSION


TLX_SCALES = ("mental", "physical", "temporal", "performance", "effort", "frustration")


@message("task_load")
class TaskLoad(Message):
    """A person's NASA-TLX ratings at the end of a teaching session, for ``task_load.csv``.

    Sent like a demo, resent until the learner's :class:`DemoAck` of ``query_id`` (the
    form's own id, e.g. ``"tlx-human-0-1"``) on ``keys.task_load_ack``; each scale is 0-20.
    """

    query_id: str
    station_id: str
    session_seconds: float
    demos: int
    mental: int = integer(0, 20)
    physical: int = integer(0, 20)
    temporal: int = integer(0, 20)
    performance: int = integer(0, 20)
    effort: int = integer(0, 20)
    frustration: int = integer(0, 20)
    sent_at: float = field(default_factory=now)
    version: int = SCHEMA_VERSION

    def check(self) -> None:
        if self.session_seconds < 0:
            raise BadMessage("bad_value", "session_seconds must not be negative")


@message("broker_status")
class BrokerStatus(Message):
    """The broker's view, about once a second: the rule's history, the budget, who holds what.

    ``history`` holds the ``H`` starts of the shifting history, oldest first, with their
    ``uncertainties``; ``threshold`` is -1 until the history is full. The ``Q`` pending
    queries are listed oldest first: each one's id, the demonstrator holding it ("" while
    it waits for one), seconds since it went to them (-1 while waiting) and since it was
    made, and how many times it was sent. Teaching stations draw the history (where the
    agent is unsure) and ``early status --connect`` the queries; nobody depends on
    receiving every copy.
    """

    history: np.ndarray = array("H", OBS_DIM)
    uncertainties: np.ndarray = array("H")
    threshold: float
    answered: int
    pending: int
    budget: int
    demonstrators: int
    held_queries: list[str] = texts("Q")
    held_by: list[str] = texts("Q")
    held_seconds: np.ndarray = array("Q", empty=True)
    pending_seconds: np.ndarray = array("Q", empty=True)
    attempts: np.ndarray = array("Q", empty=True)  # whole numbers, exact in float32 to 2**24
    sent_at: float = field(default_factory=now)
    version: int = SCHEMA_VERSION


@message("credit")
class Credit(Message):
    """Flow control from the learner: actor ``actor_id`` may step until its total reaches ``grant``.

    ``grant`` is cumulative, not an increment, so a lost or repeated credit is
    harmless: the latest one wins.
    """

    actor_id: str
    grant: int
    env_step: int  # the learner's count of env steps received, for the actor's metrics
    # The actor's own count at its last batch the learner has trained on (-1: not said).
    # An actor scores a finished episode once this reaches the episode's end, with the
    # critics the learner sent before this credit: those that trained on all of it.
    consumed: int = integer(-1, default=-1)
    # The version of those critics (-1: not said). They travel on another key, and each
    # subscriber has its own thread, so this credit can be handled before they are: the
    # actor waits until it holds critics of at least this version.
    critics: int = integer(-1, default=-1)
    sent_at: float = field(default_factory=now)
    version: int = SCHEMA_VERSION


@message("status")
class LearnerStatus(Message):
    """The learner's progress, a few times a second: what the launcher's progress bar shows.

    ``success_rate`` is -1 before the first evaluation; ``done`` is set once, when
    the run directory's summary is written.
    """

    env_step: int
    total_steps: int
    updates: int
    success_rate: float
    demos_used: int
    demo_budget: int
    steps_per_second: float
    done: bool
    demonstrators: int = 0  # demonstrators with a liveliness token
    # Seconds since the last demonstrator went while demos are still owed (0: not so).
    no_demonstrator: float = 0.0
    sent_at: float = field(default_factory=now)
    version: int = SCHEMA_VERSION

    def check(self) -> None:
        if self.no_demonstrator < 0:
            raise BadMessage("bad_value", "no_demonstrator must not be negative")


# --------------------------------------------------------------------------- the codec


def encode(msg: Message) -> bytes:
    """The msgpack bytes of ``msg``, checked as a receiver would check them."""
    cls = type(msg)
    wire: dict[str, Any] = {"kind": cls.KIND}
    for name, spec in cls._FIELDS.items():
        wire[name] = _to_wire(name, spec, getattr(msg, name))
    # The same checks as decode: never send what a receiver refuses. Arrays are read in
    # place (no copies): a weights message is most of a megabyte, sent after every update.
    _from_wire(wire, cls, copy=False)
    return msgpack.packb(wire, use_bin_type=True)


def decode(payload: bytes, expected: type[M], max_bytes: int | None = None) -> M:
    """The ``expected`` message in ``payload``, or :class:`BadMessage` with the reason."""
    limit = expected.MAX_BYTES if max_bytes is None else max_bytes
    if len(payload) > limit:
        raise BadMessage("too_large", f"{len(payload)} bytes > {limit}")
    try:
        wire = msgpack.unpackb(payload, raw=False, strict_map_key=True)
    except Exception as err:  # ExtraData, FormatError, StackError, UnicodeDecodeError, ..
        raise BadMessage("not_msgpack", type(err).__name__) from None
    return _from_wire(wire, expected)


def _to_wire(name: str, spec: Any, value: Any) -> Any:
    """Python value -> msgpack value. Lenient about numpy scalars and float64 arrays, which
    senders have everywhere; anything else is passed on as it is for the checks to refuse."""
    if isinstance(spec, ArraySpec):
        return _array_to_wire(name, value, spec.dtype)
    if isinstance(spec, TextsSpec) and isinstance(value, tuple):
        return list(value)
    if spec is int and isinstance(value, numbers.Integral) and not isinstance(value, bool):
        return operator.index(value)  # np.int64 yes, 3.7 no
    if spec is float and isinstance(value, numbers.Real) and not isinstance(value, bool):
        return float(value)
    if spec is bool and isinstance(value, np.bool_):
        return bool(value)
    if spec == dict[str, np.ndarray] and isinstance(value, Mapping):
        return {k: _array_to_wire(f"{name}[{k}]", v, FLOAT32) for k, v in value.items()}
    if spec == dict[str, MetaValue] and isinstance(value, Mapping):
        return {k: v.item() if isinstance(v, np.generic) else v for k, v in value.items()}
    return value


def _array_to_wire(name: str, value: Any, dtype: str) -> dict[str, Any]:
    try:  # not ascontiguousarray: it makes a 0-d array 1-d, and tobytes() is C order anyway
        a = np.asarray(value, dtype=dtype)
    except (TypeError, ValueError):
        raise BadMessage("bad_type", f"{name} is not a numeric array") from None
    return {"dtype": a.dtype.str, "shape": list(a.shape), "data": a.tobytes()}


def _from_wire(wire: Any, cls: type[M], copy: bool = True) -> M:
    if not isinstance(wire, dict):
        raise BadMessage("bad_type", f"top level is {type(wire).__name__}, not a map")
    if "kind" not in wire:
        raise BadMessage("missing_field", "kind")
    if wire["kind"] != cls.KIND:
        raise BadMessage("wrong_kind", f"{_show(wire['kind'])}, expected {cls.KIND!r}")
    # The version comes before the fields: another version may have other fields.
    if "version" not in wire:
        raise BadMessage("missing_field", "version")
    if type(wire["version"]) is not int or wire["version"] != SCHEMA_VERSION:
        raise BadMessage("bad_version", f"{_show(wire['version'])}, expected {SCHEMA_VERSION}")
    unknown = set(wire) - set(cls._FIELDS) - {"kind"}
    if unknown:
        raise BadMessage("unknown_field", ", ".join(sorted(_show(k) for k in unknown)))
    values: dict[str, Any] = {}
    dims: dict[str, int] = {}
    for name, spec in cls._FIELDS.items():
        if name not in wire:
            raise BadMessage("missing_field", name)
        if isinstance(spec, ArraySpec):
            values[name] = _array_from_wire(name, spec, wire[name], dims, copy=copy)
        elif isinstance(spec, TextsSpec):
            values[name] = _texts_from_wire(name, spec, wire[name], dims)
        else:
            values[name] = _scalar_from_wire(name, spec, wire[name], copy)
        if name in cls._RANGES:
            low, high = cls._RANGES[name]
            if not low <= values[name] <= high:
                raise BadMessage("bad_value", f"{name} = {values[name]} is not in {low}..{high}")
    msg = cls(**values)
    msg.check()
    return msg


def _scalar_from_wire(name: str, spec: Any, value: Any, copy: bool = True) -> Any:
    if spec is str:
        return _text(name, _expect(name, value, str))
    if spec is bool:
        return _expect(name, value, bool)
    if spec is int:
        if type(value) is not int:  # bool is an int to Python, not to us
            raise BadMessage("bad_type", f"{name} is {type(value).__name__}, expected int")
        return value
    if spec is float:
        if type(value) not in (float, int):
            raise BadMessage("bad_type", f"{name} is {type(value).__name__}, expected float")
        if not math.isfinite(value):
            raise BadMessage("not_finite", name)
        return float(value)
    if spec == dict[str, np.ndarray]:
        tensors = _expect(name, value, dict)
        if len(tensors) > Weights.MAX_TENSORS:
            raise BadMessage("too_large", f"{len(tensors)} tensors in {name}")
        return {
            _key(name, k): _array_from_wire(
                f"{name}[{k}]", _ANY_FLOAT32, v, {}, any_rank=True, copy=copy
            )
            for k, v in tensors.items()
        }
    if spec == dict[str, MetaValue]:
        meta = _expect(name, value, dict)
        if len(meta) > MAX_META:
            raise BadMessage("too_large", f"{len(meta)} entries in {name}")
        for k, v in meta.items():
            _meta_value(f"{name}[{_key(name, k)}]", META_KEYS.get(k), v)
        return meta
    raise TypeError(f"no wire rule for field {name}: {spec!r}")  # a schema bug, not bad input


def _array_from_wire(
    name: str,
    spec: ArraySpec,
    value: Any,
    dims: dict[str, int],
    any_rank: bool = False,
    copy: bool = True,
) -> np.ndarray:
    if not isinstance(value, dict) or set(value) != {"dtype", "shape", "data"}:
        raise BadMessage("bad_type", f"{name} is not an array map")
    dtype, shape, data = value["dtype"], value["shape"], value["data"]
    if dtype != spec.dtype:
        raise BadMessage("bad_dtype", f"{name} is {_show(dtype)}, expected {spec.dtype!r}")
    if (
        not isinstance(shape, list)
        or not all(type(d) is int and d >= 0 for d in shape)
        or not isinstance(data, bytes)
    ):
        raise BadMessage("bad_type", f"{name} shape or data")
    if any_rank:  # numpy refuses more than 64 dimensions, and sizes past its index type
        if len(shape) > MAX_TENSOR_RANK:
            raise BadMessage("bad_shape", f"{name} has {len(shape)} dimensions")
        if math.prod(max(d, 1) for d in shape) > MAX_TENSOR_ELEMENTS:
            raise BadMessage("too_large", f"{name} has shape {shape}")
    else:
        if len(shape) != len(spec.shape):
            raise BadMessage("bad_shape", f"{name} has shape {shape}, expected {spec.shape}")
        for got, want in zip(shape, spec.shape, strict=True):
            if isinstance(want, str):
                want = _named_dimension(name, want, got, dims)
            if want is not None and got != want:
                raise BadMessage("bad_shape", f"{name} has shape {shape}, expected {spec.shape}")
    itemsize = np.dtype(spec.dtype).itemsize
    if len(data) != math.prod(shape) * itemsize:
        raise BadMessage("bad_shape", f"{name}: {len(data)} bytes for shape {shape}")
    a = np.frombuffer(data, dtype=spec.dtype).reshape(shape)
    if copy:  # frombuffer over bytes is read-only, and receivers may write (torch, replay)
        a = a.copy()
    if not np.isfinite(a).all():
        raise BadMessage("not_finite", name)
    return a


_ANY_FLOAT32 = ArraySpec(())  # a weights tensor: float32 of any shape


def _named_dimension(name: str, dimension: str, got: int, dims: dict[str, int]) -> int:
    """The size of ``dimension`` in this message: ``got`` if it is the first field to
    say, checked against :data:`DIMENSIONS`; else what the first one said."""
    if dimension not in dims:
        low, high = DIMENSIONS[dimension]
        if got < low:
            raise BadMessage("bad_shape", f"{name}: {dimension} = {got} < {low}")
        if got > high:
            raise BadMessage("too_long", f"{name}: {dimension} = {got} > {high}")
    return dims.setdefault(dimension, got)


def _texts_from_wire(name: str, spec: TextsSpec, value: Any, dims: dict[str, int]) -> list[str]:
    items = _expect(name, value, list)
    if len(items) != _named_dimension(name, spec.length, len(items), dims):
        raise BadMessage("bad_shape", f"{name} has {len(items)} items, expected {spec.length}")
    return [_text(f"{name}[{i}]", _expect(f"{name}[{i}]", v, str)) for i, v in enumerate(items)]


def _expect(name: str, value: Any, typ: type) -> Any:
    if type(value) is not typ:
        raise BadMessage("bad_type", f"{name} is {type(value).__name__}, expected {typ.__name__}")
    return value


def _key(name: str, key: Any) -> str:
    if type(key) is not str or not key:
        raise BadMessage("bad_type", f"{name} has a key that is not a non-empty string")
    return _text(f"a key of {name}", key)


def _text(name: str, value: str) -> str:
    if len(value) > MAX_TEXT:
        raise BadMessage("too_long", f"{name} has {len(value)} characters > {MAX_TEXT}")
    return value


def _meta_value(name: str, kind: str | None, value: Any) -> None:
    """One meta value: a :data:`MetaValue`, of the kind :data:`META_KEYS` gives its key."""
    typ = type(value)
    if typ not in (float, int, str, bool):
        raise BadMessage("bad_type", f"{name} is {typ.__name__}")
    if typ is float and not math.isfinite(value):
        raise BadMessage("not_finite", name)
    if typ is str:
        _text(name, value)
    allowed = {
        None: (float, int, str, bool),
        "seconds": (float, int),
        "number": (float, int),
        "count": (int,),
        "flag": (bool,),
        "text": (str,),
    }[kind]
    if typ not in allowed:
        raise BadMessage("bad_type", f"{name} is {typ.__name__}, expected {kind}")
    if kind == "seconds" and value < 0:
        raise BadMessage("bad_value", f"{name} = {value} is negative")
    if kind == "count" and not 0 <= value <= MAX_COUNT:
        raise BadMessage("bad_value", f"{name} = {value} is not in 0..{MAX_COUNT}")


def _show(value: Any) -> str:
    """A short, safe description of a wire value for an error (``str`` of a deep list
    recurses, and one of a long string is long)."""
    if isinstance(value, str | bytes | int | float | bool) or value is None:
        return repr(value)[:40]
    return type(value).__name__
