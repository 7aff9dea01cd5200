"""EARLY: episodic active reinforcement learning from demonstrations.

The algorithm library: tasks and environments, the RRT* demonstrator, SAC, the
replay buffers, the trajectory uncertainty, the query rule and the trainer. It
never opens a socket or starts a process; ``services`` wires it to the bus.
"""

import os

# OpenMP threads that wait for work spin for about a millisecond, then sleep.
# Spinning for good takes cores from every other busy process (beside one, 2-thread SAC
# updates ran 10-20x slower), and sleeping at once makes every op of an update wake a
# thread, which made 2 threads slower than 1 on a machine of their own; a short spin
# keeps a thread awake through one update (docs/performance.md). OpenMP reads these
# once, when torch loads it, so they are set before anything imports torch, and only
# when the user set neither.
if "OMP_WAIT_POLICY" not in os.environ and "GOMP_SPINCOUNT" not in os.environ:
    os.environ["OMP_WAIT_POLICY"] = "PASSIVE"
    os.environ["GOMP_SPINCOUNT"] = "100000"

import early.envs  # noqa: F401  (registers the gymnasium environments)

__version__ = "0.1.0"
