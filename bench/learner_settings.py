"""The learner settings a distributed benchmark crosses, from comma lists on its command line.

    for tags, args in learner_settings("1,2", "0,1"):
        ...  # (["w1", "a0"], ["--window", "1", "--train-ahead", "0"]), ...

An empty list leaves that option at the learner's default (no tag, no argument).
"""

from __future__ import annotations


def learner_settings(windows: str, train_ahead: str) -> list[tuple[list[str], list[str]]]:
    """Every (window, train-ahead) pair: its name tags and its ``early train`` arguments."""
    settings: list[tuple[list[str], list[str]]] = []
    for window in _values(windows):
        for ahead in _values(train_ahead):
            tags: list[str] = []
            args: list[str] = []
            if window is not None:
                tags, args = [*tags, f"w{window}"], [*args, "--window", window]
            if ahead is not None:
                tags, args = [*tags, f"a{ahead}"], [*args, "--train-ahead", ahead]
            settings.append((tags, args))
    return settings


def _values(values: str) -> list[str | None]:
    return [v.strip() for v in values.split(",") if v.strip()] or [None]
