"""EARLY: episodic active reinforcement learning from demonstrations.

The algorithm library: tasks and environments, the RRT* demonstrator, SAC, the
replay buffers, the trajectory uncertainty, the query rule and the trainer. It
never opens a socket or starts a process; ``services`` wires it to the bus.
"""

import os

# OpenMP threads that wait for work sleep instead of spinning. Spinning threads take
# cores from every other busy process on the machine, and beside one 2-thread SAC
# updates ran 10-20x slower than beside sleeping ones (docs/performance.md). OpenMP
# reads this once, when torch loads it, so it is set before anything imports torch.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import early.envs  # noqa: F401  (registers the gymnasium environments)

__version__ = "0.1.0"
