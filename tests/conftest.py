"""Suite-wide setup.

Several tests press Ctrl-C on a real ``early`` process (SIGINT) and check that it
stops cleanly. A shell starts background jobs with SIGINT ignored, and ignored
signals pass on to children, so a suite launched with ``&`` or ``nohup`` would
start every CLI deaf to Ctrl-C. Give this process Python's own handler back:
children then start with the default disposition, as from a terminal.

Test modules import torch before ``early``, so ``early`` is imported here first: it
sets OpenMP's wait policy, which torch reads once, as it loads.
"""

import signal

import early  # noqa: F401

if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)
