"""Task files: the built-in maps, loading by name or path, and errors that name the field."""

from __future__ import annotations

import copy
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from early.envs import BUILTIN_TASKS, Task, TaskError, load_task, parse_task

NAV_WALLS = (((5.0, 10.0), (13.0, 10.0)), ((15.0, 10.0), (17.0, 10.0)))
SPEC_REGIONS = {
    "nav-1": {"start": ((0.01, 19.99), (4.0, 4.0)), "goal": ((10.0, 10.0), (16.0, 16.0))},
    "nav-2": {"start": ((0.01, 19.99), (4.0, 4.0)), "goal": ((0.01, 19.99), (16.0, 16.0))},
    "nav-3": {"start": ((0.01, 19.99), (1.0, 8.0)), "goal": ((0.01, 19.99), (12.0, 19.0))},
}


def valid_data() -> dict[str, Any]:
    """A complete, valid task in the TOML schema (a fresh copy each call)."""
    return {
        "name": "test-map",
        "size": [20.0, 20.0],
        "goal_radius": 1.0,
        "max_steps": 200,
        "r_query": 0.5,
        "walls": [[[5.0, 10.0], [13.0, 10.0]], [[2.0, 2.0], [4.0, 6.0]]],
        "start": {"x": [0.01, 19.99], "y": [1.0, 8.0]},
        "goal": {"x": [0.01, 19.99], "y": [12.0, 19.0]},
    }


def to_toml(data: dict[str, Any]) -> str:
    """TOML text for ``data``: top-level values, then one table per dict value.

    JSON's encodings of strings, numbers, booleans and lists are valid TOML values.
    """
    lines = [
        f"{key} = {json.dumps(value)}" for key, value in data.items() if not isinstance(value, dict)
    ]
    for key, table in data.items():
        if isinstance(table, dict):
            lines.append(f"\n[{key}]")
            lines += [f"{inner} = {json.dumps(value)}" for inner, value in table.items()]
    return "\n".join(lines) + "\n"


def write_task(tmp_path: Path, data: dict[str, Any], name: str = "map.toml") -> Path:
    path = tmp_path / name
    path.write_text(to_toml(data))
    return path


def with_change(path: tuple[str, ...], value: Any) -> dict[str, Any]:
    """``valid_data()`` with the field at ``path`` set to ``value``."""
    data = valid_data()
    target = data
    for key in path[:-1]:
        target = target[key]
    target[path[-1]] = value
    return data


def without(*path: str) -> dict[str, Any]:
    """``valid_data()`` with the field at ``path`` removed."""
    data = valid_data()
    target = data
    for key in path[:-1]:
        target = target[key]
    del target[path[-1]]
    return data


def load_error(tmp_path: Path, data: dict[str, Any]) -> str:
    """The message of the TaskError that loading ``data`` from a file raises."""
    path = write_task(tmp_path, data)
    with pytest.raises(TaskError) as caught:
        load_task(path)
    message = str(caught.value)
    assert message.startswith(str(path)), message  # names the file
    return message


# --- built-in tasks ----------------------------------------------------------------------------


@pytest.mark.parametrize("name", BUILTIN_TASKS)
def test_builtin_task_matches_the_spec_map(name: str) -> None:
    task = load_task(name)
    assert task.name == name
    assert task.size == (20.0, 20.0)
    assert task.goal_radius == 1.0
    assert task.max_steps == 200
    assert task.walls == NAV_WALLS
    assert 0.0 <= task.r_query <= 1.0


@pytest.mark.parametrize("name", BUILTIN_TASKS)
def test_builtin_task_start_and_goal_regions_match_the_spec(name: str) -> None:
    task = load_task(name)
    for label, region in (("start", task.start), ("goal", task.goal)):
        (x_lo, x_hi), (y_lo, y_hi) = SPEC_REGIONS[name][label]
        assert (region.x.lo, region.x.hi, region.y.lo, region.y.hi) == (x_lo, x_hi, y_lo, y_hi)


def test_builtin_names_are_exactly_the_three_nav_tasks() -> None:
    assert BUILTIN_TASKS == ("nav-1", "nav-2", "nav-3")


def test_wall_array_has_one_row_per_wall() -> None:
    walls = load_task("nav-1").wall_array
    assert walls.shape == (2, 2, 2)
    assert walls.dtype == np.float64
    assert np.array_equal(walls, np.array(NAV_WALLS))


def test_load_task_passes_a_task_object_through() -> None:
    task = load_task("nav-2")
    assert load_task(task) is task


def test_sampled_initial_states_are_float32_inside_the_regions() -> None:
    task = load_task("nav-3")
    states = task.sample_initial_states(np.random.default_rng(0), 500)
    assert states.shape == (500, 4)
    assert states.dtype == np.float32
    assert np.all((states[:, 1] >= 1.0) & (states[:, 1] <= 8.0))
    assert np.all((states[:, 3] >= 12.0) & (states[:, 3] <= 19.0))


def test_starts_drawn_onto_a_wall_are_drawn_again_as_one_by_one_checks_would() -> None:
    """A start line that runs along a wall for most of its length: the sampler checks
    its draws as a batch and redraws the bad ones, and must make the same draws as
    checking them one at a time (the same seed must give the same starts)."""
    from early.envs.dynamics import invalid_start_reason, valid_starts

    data = valid_data()
    data["walls"] = [[[14.0, 2.0], [14.0, 8.0]]]
    data["start"] = {"x": [14.0, 14.0], "y": [1.0, 9.0]}
    task = parse_task(data)

    def one_by_one(rng: np.random.Generator, n: int) -> np.ndarray:
        def draw(count: int) -> np.ndarray:
            states = [task.start.sample(rng, count), task.goal.sample(rng, count)]
            return np.concatenate(states, axis=1).astype(np.float32)

        states = draw(n)
        for i in range(n):
            while invalid_start_reason(task, states[i]) is not None:
                states[i] = draw(1)[0]
        return states

    states = task.sample_initial_states(np.random.default_rng(3), 200)
    assert valid_starts(task, states).all()
    assert np.array_equal(states, one_by_one(np.random.default_rng(3), 200))
    assert np.sum((states[:, 1] < 2.0) | (states[:, 1] > 8.0)) == 200  # all off the wall


# --- loading from a path -----------------------------------------------------------------------


def test_load_task_reads_a_file_by_path(tmp_path: Path) -> None:
    path = write_task(tmp_path, valid_data())
    task = load_task(path)
    assert task.name == "test-map"
    assert task.walls == (((5.0, 10.0), (13.0, 10.0)), ((2.0, 2.0), (4.0, 6.0)))
    assert task.start.y.lo == 1.0 and task.goal.y.hi == 19.0


def test_load_task_accepts_a_path_as_a_string(tmp_path: Path) -> None:
    path = write_task(tmp_path, valid_data())
    assert load_task(str(path)) == load_task(path)


def test_a_copy_of_a_builtin_file_loads_to_the_same_task(tmp_path: Path) -> None:
    task = load_task("nav-1")
    path = write_task(tmp_path, task.to_dict())
    assert load_task(path) == task


def test_integer_numbers_are_accepted_as_floats(tmp_path: Path) -> None:
    data = with_change(("size",), [20, 20])
    data["walls"] = [[[5, 10], [13, 10]]]
    task = load_task(write_task(tmp_path, data))
    assert task.size == (20.0, 20.0)
    assert task.walls == (((5.0, 10.0), (13.0, 10.0)),)


def test_a_map_without_walls_is_valid(tmp_path: Path) -> None:
    task = load_task(write_task(tmp_path, with_change(("walls",), [])))
    assert task.walls == ()
    assert task.wall_array.shape == (0, 2, 2)


# --- round trip and fingerprint ----------------------------------------------------------------


@pytest.mark.parametrize("name", BUILTIN_TASKS)
def test_to_dict_round_trips_through_parse_task(name: str) -> None:
    task = load_task(name)
    assert parse_task(task.to_dict()) == task


def test_to_dict_round_trips_a_custom_task() -> None:
    task = parse_task(valid_data())
    assert parse_task(task.to_dict()) == task
    assert task.to_dict() == valid_data()


def test_to_dict_is_json_serialisable() -> None:
    task = load_task("nav-3")
    assert parse_task(json.loads(json.dumps(task.to_dict()))) == task


def test_fingerprint_is_stable_for_the_same_task(tmp_path: Path) -> None:
    task = load_task("nav-1")
    assert task.fingerprint == load_task(write_task(tmp_path, task.to_dict())).fingerprint
    assert len(task.fingerprint) == 16


def test_fingerprint_differs_between_builtin_tasks() -> None:
    assert len({load_task(name).fingerprint for name in BUILTIN_TASKS}) == 3


def test_fingerprint_changes_when_a_wall_moves() -> None:
    moved = valid_data()
    moved["walls"][0][1] = [13.5, 10.0]
    assert parse_task(moved).fingerprint != parse_task(valid_data()).fingerprint


def test_fingerprint_changes_when_a_wall_is_added() -> None:
    more = valid_data()
    more["walls"].append([[15.0, 10.0], [17.0, 10.0]])
    assert parse_task(more).fingerprint != parse_task(valid_data()).fingerprint


def test_fingerprint_changes_when_the_size_changes() -> None:
    bigger = parse_task(with_change(("size",), [30.0, 20.0]))
    assert bigger.fingerprint != parse_task(valid_data()).fingerprint


def test_fingerprint_changes_when_a_region_changes() -> None:
    other = parse_task(with_change(("goal", "y"), [12.0, 18.0]))
    assert other.fingerprint != parse_task(valid_data()).fingerprint


# --- malformed files ---------------------------------------------------------------------------


@pytest.mark.parametrize(
    "field",
    ["name", "size", "goal_radius", "max_steps", "r_query", "walls", "start", "goal"],
)
def test_missing_top_level_field_is_named(tmp_path: Path, field: str) -> None:
    assert f"missing field '{field}'" in load_error(tmp_path, without(field))


def test_missing_region_coordinate_is_named(tmp_path: Path) -> None:
    message = load_error(tmp_path, without("goal", "y"))
    assert ".goal: missing field 'y'" in message


def test_unknown_field_is_named(tmp_path: Path) -> None:
    data = valid_data()
    data["colour"] = "red"
    data["speed"] = 2.0
    assert "unknown field(s) colour, speed" in load_error(tmp_path, data)


@pytest.mark.parametrize(
    ("path", "value", "field"),
    [
        (("goal_radius",), "1.0", ".goal_radius"),
        (("r_query",), "high", ".r_query"),
        (("size",), ["20", 20.0], ".size[0]"),
        (("size",), [20.0, True], ".size[1]"),
        (("start", "x"), [0.5, "19"], ".start.x[1]"),
        (("walls",), [[[5.0, "ten"], [13.0, 10.0]]], ".walls[0][0][1]"),
        (("name",), 3, ".name"),
        (("max_steps",), 200.0, ".max_steps"),
        (("max_steps",), "200", ".max_steps"),
        (("walls",), {"a": 1}, ".walls"),
        (("start",), [1.0, 2.0], "'start' must be a table"),
    ],
)
def test_bad_type_is_named(tmp_path: Path, path: tuple[str, ...], value: Any, field: str) -> None:
    assert field in load_error(tmp_path, with_change(path, value))


@pytest.mark.parametrize(
    ("path", "value", "field", "reason"),
    [
        (("goal_radius",), 0.0, ".goal_radius", "must be positive"),
        (("max_steps",), 0, ".max_steps", "positive integer"),
        (("r_query",), 1.5, ".r_query", "must lie in [0, 1]"),
        (("size",), [20.0, -1.0], ".size", "must be positive"),
        (("size",), [20.0], ".size", "expected a pair"),
    ],
)
def test_bad_value_is_named(
    tmp_path: Path, path: tuple[str, ...], value: Any, field: str, reason: str
) -> None:
    message = load_error(tmp_path, with_change(path, value))
    assert field in message
    assert reason in message


def test_reversed_range_is_named(tmp_path: Path) -> None:
    message = load_error(tmp_path, with_change(("start", "x"), [15.0, 5.0]))
    assert ".start.x: lower bound 15.0 is above upper bound 5.0" in message


@pytest.mark.parametrize(
    ("path", "value", "field"),
    [
        (("goal", "y"), [12.0, 25.0], ".goal.y"),
        (("goal", "y"), [12.0, 20.0], ".goal.y"),  # the border itself is outside
        (("start", "x"), [0.0, 5.0], ".start.x"),
        (("start", "y"), [-3.0, 5.0], ".start.y"),
    ],
)
def test_range_outside_the_map_is_named(
    tmp_path: Path, path: tuple[str, ...], value: list[float], field: str
) -> None:
    message = load_error(tmp_path, with_change(path, value))
    assert f"{field}: " in message
    assert "strictly inside" in message


def test_range_is_checked_against_this_maps_size(tmp_path: Path) -> None:
    data = with_change(("size",), [10.0, 20.0])
    assert ".start.x: " in load_error(tmp_path, data)  # x up to 19.99 on a 10-wide map


def test_fixed_value_range_is_valid() -> None:
    task = parse_task(with_change(("start", "y"), [4.0, 4.0]))
    assert (task.start.y.lo, task.start.y.hi) == (4.0, 4.0)


def test_zero_length_wall_is_named(tmp_path: Path) -> None:
    data = valid_data()
    data["walls"][1] = [[3.0, 3.0], [3.0, 3.0]]
    message = load_error(tmp_path, data)
    assert ".walls[1]: the two endpoints are the same point" in message


@pytest.mark.parametrize(
    ("wall", "field"),
    [
        ([[5.0, 10.0]], ".walls[1]: expected a segment"),
        ([[5.0, 10.0], [13.0, 10.0], [14.0, 10.0]], ".walls[1]: expected a segment"),
        ([5.0, 10.0], ".walls[1][0]: expected a pair"),
        ([[5.0, 10.0, 1.0], [13.0, 10.0]], ".walls[1][0]: expected a pair"),
        ([[5.0, 10.0], [13.0]], ".walls[1][1]: expected a pair"),
    ],
)
def test_wall_that_is_not_a_pair_of_points_is_named(
    tmp_path: Path, wall: list[Any], field: str
) -> None:
    data = valid_data()
    data["walls"][1] = wall
    assert field in load_error(tmp_path, data)


def test_invalid_toml_is_reported_with_the_path(tmp_path: Path) -> None:
    path = tmp_path / "broken.toml"
    path.write_text('name = "broken"\nsize = [20.0, 20.0\n')
    with pytest.raises(TaskError, match=r"broken\.toml: not valid TOML"):
        load_task(path)


def test_nonexistent_name_is_reported() -> None:
    with pytest.raises(TaskError, match=r"no task 'nav-9': not a built-in task \(nav-1, nav-2"):
        load_task("nav-9")


def test_nonexistent_path_is_reported(tmp_path: Path) -> None:
    missing = tmp_path / "missing.toml"
    with pytest.raises(TaskError, match="no such file"):
        load_task(missing)


def test_a_directory_is_not_a_task_file(tmp_path: Path) -> None:
    with pytest.raises(TaskError, match="no such file"):
        load_task(tmp_path)


def test_task_error_is_a_value_error() -> None:
    assert issubclass(TaskError, ValueError)


def test_parse_task_names_fields_under_the_given_location() -> None:
    data = with_change(("goal_radius",), "big")
    with pytest.raises(TaskError, match=r"^config\.task\.goal_radius: expected a finite number"):
        parse_task(data, where="config.task")


def test_parse_task_does_not_modify_its_input() -> None:
    data = valid_data()
    snapshot = copy.deepcopy(data)
    parse_task(data)
    assert data == snapshot


def test_task_is_immutable() -> None:
    task: Task = load_task("nav-1")
    with pytest.raises(AttributeError):
        task.goal_radius = 2.0  # type: ignore[misc]
