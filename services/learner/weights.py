"""Policy weights on the wire: the actor's and critic's state dicts as named float32 arrays.

The learner publishes what an actor needs to act (the policy) after every update,
and what it needs to score a finished roll-out (the online critics) once it has
trained on that roll-out's last step; each tensor is named ``actor.<param>`` or
``critic.<param>``, so a message says which parts it carries::

    Weights(policy_version=7, tensors=sac_tensors(learner.sac, ("actor",)))  # the learner
    load_tensors(sac.actor, sac.critic, msg.tensors)    # an actor: whichever parts came

The learner, which publishes after every update, writes those messages with a
:class:`WeightsWire` instead: the same bytes as ``encode``, for a third of the time.
"""

from __future__ import annotations

import math
import struct
import time
from collections.abc import Iterable

import msgpack
import numpy as np
import torch
from torch import nn

from early.sac import SAC
from services.messages import SCHEMA_VERSION, BadMessage, Weights, encode

PARTS = ("actor", "critic")
# msgpack's bin 8, bin 16 and bin 32 headers: the type byte, then the length.
BIN_HEADER_BYTES = {0xC4: 2, 0xC5: 3, 0xC6: 5}


def live_tensors(sac: SAC, parts: Iterable[str] = PARTS) -> dict[str, torch.Tensor]:
    """``parts`` of ``sac`` an actor uses, the policy (``actor``), the online twin critics
    (``critic``) or both: every entry of their state dicts (buffers too), the live
    tensors themselves, named ``<part>.<name>``."""
    modules = {"actor": sac.actor, "critic": sac.critic}
    return {
        f"{part}.{name}": value
        for part in parts
        for name, value in modules[part].state_dict(keep_vars=True).items()
    }


def sac_tensors(sac: SAC, parts: Iterable[str] = PARTS) -> dict[str, np.ndarray]:
    """:func:`live_tensors` copied out as float32 arrays, for a ``Weights`` message."""
    return {
        name: value.detach().cpu().numpy().astype(np.float32)
        for name, value in live_tensors(sac, parts).items()
    }


def tensor_parts(tensors: dict[str, np.ndarray]) -> set[str]:
    """The parts (``actor``, ``critic``) a message's tensors carry, by their names."""
    return {key.partition(".")[0] for key in tensors}


def load_tensors(
    actor: nn.Module,
    critic: nn.Module,
    tensors: dict[str, np.ndarray],
    parts: Iterable[str] = PARTS,
) -> None:
    """Load the ``parts`` of what :func:`sac_tensors` gave into an actor's copies;
    ``KeyError``/``RuntimeError`` on a mismatch (a learner with other network sizes),
    before anything is changed. A part that came is loaded whole; one that did not
    is left; ``KeyError`` if none of ``parts`` came."""
    received, live = _fitting(actor, critic, tensors, parts)
    with torch.no_grad():
        for part, arrays in received.items():
            for name, value in live[part].items():
                value.copy_(torch.from_numpy(_writable(arrays[name])))


def check_tensors(
    actor: nn.Module,
    critic: nn.Module,
    tensors: dict[str, np.ndarray],
    parts: Iterable[str] = PARTS,
) -> None:
    """Raise what :func:`load_tensors` would (``KeyError``/``RuntimeError``), loading nothing.

    It reads only names and shapes, so a receiving thread can check a message before
    it takes the message's version as its newest.
    """
    _fitting(actor, critic, tensors, parts)


def _fitting(
    actor: nn.Module,
    critic: nn.Module,
    tensors: dict[str, np.ndarray],
    parts: Iterable[str],
) -> tuple[dict[str, dict[str, np.ndarray]], dict[str, dict[str, torch.Tensor]]]:
    """The arrays of ``parts`` that came, by part, and the live tensors they go into."""
    wanted = set(parts)
    received: dict[str, dict[str, np.ndarray]] = {}
    for key, value in tensors.items():
        part, _, name = key.partition(".")
        if part not in PARTS or not name:
            raise KeyError(f"unexpected weights tensor {key!r}")
        if part in wanted:
            received.setdefault(part, {})[name] = value
    if not received:
        raise KeyError(f"a weights message with no tensors of {', '.join(sorted(wanted))}")
    # The live tensors themselves (keep_vars), copied into in place: an actor loads
    # weights after every update, and load_state_dict's per-module walk cost more
    # than the copies.
    modules = dict(zip(PARTS, (actor, critic), strict=True))
    live = {part: modules[part].state_dict(keep_vars=True) for part in received}
    for part, arrays in received.items():
        # strict: a missing or extra tensor is an error, not a half-loaded network
        expected = {k: tuple(v.shape) for k, v in live[part].items()}
        got = {k: v.shape for k, v in arrays.items()}
        if expected != got:
            raise RuntimeError(f"{part} weights do not fit: expected {expected}, got {got}")
    return received, live


def _writable(array: np.ndarray) -> np.ndarray:
    """``array`` as float32 torch may wrap: a decoded message's arrays are already."""
    array = np.asarray(array, dtype=np.float32)
    return array if array.flags.writeable else array.copy()


class WeightsWire:
    """``encode(Weights(...))`` of some parts of one SAC, written into a buffer kept between calls.

    ``encode`` builds every tensor's entry in Python and copies its data three times
    (out of torch, into bytes, into the msgpack buffer) before zenoh copies it once
    more: 0.15 ms warm for the policy, and more between updates, after every update.
    The message's layout only changes with the networks' shapes and the width of the
    version number, so this lays it out once per width and then copies each tensor
    from the live network straight into its place::

        wire = WeightsWire(learner.sac, ("actor",))
        publisher.put(wire.payload(policy_version=7))  # the bytes encode(Weights(...)) gives

    Like ``encode``, it refuses (``BadMessage``) weights with a NaN or an infinity,
    and it only carries float32 tensors, as ``sac_tensors`` gives them.
    """

    def __init__(self, sac: SAC, parts: Iterable[str] = PARTS):
        self.sac = sac
        self.parts = tuple(parts)
        self._width = -1  # bytes of the packed version the layout was made for
        self._buffer = bytearray()
        self._version_at = self._sent_at_at = 0
        self._slots: list[tuple[str, torch.Tensor]] = []  # (name, view into the buffer)

    def payload(self, policy_version: int, sent_at: float | None = None) -> bytearray:
        """The message's bytes, valid until the next call (zenoh's ``put`` copies them)."""
        version = msgpack.packb(policy_version)
        if len(version) != self._width:
            self._lay_out(len(version))
        live = live_tensors(self.sac, self.parts)
        if [(n, v.numel()) for n, v in self._slots] != [(n, t.numel()) for n, t in live.items()]:
            raise ValueError("the networks' tensors changed since the layout was made")
        buffer = self._buffer
        buffer[self._version_at : self._version_at + len(version)] = version
        when = time.time() if sent_at is None else sent_at
        struct.pack_into(">d", buffer, self._sent_at_at, when)
        views = [view for _, view in self._slots]
        with torch.no_grad():
            torch._foreach_copy_(views, [t.detach().reshape(-1) for t in live.values()])
        # A NaN or an infinity makes its tensor's norm NaN or infinite: one sum of norms
        # clears them all at once; only if it is not finite is each tensor looked at.
        if not math.isfinite(float(torch.stack(torch._foreach_norm(views)).sum())):
            for name, view in self._slots:
                if not bool(view.isfinite().all()):
                    raise BadMessage("not_finite", f"tensors[{name}] has NaN or inf")
        return buffer

    def _lay_out(self, width: int) -> None:
        """The message's bytes with placeholder data, and where each value goes in them."""
        live = live_tensors(self.sac, self.parts)
        for name, value in live.items():
            if value.dtype != torch.float32:
                raise TypeError(f"{name} is {value.dtype}; weights on the wire are float32")
        placeholder = {
            name: np.zeros(tuple(value.shape), dtype=np.float32) for name, value in live.items()
        }
        # A version of the same packed width, and a sent_at that packs as 8 bytes.
        version = {1: 0, 2: 0xFF, 3: 0xFFFF, 5: 0xFFFF_FFFF, 9: 1 << 40}[width]
        image = bytearray(encode(Weights(policy_version=version, tensors=placeholder, sent_at=0.5)))
        packer = msgpack.Packer(use_bin_type=True)
        at = 0

        def find(fragment: bytes) -> int:
            nonlocal at
            at = image.index(fragment, at) + len(fragment)
            return at

        find(packer.pack("policy_version"))
        self._version_at = at
        slots = []
        for name, value in placeholder.items():
            find(packer.pack(name))
            key = find(packer.pack("data"))
            data = key + BIN_HEADER_BYTES[image[key]]  # bin 8, 16 or 32, by the size
            view = torch.frombuffer(image, dtype=torch.float32, count=value.size, offset=data)
            slots.append((name, view))
            at = data + value.nbytes
        self._sent_at_at = find(packer.pack("sent_at") + b"\xcb")
        if image[at + 8 :] != packer.pack("version") + packer.pack(SCHEMA_VERSION):
            raise AssertionError("a Weights message no longer ends as this layout expects")
        self._buffer, self._slots, self._width = image, slots, width
