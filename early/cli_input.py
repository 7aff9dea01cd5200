"""What the ``early`` command accepts, checked before anything runs or is written.

Option parsers that name their flag when they refuse a value (``--steps 1e5``
reads as 100 000), the command group that prints every usage error on one line
with exit code 2, ``early train --config FILE`` (a TOML file of train options
and the nested settings that have no flag), and the check that the
demonstrator can solve a task at all::

    steps: Annotated[int, typer.Option(parser=step_count(least=1))] = 100_000
    values = read_train_file(Path("run.toml"), flags={"steps", "seed", ...})
    problem = unsolvable_task_problem(load_task("maps/walled.toml"))
"""

from __future__ import annotations

import dataclasses
import math
import re
import sys
import tomllib
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

# typer vendors its own click, whose exceptions are not the click package's.
from typer._click import exceptions as click_errors
from typer.core import TyperGroup
from typer.exceptions import Abort

from early.envs import Task


class UsageErrorsOnOneLine(TyperGroup):
    """The ``early`` group: a usage error is one line on stderr naming the flag, exit 2.

    typer's default draws a boxed panel after the usage line; one line reads
    better in a log and greps, and matches the checks the commands make themselves.
    """

    def main(
        self,
        args: Sequence[str] | None = None,
        prog_name: str | None = None,
        complete_var: str | None = None,
        standalone_mode: bool = True,
        **extra: Any,
    ) -> Any:
        if not standalone_mode:
            return super().main(args, prog_name, complete_var, standalone_mode=False, **extra)
        try:
            result = super().main(args, prog_name, complete_var, standalone_mode=False, **extra)
        except click_errors.NoArgsIsHelpError as error:
            print(error.ctx.get_help(), file=sys.stderr)
            sys.exit(error.exit_code)
        except click_errors.ClickException as error:
            ctx = getattr(error, "ctx", None)
            hint = f" (see '{ctx.command_path} -h')" if ctx is not None else ""
            # pydantic, which checks typer's values, opens a parser's refusal with this.
            message = error.format_message().replace("Value error, ", "")
            print(f"error: {message}{hint}", file=sys.stderr)
            sys.exit(error.exit_code)
        except Abort:
            print("aborted", file=sys.stderr)
            sys.exit(1)
        # Not standalone, typer hands back the code of a typer.Exit instead of exiting.
        sys.exit(result if isinstance(result, int) else 0)


# --- option parsers ----------------------------------------------------------------------


def parse_count(text: str | int, what: str = "number") -> int:
    """A whole number written as ``100000``, ``100_000``, ``1e5`` or ``2.5e4``."""
    if isinstance(text, bool):
        raise ValueError(f"expected a whole {what}, got {text!r}")
    if isinstance(text, int):
        return text
    if isinstance(text, float):
        value = text
    else:
        cleaned = str(text).strip().replace("_", "")
        try:
            return int(cleaned)
        except ValueError:
            pass
        try:
            value = float(cleaned)
        except ValueError:
            raise ValueError(f"expected a whole {what}, got {text!r}") from None
    if not math.isfinite(value) or value != int(value):
        raise ValueError(f"expected a whole {what}, got {text!r}")
    return int(value)


def step_count(least: int = 1) -> Callable[[str], int]:
    """A parser of step counts (``1e5`` included) of at least ``least``."""

    def parse(text: str) -> int:
        value = parse_count(text, "number of steps")
        if value < least:
            raise ValueError(f"must be at least {least}, got {value}")
        return value

    return parse


def whole(least: int) -> Callable[[str], int]:
    """A parser of integers of at least ``least`` (seeds, counts, ports)."""

    def parse(text: str) -> int:
        value = parse_count(text)
        if value < least:
            raise ValueError(f"must be at least {least}, got {value}")
        return value

    return parse


def real(least: float | None = None, positive: bool = False) -> Callable[[str], float]:
    """A parser of finite floats, ``positive`` (> 0) or at least ``least``."""

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise ValueError(f"expected a number, got {text!r}") from None
        if not math.isfinite(value):
            raise ValueError(f"expected a finite number, got {text!r}")
        if positive and value <= 0:
            raise ValueError(f"must be positive, got {value:g}")
        if least is not None and value < least:
            raise ValueError(f"must be at least {least:g}, got {value:g}")
        return value

    return parse


def choice(options: Iterable[str]) -> Callable[[str], str]:
    """A parser of one of ``options``, naming them when it refuses a value."""
    allowed = tuple(options)

    def parse(text: str) -> str:
        if text not in allowed:
            raise ValueError(f"{text!r} is not one of {', '.join(allowed)}")
        return text

    return parse


# zenoh's endpoints: PROTOCOL/HOST:PORT (IPv6 hosts in brackets), a Unix socket by path.
ENDPOINT = re.compile(
    r"^(?:(?:tcp|udp|tls|quic|ws|wss)/(?:\[[0-9A-Fa-f:.%\w]+\]|[\w.-]+):(\d{1,5})"
    r"|unixsock-stream/.+)(?:[?#].*)?$"
)


def zenoh_endpoint(text: str) -> str:
    """A parser of one zenoh endpoint, ``tcp/10.0.0.1:7447``."""
    match = ENDPOINT.match(text)
    port = match.group(1) if match else None
    if match is None or (port is not None and not 0 < int(port) < 65536):
        raise ValueError(
            f"{text!r} is not an endpoint; write PROTOCOL/HOST:PORT, e.g. tcp/127.0.0.1:7447"
        )
    return text


# --- flags for the config's field names ----------------------------------------------------

# TrainConfig's (and SACConfig's) names for settings whose flag reads differently; the
# rest are the field's name with dashes.
FIELD_FLAGS = {"compile": "--compile", "sac_value": "--learner sac-value"}


def flag_of(name: str) -> str:
    """The ``early train`` flag of a TrainConfig or SACConfig field name."""
    return FIELD_FLAGS.get(name, "--" + name.replace("_", "-"))


def name_flags(message: str, fields: Iterable[str]) -> str:
    """``message`` with the config field names in ``fields`` written as their flags.

    TrainConfig's checks speak of fields (``n_step must be at least 1``); the
    command line's user typed flags. Names with an underscore are replaced
    wherever they stand, plain words (``learner``) only where they open the message.
    """
    names = set(fields)
    first = message.split(" ", 1)[0]
    if first in names:
        message = flag_of(first) + message[len(first) :]
    joined = sorted((n for n in names if "_" in n), key=len, reverse=True)
    if not joined:
        return message
    pattern = re.compile(r"(?<![\w-])(" + "|".join(map(re.escape, joined)) + r")(?![\w-])")
    return pattern.sub(lambda m: flag_of(m.group(1)), message)


# --- early train --config FILE ---------------------------------------------------------------


class ConfigFileError(ValueError):
    """A train config file that cannot be used; the message names the file and the key."""


def _check_section_value(where: str, default: Any, value: Any) -> Any:
    """``value`` for a setting whose default is ``default``, of the same kind."""
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise ConfigFileError(f"{where} must be true or false, got {value!r}")
        return value
    if isinstance(default, int) and default is not None:
        try:
            return parse_count(value)
        except ValueError as err:
            raise ConfigFileError(f"{where}: {err}") from None
    if isinstance(default, float):
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigFileError(f"{where} must be a number, got {value!r}")
        return float(value)
    if isinstance(default, tuple):
        if not isinstance(value, list):
            raise ConfigFileError(f"{where} must be a list, got {value!r}")
        return tuple(value)
    if isinstance(default, str) and not isinstance(value, str):
        raise ConfigFileError(f"{where} must be a string, got {value!r}")
    return value


def read_train_file(
    path: Path, flags: Iterable[str], sections: dict[str, type]
) -> tuple[dict[str, Any], dict[str, dict[str, Any]]]:
    """The options and nested settings in a train config file.

    ``flags`` are the names of ``early train``'s options (``eval_every``; the file
    may write ``eval-every`` too) and ``sections`` the nested settings' dataclasses
    (``[sac]``, ``[gail]``, ...). A setting that has a flag is written under its
    flag's name only, so each setting has one name; anything else is refused.

    Returns the options as written (each is parsed by its flag's own parser) and
    each section's settings, checked against its dataclass's defaults.
    """
    try:
        data = tomllib.loads(path.read_text())
    except OSError as err:
        raise ConfigFileError(f"{path}: {err.strerror or err}") from None
    except tomllib.TOMLDecodeError as err:
        raise ConfigFileError(f"{path}: not valid TOML: {err}") from None
    known = set(flags)
    options: dict[str, Any] = {}
    nested: dict[str, dict[str, Any]] = {}
    for key, value in data.items():
        name = key.replace("-", "_")
        if name in sections and isinstance(value, dict):
            nested[name] = _read_section(path, name, value, sections[name], known)
        elif name in sections:
            raise ConfigFileError(f"{path}: [{name}] must be a table of settings")
        elif name in known:
            options[name] = value
        else:
            raise ConfigFileError(
                f"{path}: unknown key '{key}' (keys are early train's options, such as "
                f"eval_every, and the tables {', '.join(f'[{s}]' for s in sections)})"
            )
    return options, nested


def _read_section(
    path: Path, name: str, table: dict[str, Any], cls: type, flags: set[str]
) -> dict[str, Any]:
    defaults = {f.name: f for f in dataclasses.fields(cls)}
    settings = {}
    for key, value in table.items():
        field = key.replace("-", "_")
        where = f"{path}: [{name}] {key}"
        if field not in defaults:
            raise ConfigFileError(
                f"{where}: unknown key (the settings of [{name}] are {', '.join(defaults)})"
            )
        if name == "sac" and field in flags:
            raise ConfigFileError(
                f"{where}: this setting is the option {flag_of(field)}; "
                f"write {field} = ... at the top of the file"
            )
        if field == "seed" and name == "oracle":
            raise ConfigFileError(f"{where}: the oracle's seed is the run's (--seed)")
        spec = defaults[field]
        default = (
            spec.default if spec.default is not dataclasses.MISSING else spec.default_factory()  # type: ignore[misc]
        )
        settings[field] = _check_section_value(where, default, value)
    return settings


# --- can the demonstrator solve the task? ---------------------------------------------------

SOLVABILITY_SAMPLES = 5  # starts planned before a run; an unsolvable one fails each in ~1 s


def unsolvable_task_problem(task: Task, samples: int = SOLVABILITY_SAMPLES) -> str | None:
    """Why the RRT* demonstrator cannot serve ``task``, or ``None`` if it solved a start.

    Plans from a few of the task's starts, stopping at the first success: a
    solvable task costs one plan (tens of milliseconds), while a map whose goal
    no start can reach is found out in seconds instead of after the expert
    level's thousand plans.
    """
    from early.oracle import OracleError, RRTStarOracle

    oracle = RRTStarOracle(task)
    starts = task.sample_initial_states(np.random.default_rng(0), samples)
    for start in starts:
        try:
            if oracle.demonstrate(start).success:
                return None
        except (OracleError, ValueError):
            continue
    return (
        f"the RRT* demonstrator reached the goal from none of {samples} sampled starts of "
        f"task '{task.name}'; is the goal reachable (walls, goal region)?"
    )
