"""Torch threading for a small CPU machine, set once per process."""

from __future__ import annotations

import contextlib
import os

import torch

_configured = False


def configure_torch(threads: int | None = None) -> int:
    """Use every core (or ``threads``, or ``$EARLY_TORCH_THREADS``) for torch's intra-op pool.

    Returns the thread count in use. Inter-op threads are kept at one: SAC's ops
    are a serial chain, so a second pool only competes for the same two cores.
    """
    global _configured
    wanted = threads or int(os.environ.get("EARLY_TORCH_THREADS", "0")) or os.cpu_count() or 1
    torch.set_num_threads(wanted)
    if not _configured:
        # Raises if already set, or once work has run in this process: keep what is there.
        with contextlib.suppress(RuntimeError):
            torch.set_num_interop_threads(1)
        _configured = True
    return torch.get_num_threads()
