"""EARLY: episodic active reinforcement learning from demonstrations.

The algorithm library: tasks and environments, the RRT* demonstrator, SAC, the
replay buffers, the trajectory uncertainty, the query rule and the trainer. It
never opens a socket or starts a process; ``services`` wires it to the bus.
"""

import early.envs  # noqa: F401  (registers the gymnasium environments)

__version__ = "0.1.0"
