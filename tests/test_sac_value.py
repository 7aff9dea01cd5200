"""The paper's state-value SAC against a plain transcription of its update, step by step."""

from __future__ import annotations

import copy
import io

import numpy as np
import torch
from torch import nn
from torch.distributions import Normal

from early.sac import Batch
from early.sac_value import ValueSAC, ValueSACConfig
from early.trajectory import Trajectory


def fixed_batch(n: int = 128) -> Batch:
    g = torch.Generator().manual_seed(0)
    obs = torch.rand(n, 4, generator=g) * 20
    terminated = (torch.rand(n, generator=g) < 0.1).float()
    return Batch(
        obs,
        torch.rand(n, 2, generator=g) * 2 - 1,
        torch.where(terminated > 0, 1000.0, -1.0),
        obs + torch.rand(n, 4, generator=g) - 0.5,
        terminated,
        0.99 * (1 - terminated),
    )


def reference_update(sac: ValueSAC, batch: Batch) -> dict[str, float]:
    """The update as the paper's code writes it: per-dimension log-probabilities broadcast
    against per-sample values, one Adam per network, each loss stepped in turn."""
    q1, q2, value, value_target, policy = sac.q1, sac.q2, sac.value, sac.value_target, sac.actor
    opts = {
        name: torch.optim.Adam(net.parameters(), lr=3e-4)
        for name, net in (("q1", q1), ("q2", q2), ("value", value), ("policy", policy))
    }
    state, action = batch.observations, batch.actions
    reward, done = batch.rewards.unsqueeze(1), batch.terminated.unsqueeze(1)
    mse = nn.MSELoss()

    target_q = reward + (1 - done) * 0.99 * value_target(batch.next_observations)
    for name, q in (("q1", q1), ("q2", q2)):
        loss = mse(q(state, action).unsqueeze(1), target_q.detach())
        opts[name].zero_grad()
        loss.backward()
        opts[name].step()

    mean, log_std = policy(state)
    std = log_std.exp()
    z = torch.randn_like(mean)
    new_action = torch.tanh(mean + std * z)
    log_prob = Normal(mean, std).log_prob(mean + std * z) - torch.log(1 - new_action.pow(2) + 1e-6)
    new_q = torch.min(q1(state, new_action), q2(state, new_action)).unsqueeze(1)
    value_loss = mse(value(state).expand_as(log_prob), (new_q - log_prob).detach())
    opts["value"].zero_grad()
    value_loss.backward()
    opts["value"].step()
    policy_loss = (log_prob - new_q).mean()
    opts["policy"].zero_grad()
    policy_loss.backward()
    opts["policy"].step()
    with torch.no_grad():
        for t, p in zip(value_target.parameters(), value.parameters(), strict=True):
            t.copy_(t * (1.0 - 0.01) + p * 0.01)
    return {"policy": float(policy_loss.detach())}


def test_one_update_matches_the_reference_transcription():
    torch.manual_seed(1)
    ours = ValueSAC(4, 2, ValueSACConfig())
    theirs = copy.deepcopy(ours)
    batch = fixed_batch()
    torch.manual_seed(7)
    losses = ours.update(batch)
    torch.manual_seed(7)
    expected = reference_update(theirs, batch)
    assert abs(losses.actor - expected["policy"]) < 1e-4 * max(1.0, abs(expected["policy"]))
    for net in ("actor", "q1", "q2", "value", "value_target"):
        for a, b in zip(
            getattr(ours, net).parameters(), getattr(theirs, net).parameters(), strict=True
        ):
            torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)


def test_last_layers_start_small_and_the_policy_starts_wide():
    sac = ValueSAC(4, 2, ValueSACConfig())
    for layer in (sac.actor.mean, sac.actor.log_std, sac.value[-1], sac.q1.net[-1]):
        assert layer.weight.abs().max() <= 3e-3 and layer.bias.abs().max() <= 3e-3
    _, log_std = sac.actor(torch.rand(16, 4) * 20)
    assert log_std.abs().max() < 0.5  # std near 1: the untrained policy explores


def test_td_errors_bootstrap_through_the_value_target_except_after_a_terminal_step():
    sac = ValueSAC(4, 2, ValueSACConfig())
    obs = np.float32([[1, 4, 10, 16], [2, 5, 10, 16], [3, 6, 10, 16]])
    actions = np.float32([[1, 1], [1, 1]])
    trajectory = Trajectory(obs, actions, np.float32([-1, 1000]), terminated=True, truncated=False)
    errors = sac.td_errors(trajectory)
    with torch.no_grad():
        o = torch.as_tensor(obs)
        q = sac.min_q(o[:2], torch.as_tensor(actions))
        v_next = sac.value_target(o[1:2]).squeeze(-1)
    np.testing.assert_allclose(errors[0], -1 + 0.99 * float(v_next[0]) - float(q[0]), rtol=1e-5)
    np.testing.assert_allclose(errors[1], 1000 - float(q[1]), rtol=1e-5)


def test_a_loaded_state_acts_and_learns_as_the_saved_one():
    torch.manual_seed(2)
    sac = ValueSAC(4, 2, ValueSACConfig())
    sac.update(fixed_batch())
    saved = io.BytesIO()  # through a file, as policy.pt is: a live state shares Adam's tensors
    torch.save(sac.state_dict(), saved)
    saved.seek(0)
    restored = ValueSAC(4, 2, ValueSACConfig())
    restored.load_state_dict(torch.load(saved, weights_only=False))
    obs = np.float32([[3, 4, 10, 16]])
    np.testing.assert_array_equal(
        sac.act(obs, deterministic=True), restored.act(obs, deterministic=True)
    )
    torch.manual_seed(5)
    first = sac.update(fixed_batch())
    torch.manual_seed(5)
    again = restored.update(fixed_batch())
    assert first == again and restored.updates == 2
