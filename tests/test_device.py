"""``--device``: where SAC's networks and updates run, and what stays on the CPU.

Here (a CPU machine) the CUDA tests skip, saying so; where torch sees a GPU they run.
The update's own CUDA check against the plain reference is in test_fast_path.py.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from early.envs import load_task
from early.methods import load_agent_policy
from early.sac import SAC, Batch, SACConfig, on_cpu
from early.torch_setup import resolve_device
from early.trajectory import Trajectory

ROOT = Path(__file__).resolve().parents[1]
HAS_CUDA = torch.cuda.is_available()
NO_CUDA = "no CUDA device here (torch.cuda.is_available() is False): runs where there is one"
needs_cuda = pytest.mark.skipif(not HAS_CUDA, reason=NO_CUDA)
needs_no_cuda = pytest.mark.skipif(HAS_CUDA, reason="checks the refusal on a CPU-only machine")


def batch(seed: int, rows: int = 32) -> Batch:
    g = torch.Generator().manual_seed(seed)
    obs = torch.rand(rows, 4, generator=g) * 20
    return Batch(
        obs,
        torch.rand(rows, 2, generator=g) * 2 - 1,
        torch.where(torch.rand(rows, generator=g) < 0.1, 1000.0, -1.0),
        obs + 0.3,
        torch.zeros(rows),
        torch.full((rows,), 0.99),
    )


def test_auto_picks_cuda_exactly_when_torch_sees_one():
    assert resolve_device("auto").type == ("cuda" if HAS_CUDA else "cpu")
    assert resolve_device("cpu") == torch.device("cpu")
    with pytest.raises(ValueError, match="unknown device"):
        resolve_device("tpu")


@needs_no_cuda
def test_cuda_is_refused_where_there_is_none():
    with pytest.raises(ValueError, match="no CUDA device"):
        resolve_device("cuda")
    with pytest.raises(ValueError, match="no CUDA device"):
        SAC(4, 2, np.full(4, 20.0), SACConfig(device="cuda"))


@needs_no_cuda
@pytest.mark.parametrize("command", ["train", "learner"])
def test_the_commands_refuse_cuda_before_anything_starts(command: str, tmp_path: Path):
    args = [sys.executable, "-m", "services", command, "--device", "cuda"]
    if command == "train":
        args += ["--inline", "--run-dir", str(tmp_path / "run")]
    else:
        config = tmp_path / "config.json"
        config.write_text("{}")
        args += ["--run", "r", "--config", str(config), "--run-dir", str(tmp_path / "run")]
        args += ["--connect", "tcp/127.0.0.1:1"]
    done = subprocess.run(args, cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert done.returncode != 0
    assert "--device" in done.stderr and "no CUDA device" in done.stderr, done.stderr
    assert not (tmp_path / "run").exists()  # refused before the run directory was made


def test_a_sac_learner_s_settings_refuse_a_device_for_other_methods():
    from early.config import TrainConfig
    from early.methods import validate

    with pytest.raises(ValueError, match="device"):
        validate(TrainConfig(method="bc", sac=SACConfig(device="auto")))
    with pytest.raises(ValueError, match="device"):
        validate(TrainConfig(sac=SACConfig(device="gpu")))
    validate(TrainConfig(sac=SACConfig(device="auto")))


def test_on_cpu_moves_every_tensor_of_nested_state():
    state = {"a": torch.ones(2), "b": [torch.zeros(1), {"c": torch.ones(1)}], "n": 3}
    moved = on_cpu(state)
    assert moved["n"] == 3 and torch.equal(moved["b"][1]["c"], torch.ones(1))
    assert moved["a"] is state["a"]  # on the CPU already: not copied


@needs_cuda
@pytest.mark.parametrize("compile", [False, True], ids=["eager", "compiled"])
def test_on_cuda_the_update_acts_scores_and_checkpoints_for_the_cpu(compile: bool):
    torch.manual_seed(0)
    sac = SAC(4, 2, np.full(4, 20.0), SACConfig(device="cuda", compile=compile))
    assert sac.log_alpha.device.type == "cuda"
    for seed in range(3):
        losses = sac.update(batch(seed))
        assert np.isfinite(losses.critic)
    losses, action = sac.update_and_act(batch(3), np.full(4, 5.0, dtype=np.float32))
    assert action.shape == (2,) and action.dtype == np.float32
    assert sac.act(np.full((3, 4), 5.0)).shape == (3, 2)
    obs = np.random.default_rng(0).uniform(0, 20, (6, 4)).astype(np.float32)
    rewards = np.r_[np.full(4, -1.0), 1000.0].astype(np.float32)
    trajectory = Trajectory(obs, np.zeros((5, 2), np.float32), rewards, True, False)
    assert sac.td_errors(trajectory).shape == (5,)
    state = sac.state_dict()
    tensors = [t for part in on_cpu_values(state) for t in part]
    assert tensors and all(t.device.type == "cpu" for t in tensors)
    # A GPU run's policy.pt is scored on the CPU.
    checkpoint = sac.checkpoint()
    policy = load_agent_policy(checkpoint, load_task("nav-1"), deterministic=True)
    np.testing.assert_allclose(
        policy(obs[0]), sac.act(obs[0], deterministic=True), rtol=1e-4, atol=1e-5
    )


def on_cpu_values(state: object) -> list[list[torch.Tensor]]:
    """Every tensor in ``state``, for the device check."""
    if isinstance(state, torch.Tensor):
        return [[state]]
    if isinstance(state, dict):
        return [t for value in state.values() for t in on_cpu_values(value)]
    if isinstance(state, list | tuple):
        return [t for value in state for t in on_cpu_values(value)]
    return []
