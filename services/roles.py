"""Who is who on the bus: the liveliness roles several services rely on, and the demonstrator kinds.

Every demonstrator (an RRT* worker or a teaching station) holds a ``DEMONSTRATOR`` token
while it takes requests, and the token names its kind, so the broker tells a person from
a planner by what the demonstrator says it is, never by its id::

    declare_demonstrator(session, keys, PERSON, "alice")  # alive/demonstrator/person/alice
    watch_demonstrators(session, keys, lambda kind, ident, alive: ...)  # ("person", "alice", True)

(both in :mod:`services.bus`). An open teaching session also holds a ``TEACHER``
token, which a finished learner waits for before it stops taking NASA-TLX forms.
"""

from __future__ import annotations

from typing import Literal

DEMONSTRATOR = "demonstrator"
TEACHER = "teacher"

DemonstratorKind = Literal["planner", "person"]
PLANNER: DemonstratorKind = "planner"  # answers in seconds: an RRT* worker
PERSON: DemonstratorKind = "person"  # answers in minutes, and comes first in mixed runs
DEMONSTRATOR_KINDS: tuple[DemonstratorKind, ...] = (PLANNER, PERSON)
