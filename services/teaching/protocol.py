"""What a station's page may send over its websocket, checked before anything acts on it.

Every client message is one small JSON object with a ``type``; anything else is refused
with a :class:`BadClientMessage` whose ``reason`` labels the rejected-messages counter,
and the station answers ``{"type": "error", ...}`` and carries on::

    parse_client_message('{"type": "input", "x": 0.5, "y": -1}')   # {"type": "input", ...}
    parse_client_message('{"type": "input", "x": "fast"}')          # BadClientMessage
"""

from __future__ import annotations

import json
import math
from typing import Any

from services.messages import TLX_SCALES

MAX_CLIENT_BYTES = 2048  # the largest message a page sends is the form, about 150 bytes

# type -> its fields and their kinds; "number" is a finite float, "scale" an int in 0-20.
CLIENT_MESSAGES: dict[str, dict[str, str]] = {
    "input": {"x": "number", "y": "number"},  # the person's action now, each axis in [-1, 1]
    "retry": {},  # back to the start after a collision or a timeout
    "start": {"x": "number", "y": "number"},  # unguided mode: the clicked start
    "tlx": {scale: "scale" for scale in TLX_SCALES},  # the NASA-TLX form: ends the session
    "new_session": {},  # another person takes the station after a form was sent
    "ping": {},
}


class BadClientMessage(ValueError):
    """A page message that is refused; ``reason`` is a short label for metrics."""

    def __init__(self, reason: str, detail: str = ""):
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason
        self.detail = detail


def parse_client_message(text: str | bytes) -> dict[str, Any]:
    """The checked message in ``text``, or :class:`BadClientMessage`."""
    if len(text) > MAX_CLIENT_BYTES:
        raise BadClientMessage("too_large", f"{len(text)} bytes > {MAX_CLIENT_BYTES}")
    try:
        data = json.loads(text)
    except (ValueError, UnicodeDecodeError):
        raise BadClientMessage("not_json") from None
    if not isinstance(data, dict):
        raise BadClientMessage("bad_type", "a message is a JSON object")
    kind = data.get("type")
    if not isinstance(kind, str) or kind not in CLIENT_MESSAGES:
        raise BadClientMessage("unknown_type", str(kind)[:40])
    fields = CLIENT_MESSAGES[kind]
    unknown = set(data) - set(fields) - {"type"}
    if unknown:
        raise BadClientMessage("unknown_field", ", ".join(sorted(str(k)[:20] for k in unknown)))
    for name, field_kind in fields.items():
        if name not in data:
            raise BadClientMessage("missing_field", name)
        value = data[name]
        if field_kind == "number":
            if type(value) not in (int, float) or not math.isfinite(value):
                raise BadClientMessage("bad_value", f"{name} must be a finite number")
            data[name] = float(value)
        elif field_kind == "scale" and (type(value) is not int or not 0 <= value <= 20):
            raise BadClientMessage("bad_value", f"{name} must be a whole number in 0-20")
    if kind == "input" and (abs(data["x"]) > 1.0 or abs(data["y"]) > 1.0):
        raise BadClientMessage("bad_value", "an input axis lies in [-1, 1]")
    return data
