"""Suite-wide setup.

Several tests press Ctrl-C on a real ``early`` process (SIGINT) and check that it
stops cleanly. A shell starts background jobs with SIGINT ignored, and ignored
signals pass on to children, so a suite launched with ``&`` or ``nohup`` would
start every CLI deaf to Ctrl-C. Give this process Python's own handler back:
children then start with the default disposition, as from a terminal.

Test modules import torch before ``early``, so the suite sets OpenMP's wait policy
itself, as ``early`` does for its own processes.
"""

import os
import signal

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)
