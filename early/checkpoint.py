"""Resumable checkpoints: everything a learner needs to go on after a kill, written atomically.

``checkpoint.pt`` in the run directory holds the learner's whole state (networks,
optimisers, temperature, the agent replay buffer, env step, update count, random
states, evaluation history) and whatever its driver adds (the inline trainer: its
environment, episode so far and query rule). It is written to a temporary file,
fsynced and renamed over the last one, so a kill at any moment leaves either the
old checkpoint or the new one, never half of one::

    schedule = CheckpointSchedule(every=5000, start=learner.env_steps)
    if schedule.due(learner.env_steps):
        save_atomically(learner.state(), run.path / CHECKPOINT_FILE)
        schedule.taken(learner.env_steps)
    state = load_checkpoint(run.path / CHECKPOINT_FILE)

``policy.pt`` (the final policy, what ``early eval`` reads) stays as it was.
"""

from __future__ import annotations

import csv
import os
import random
from pathlib import Path
from typing import Any

import numpy as np
import torch

CHECKPOINT_FILE = "checkpoint.pt"
FORMAT = 1  # bumped when the checkpoint's layout changes


class CheckpointError(RuntimeError):
    """A checkpoint is missing, unreadable or of another run."""


def save_atomically(state: dict[str, Any], path: Path) -> None:
    """``torch.save`` to ``path`` through a fsynced temporary file and a rename."""
    tmp = path.with_name(path.name + ".tmp")
    with tmp.open("wb") as file:
        torch.save({"format": FORMAT, **state}, file)
        file.flush()
        os.fsync(file.fileno())
    os.replace(tmp, path)
    # The rename itself is durable only once the directory is.
    directory = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(directory)
    finally:
        os.close(directory)


def load_checkpoint(path: Path) -> dict[str, Any]:
    """A checkpoint written by :func:`save_atomically`; :class:`CheckpointError` if unusable."""
    if not path.is_file():
        raise CheckpointError(f"{path} does not exist")
    try:
        state = torch.load(path, weights_only=False)
    except Exception as error:  # a truncated or foreign file: whatever torch raises
        raise CheckpointError(f"{path} is not a checkpoint: {error}") from error
    if not isinstance(state, dict) or state.get("format") != FORMAT:
        raise CheckpointError(f"{path} is not a checkpoint of format {FORMAT}")
    return state


class CheckpointSchedule:
    """When to checkpoint: at the first env step at or past each multiple of ``every``.

    ``every=0`` never is due (the run still checkpoints at its end)::

        schedule = CheckpointSchedule(every=5000, start=0)
        schedule.due(4999), schedule.due(5003)   # False, True
        schedule.taken(5003); schedule.due(9999)  # ... False until 10 000
    """

    def __init__(self, every: int, start: int = 0):
        if every < 0:
            raise ValueError(f"every must not be negative, got {every}")
        self.every = every
        self.next = 0
        self.taken(start)

    def due(self, env_step: int) -> bool:
        return self.every > 0 and env_step >= self.next

    def taken(self, env_step: int) -> None:
        """A checkpoint at ``env_step`` was written: the next is due at the next multiple."""
        if self.every > 0:
            self.next = (env_step // self.every + 1) * self.every


def random_states() -> dict[str, Any]:
    """The process-wide generators' states (torch, numpy, Python)."""
    return {
        "torch": torch.get_rng_state(),
        "numpy": np.random.get_state(),
        "python": random.getstate(),
    }


def restore_random_states(states: dict[str, Any]) -> None:
    torch.set_rng_state(states["torch"])
    np.random.set_state(states["numpy"])
    random.setstate(states["python"])


def truncate_csv(path: Path, env_step: int) -> int:
    """Drop the rows of ``path`` past ``env_step`` (rewritten atomically); rows dropped.

    A resumed run writes those rows again, so its CSVs stay in env-step order
    without duplicates.
    """
    if not path.is_file():
        return 0
    with path.open(newline="") as file:
        reader = csv.DictReader(file)
        fields = reader.fieldnames or []
        rows = list(reader)
    kept = [row for row in rows if int(float(row["env_step"] or 0)) <= env_step]
    if len(kept) == len(rows):
        return 0
    tmp = path.with_name(path.name + ".tmp")
    with tmp.open("w", newline="") as file:
        writer = csv.DictWriter(file, fieldnames=fields)
        writer.writeheader()
        writer.writerows(kept)
        file.flush()
        os.fsync(file.fileno())
    os.replace(tmp, path)
    return len(rows) - len(kept)
