"""Where a run came from: the command, the code's version and commit, the machine.

``config.json`` records it beside the configuration, so a run directory found
months later still says how to rerun it and on what::

    record = provenance()
    record["command"], record["git_commit"], record["torch"], record["cores"]
"""

from __future__ import annotations

import datetime
import os
import platform
import shlex
import subprocess
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from importlib import metadata
from pathlib import Path
from typing import Any

# The command a person typed, set by `early train` for the services it starts, whose
# own command lines are the launcher's, not the person's.
COMMAND_ENV = "EARLY_COMMAND"


def command_line(argv: list[str] | None = None) -> str:
    """This process's command as a person would type it (``early train ...``)."""
    argv = sys.argv if argv is None else argv
    program = Path(argv[0]).name if argv else ""
    if program in ("early", "__main__.py"):  # the console script, or python -m early
        return shlex.join(["early", *argv[1:]])
    return shlex.join([sys.executable, *argv])


@contextmanager
def command_for_children(command: str | None = None) -> Iterator[None]:
    """While inside, processes started from here record ``command`` (this one's) as theirs."""
    previous = os.environ.get(COMMAND_ENV)
    os.environ[COMMAND_ENV] = command or command_line()
    try:
        yield
    finally:
        if previous is None:
            os.environ.pop(COMMAND_ENV, None)
        else:
            os.environ[COMMAND_ENV] = previous


def _version(distribution: str) -> str | None:
    try:
        return metadata.version(distribution)
    except metadata.PackageNotFoundError:
        return None


def _git(*args: str) -> str | None:
    """``git args`` in the package's source tree, or ``None`` outside one (a wheel)."""
    source = Path(__file__).resolve().parent.parent
    try:
        done = subprocess.run(
            ["git", "-C", str(source), *args], capture_output=True, text=True, timeout=10
        )
    except (OSError, subprocess.TimeoutExpired):
        return None
    return done.stdout.strip() if done.returncode == 0 else None


def provenance() -> dict[str, Any]:
    """The command, versions, git commit (when there is one) and machine of this run."""
    import torch

    import early

    commit = _git("rev-parse", "HEAD")
    status = _git("status", "--porcelain", "--untracked-files=no") if commit else None
    try:
        usable = len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        usable = os.cpu_count()
    return {
        "command": os.environ.get(COMMAND_ENV) or command_line(),
        "early": _version("early") or early.__version__,
        "git_commit": commit,
        "git_dirty": None if status is None else bool(status),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "zenoh": _version("eclipse-zenoh"),
        "numpy": _version("numpy"),
        "cores": os.cpu_count(),
        "usable_cores": usable,
        "torch_threads": torch.get_num_threads(),
        "platform": platform.platform(),
        "host": platform.node(),
        "started": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
    }
