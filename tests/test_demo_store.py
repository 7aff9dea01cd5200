"""The SQLite demo store: durable, ordered, idempotent by query id."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from early.demo_store import DemoStore
from early.trajectory import Trajectory


def demo(x: float) -> Trajectory:
    obs = np.array([[x, 4, 10, 16], [x, 5, 10, 16]], dtype=np.float32)
    return Trajectory(obs, np.array([[0, 1]], np.float32), np.array([-1], np.float32), False, True)


def test_add_is_idempotent_and_reload_keeps_order(tmp_path: Path):
    store = DemoStore(tmp_path / "demos.sqlite")
    assert store.add("q1", demo(1), env_step=10, source="rrt", meta={"human_seconds": 3.5})
    assert store.add("q2", demo(2), env_step=20, source="rrt")
    assert not store.add("q1", demo(9), env_step=30, source="rrt")
    store.close()
    again = DemoStore(tmp_path / "demos.sqlite")
    demos = again.load()
    assert [d.query_id for d in demos] == ["q1", "q2"] and len(again) == 2
    np.testing.assert_array_equal(demos[0].trajectory.observations, demo(1).observations)
    assert demos[0].meta == {"human_seconds": 3.5} and demos[0].trajectory.truncated
    assert "q2" in again and "q3" not in again
