"""EARLY: episodic active reinforcement learning from demonstrations.

The algorithm library: tasks and environments, the RRT* demonstrator, SAC, the
replay buffers, the trajectory uncertainty, the query rule and the trainer. It
never opens a socket or starts a process; ``services`` wires it to the bus.
"""

import os

# OpenMP threads that wait for work spin for some milliseconds, then sleep.
# Spinning for good takes cores from every other busy process (beside one, 2-thread SAC
# updates ran 10-20x slower), and sleeping soon makes the ops of an update wake threads
# again and again, which made 2 threads slower than 1 on a machine of their own. A
# million spins keeps a thread awake from one update to the next, and beside busy work
# the learner's thread tuner keeps one thread, so nothing is left waiting
# (docs/performance.md). OpenMP reads these once, when torch loads it, so they are set
# before anything imports torch, and only when the user set neither.
if "OMP_WAIT_POLICY" not in os.environ and "GOMP_SPINCOUNT" not in os.environ:
    os.environ["OMP_WAIT_POLICY"] = "PASSIVE"
    os.environ["GOMP_SPINCOUNT"] = "1000000"

import early.envs  # noqa: F401  (registers the gymnasium environments)

__version__ = "0.1.0"
