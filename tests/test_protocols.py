"""The evaluation protocols: the reference code's test starts and its sampled policy."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from early.envs import load_task, parse_task
from early.evaluate import Evaluator, ProtocolError
from early.evaluate import test_starts as starts_of  # not named test_*: pytest would collect it

# default_rng(seed).random() for seeds 0, 1 and 9: first and hundredth draws.
U = {0: (0.6369616873214543, 0.8223738275430704), 1: (0.5118216247002567, 0.7252939380762389)}
U9_FIRST = 0.8702492039700847


def x_of(u: float) -> float:
    return 0.01 + (19.9 - 0.01) * u  # the reference's uniform(0.01, 19.9)


def test_nav1_reference_starts_vary_x_only_and_keep_the_fixed_goal():
    starts = starts_of(load_task("nav-1"), 1000, protocol="reference")
    assert starts.shape == (1000, 4) and starts.dtype == np.float32
    np.testing.assert_allclose(starts[0], [x_of(U[0][0]), 4.0, 10.0, 16.0], rtol=1e-6)
    np.testing.assert_allclose(starts[99, 0], x_of(U[0][1]), rtol=1e-6)
    np.testing.assert_allclose(starts[100, 0], x_of(U[1][0]), rtol=1e-6)  # seed 1 starts here
    np.testing.assert_allclose(starts[900, 0], x_of(U9_FIRST), rtol=1e-6)
    assert (starts[:, 1] == 4.0).all() and (starts[:, 2:] == [10.0, 16.0]).all()


def test_nav2_reference_goal_x_equals_start_x():
    starts = starts_of(load_task("nav-2"), 1000, protocol="reference")
    np.testing.assert_allclose(starts[199], [x_of(U[1][1]), 4.0, x_of(U[1][1]), 16.0], rtol=1e-6)
    np.testing.assert_array_equal(starts[:, 0], starts[:, 2])
    assert (starts[:, 3] == 16.0).all()


def test_nav3_reference_goal_lies_straight_up_eleven_above_the_start():
    starts = starts_of(load_task("nav-3"), 1000, protocol="reference")
    u = U[0][0]
    np.testing.assert_allclose(starts[0], [x_of(u), 1 + 7 * u, x_of(u), 12 + 7 * u], rtol=1e-6)
    np.testing.assert_array_equal(starts[:, 0], starts[:, 2])
    np.testing.assert_allclose(starts[:, 3] - starts[:, 1], 11.0, atol=1e-5)
    assert starts[:, 1].min() >= 1.0 and starts[:, 1].max() <= 8.0


def test_fewer_reference_episodes_take_each_seeds_first_draws():
    full = starts_of(load_task("nav-2"), 1000, protocol="reference")
    few = starts_of(load_task("nav-2"), 20, protocol="reference")
    np.testing.assert_array_equal(few, full[[s * 100 + i for s in range(10) for i in range(2)]])


def test_task_protocol_is_the_seeded_start_distribution():
    task = load_task("nav-2")
    starts = starts_of(task, 1000)
    np.testing.assert_array_equal(starts, starts_of(task, 1000, protocol="task"))
    assert not np.array_equal(starts[:, 0], starts[:, 2])


@pytest.mark.parametrize(
    ("protocol", "episodes", "message"),
    [
        ("mine", 1000, "unknown evaluation protocol 'mine'"),
        ("reference", 15, "multiple of 10"),
    ],
)
def test_bad_protocol_requests_are_refused(protocol: str, episodes: int, message: str):
    with pytest.raises(ProtocolError, match=message):
        starts_of(load_task("nav-1"), episodes, protocol=protocol)


def test_reference_protocol_is_refused_for_a_task_of_ones_own():
    task = parse_task(load_task("nav-1").to_dict() | {"name": "corridor"})
    with pytest.raises(ProtocolError, match="defined for nav-1, nav-2, nav-3 only"):
        starts_of(task, 1000, protocol="reference")


def test_a_sampling_evaluation_repeats_and_leaves_the_global_generator_alone():
    evaluator = Evaluator(load_task("nav-1"), episodes=50, protocol="reference")

    def noisy(obs: np.ndarray) -> np.ndarray:
        return torch.randn(len(obs), 2).clamp(-1, 1).numpy()

    torch.manual_seed(3)
    expected_next = torch.rand(1)
    torch.manual_seed(3)
    first = evaluator.evaluate(noisy, record_paths=True)
    assert torch.rand(1) == expected_next  # training draws as if nothing was evaluated
    second = evaluator.evaluate(noisy, record_paths=True)
    np.testing.assert_array_equal(first.paths, second.paths)
