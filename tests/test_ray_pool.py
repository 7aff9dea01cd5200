"""The Ray pool on a real local Ray: a hosted service whose thread raises is started again."""

from __future__ import annotations

import time

from early.config import TrainConfig
from services.bus import free_port
from services.ray_pool import RayPool
from services.service import ServiceOptions


def test_a_hosted_service_whose_thread_raised_is_killed_and_ray_starts_it_again():
    # Nobody listens on this hub: the actor's session cannot open and its thread raises,
    # while the Ray actor around it lives on, as after a failed hub connection.
    nowhere = f"tcp/127.0.0.1:{free_port('127.0.0.1')}"
    options = ServiceOptions(run="dead-hub", connect=[nowhere], connect_timeout=1.0)
    pool = RayPool()
    try:
        pool.start("actor", "a0", options, TrainConfig(task="nav-1", steps=1000), seed=1)
        first = pool.describe()[0]["pid"]
        deadline = time.monotonic() + 240
        while pool.restarts["a0"] == 0:
            assert time.monotonic() < deadline, "the raised service was never started again"
            pool.check()
            time.sleep(1.0)
        assert pool.described()[0]["pid"] != first  # a new process: Ray restarted it
    finally:
        pool.shutdown()
