"""Demos on disk: an SQLite file in the run directory, written before a demo is used.

Demos are the scarce resource of a run, so each is committed durably under its
query id, a second write of the same id is a no-op (idempotent on retries), and
a restarted process gets them all back::

    store = DemoStore(run_dir / "demos.sqlite")
    store.add("q0007", trajectory, env_step=4200, source="rrt")
    for demo in store.load():
        replay.add_demo(demo.trajectory)
"""

from __future__ import annotations

import json
import sqlite3
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from early.trajectory import Trajectory

_SCHEMA = """
CREATE TABLE IF NOT EXISTS demos (
    query_id TEXT PRIMARY KEY,
    seq INTEGER NOT NULL,
    env_step INTEGER NOT NULL,
    source TEXT NOT NULL,
    length INTEGER NOT NULL,
    observations BLOB NOT NULL,
    actions BLOB NOT NULL,
    rewards BLOB NOT NULL,
    terminated INTEGER NOT NULL,
    truncated INTEGER NOT NULL,
    created REAL NOT NULL,
    meta TEXT NOT NULL
)
"""


@dataclass
class StoredDemo:
    query_id: str
    env_step: int
    source: str
    trajectory: Trajectory
    created: float
    meta: dict[str, Any] = field(default_factory=dict)


class DemoStore:
    """An append-only table of demos keyed by query id."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._db = sqlite3.connect(self.path, isolation_level=None, check_same_thread=False)
        self._db.execute("PRAGMA journal_mode=WAL")
        self._db.execute("PRAGMA synchronous=FULL")  # a committed demo survives a power cut
        self._db.execute(_SCHEMA)

    def add(
        self,
        query_id: str,
        trajectory: Trajectory,
        env_step: int,
        source: str,
        meta: dict[str, Any] | None = None,
    ) -> bool:
        """Store a demo durably; ``False`` if this query id was stored already."""
        cursor = self._db.execute(
            "INSERT OR IGNORE INTO demos VALUES (?, (SELECT COUNT(*) FROM demos), ?, ?, ?, ?, ?, ?,"
            " ?, ?, ?, ?)",
            (
                query_id,
                int(env_step),
                source,
                trajectory.length,
                np.ascontiguousarray(trajectory.observations, dtype=np.float32).tobytes(),
                np.ascontiguousarray(trajectory.actions, dtype=np.float32).tobytes(),
                np.ascontiguousarray(trajectory.rewards, dtype=np.float32).tobytes(),
                int(trajectory.terminated),
                int(trajectory.truncated),
                time.time(),
                json.dumps(meta or {}),
            ),
        )
        return cursor.rowcount == 1

    def __contains__(self, query_id: str) -> bool:
        row = self._db.execute("SELECT 1 FROM demos WHERE query_id = ?", (query_id,)).fetchone()
        return row is not None

    def __len__(self) -> int:
        return int(self._db.execute("SELECT COUNT(*) FROM demos").fetchone()[0])

    def load(self) -> list[StoredDemo]:
        """Every demo, in the order they were stored."""
        rows = self._db.execute(
            "SELECT query_id, env_step, source, length, observations, actions, rewards,"
            " terminated, truncated, created, meta FROM demos ORDER BY seq"
        ).fetchall()
        demos = []
        for (
            qid,
            env_step,
            source,
            length,
            obs,
            actions,
            rewards,
            term,
            trunc,
            created,
            meta,
        ) in rows:
            trajectory = Trajectory(
                observations=np.frombuffer(obs, dtype=np.float32).reshape(length + 1, 4).copy(),
                actions=np.frombuffer(actions, dtype=np.float32).reshape(length, 2).copy(),
                rewards=np.frombuffer(rewards, dtype=np.float32).copy(),
                terminated=bool(term),
                truncated=bool(trunc),
            )
            demos.append(StoredDemo(qid, env_step, source, trajectory, created, json.loads(meta)))
        return demos

    def close(self) -> None:
        self._db.close()
