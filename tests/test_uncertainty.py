"""Trajectory TD uncertainty on a hand-computed trajectory."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from early.agent import SACAgent
from early.config import TrainConfig
from early.envs import load_task
from early.sac import SAC, SACConfig
from early.trajectory import Trajectory
from early.uncertainty import td_errors, trajectory_uncertainty


class LinearQ:
    """Q(s, a) = x + 10 * v_x: simple enough to compute TD errors by hand."""

    def min_q(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return obs[:, 0] + 10.0 * action[:, 0]


class FixedPolicy:
    """Always proposes the action (0.5, 0): the bootstrap action after truncation."""

    def draw(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.tensor([[0.5, 0.0]]).expand(len(obs), 2)


def three_steps(terminated: bool) -> Trajectory:
    return Trajectory(
        observations=np.array(
            [[1, 4, 10, 16], [2, 4, 10, 16], [3, 4, 10, 16], [4, 4, 10, 16]], dtype=np.float32
        ),
        actions=np.array([[1, 0], [1, 0], [1, 0]], dtype=np.float32),
        rewards=np.array([-1, -1, 1000 if terminated else -1], dtype=np.float32),
        terminated=terminated,
        truncated=not terminated,
    )


def test_td_errors_of_terminated_trajectory_by_hand():
    gamma = 0.9
    # Q(s_t, a_t) = x_t + 10: 11, 12, 13. Next: Q(s_1,a_1)=12, Q(s_2,a_2)=13, terminal.
    expected = np.array([-1 + 0.9 * 12 - 11, -1 + 0.9 * 13 - 12, 1000 - 13])
    delta = td_errors(three_steps(True), LinearQ(), FixedPolicy(), gamma)
    np.testing.assert_allclose(delta, expected, rtol=1e-6)
    u = trajectory_uncertainty(three_steps(True), LinearQ(), FixedPolicy(), gamma)
    assert u == pytest.approx(np.mean(np.abs(expected)), rel=1e-6)


def test_truncated_trajectory_bootstraps_with_policy_action():
    gamma = 0.9
    # Last step: r = -1, bootstrap Q(s_3, pi(s_3)) = 4 + 10 * 0.5 = 9.
    delta = td_errors(three_steps(False), LinearQ(), FixedPolicy(), gamma)
    assert delta[-1] == pytest.approx(-1 + 0.9 * 9 - 13)


def test_real_networks_give_finite_uncertainty_matching_the_formula():
    torch.manual_seed(0)
    sac = SAC(4, 2, np.full(4, 20.0), SACConfig())
    traj = three_steps(True)
    u = trajectory_uncertainty(traj, sac.critic, sac.actor, 0.99)
    with torch.no_grad():
        obs = torch.as_tensor(traj.observations)
        act = torch.as_tensor(traj.actions)
        q = sac.critic.min_q(obs[:-1], act)
        q_next = torch.cat([sac.critic.min_q(obs[1:-1], act[1:]), torch.zeros(1)])
        delta = torch.as_tensor(traj.rewards) + 0.99 * q_next - q
    assert np.isfinite(u)
    assert u == pytest.approx(float(delta.abs().mean()), rel=1e-5)


@pytest.mark.parametrize("learner", ["sac", "sac-value"])
def test_the_agent_asks_its_learner_for_td_errors_start_and_checkpoint(learner: str):
    torch.manual_seed(0)
    config = TrainConfig(learner=learner, sac=SACConfig(reward_scale=0.01))
    agent = SACAgent.build(config, load_task("nav-1"))
    traj = three_steps(True)  # no bootstrap action to draw: the same errors on every call
    if learner == "sac":
        sac = agent.sac
        assert isinstance(sac, SAC)
        gamma = sac.config.gamma
        expected = td_errors(traj, sac.critic, sac.actor, gamma, 0.01)  # on the critics' scale
        assert set(agent.checkpoint()) == {"sac", "sac_config"}
    else:
        expected = agent.sac.td_errors(traj)
        assert set(agent.checkpoint()) == {"sac_value", "sac_value_config"}
    np.testing.assert_allclose(agent.td_errors(traj), expected)
    # SAC starts once its own roll-outs fill a batch; the paper's learner once both buffers do.
    batch = agent.batch_size
    assert agent.sac.can_update(batch + 1, 0, batch)
    assert agent.sac.can_update(batch // 2, batch // 2 + 1, batch) == (learner == "sac-value")
