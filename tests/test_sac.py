"""SAC: the networks' shapes and maths, and that an update learns."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch
from torch import nn

from early.sac import SAC, Batch, SACConfig, TwinQ


def fixed_batch(n: int = 128, seed: int = 0) -> Batch:
    g = torch.Generator().manual_seed(seed)
    obs = torch.rand(n, 4, generator=g) * 20
    terminal = torch.rand(n, generator=g) < 0.1
    return Batch(
        observations=obs,
        actions=torch.rand(n, 2, generator=g) * 2 - 1,
        rewards=torch.where(terminal, 1000.0, -1.0),  # the goal reward ends an episode
        next_observations=obs + torch.rand(n, 4, generator=g) - 0.5,
        terminated=terminal.float(),
        discount=0.99 * (1 - terminal.float()),
    )


@pytest.mark.parametrize(
    ("config", "fraction"),
    [
        # Layer-normalised critics reach Q values near 1000 slowly (their last layer's
        # weights must grow), so on raw rewards the loss falls slowly but steadily.
        (SACConfig(), 0.985),
        (SACConfig(critic_layer_norm=False), 0.8),
        (SACConfig(reward_scale=0.01), 0.8),
    ],
    ids=["default", "no-layer-norm", "scaled-rewards"],
)
def test_update_lowers_critic_loss_on_a_fixed_batch(config: SACConfig, fraction: float):
    torch.manual_seed(0)
    sac = SAC(4, 2, np.full(4, 20.0), config)
    batch = fixed_batch()
    first = sac.update(batch).critic
    for _ in range(300):
        last = sac.update(batch).critic
    assert last < fraction * first
    assert sac.updates == 301


@pytest.mark.parametrize("layer_norm", [False, True])
def test_twin_q_equals_two_separate_mlps(layer_norm: bool):
    torch.manual_seed(0)
    twin = TwinQ(4, 2, 16, np.full(4, 20.0), layer_norm=layer_norm)
    obs, act = torch.rand(8, 4) * 20, torch.rand(8, 2) * 2 - 1
    x = torch.cat([obs, act], -1) * twin.input_scale
    for k in range(2):

        def norm() -> nn.Module:
            return nn.LayerNorm(16, elementwise_affine=False) if layer_norm else nn.Identity()

        mlp = nn.Sequential(
            nn.Linear(6, 16),
            norm(),
            nn.ReLU(),
            nn.Linear(16, 16),
            norm(),
            nn.ReLU(),
            nn.Linear(16, 1),
        )
        linears = [m for m in mlp if isinstance(m, nn.Linear)]
        with torch.no_grad():
            for layer, w, b in zip(linears, twin.weights, twin.biases, strict=True):
                layer.weight.copy_(w[k].T)
                layer.bias.copy_(b[k, 0])
        torch.testing.assert_close(twin(obs, act)[k], mlp(x).squeeze(-1))


def test_actions_are_squashed_and_log_prob_matches_torch_distributions():
    torch.manual_seed(0)
    # On scaled inputs the untrained policy's actions stay off tanh's +-1, where
    # torch's TanhTransform needs the clamp below and would differ.
    sac = SAC(4, 2, np.full(4, 20.0), SACConfig(scale_inputs=True))
    obs = torch.rand(64, 4) * 20
    torch.manual_seed(1)
    action, log_prob = sac.actor.sample(obs)
    assert action.abs().max() <= 1.0
    mean, log_std = sac.actor(obs)
    dist = torch.distributions.TransformedDistribution(
        torch.distributions.Normal(mean, log_std.exp()),
        [torch.distributions.TanhTransform(cache_size=1)],
    )
    clipped = action.clamp(-1 + 1e-6, 1 - 1e-6)
    torch.testing.assert_close(log_prob, dist.log_prob(clipped).sum(-1), rtol=1e-3, atol=1e-2)
    det = sac.act(obs.numpy(), deterministic=True)
    np.testing.assert_allclose(det, torch.tanh(mean).detach().numpy(), rtol=1e-6)


def test_draw_is_the_action_sample_gives_for_the_same_noise():
    """Acting skips the log-probability, and nothing else: the same bits, seed for seed."""
    torch.manual_seed(0)
    sac = SAC(4, 2, np.full(4, 20.0), SACConfig())
    obs = torch.rand(64, 4) * 20
    with torch.no_grad():
        torch.manual_seed(3)
        sampled, _ = sac.actor.sample(obs)
        torch.manual_seed(3)
        drawn = sac.actor.draw(obs)
    assert torch.equal(drawn, sampled)
    with torch.no_grad():  # one observation, as a roll-out acts
        torch.manual_seed(4)
        one, _ = sac.actor.sample(obs[:1])
    torch.manual_seed(4)
    assert np.array_equal(sac.act(obs[0].numpy()), one[0].numpy())


@pytest.mark.parametrize("compile", [False, True], ids=["eager", "compiled"])
def test_update_and_act_is_an_update_then_an_action(compile: bool):
    """The inline loop's one call gives the losses and action of the two calls it replaces,
    from the same state and seed: bit for bit eagerly, to float tolerance compiled
    (where the action is drawn in the update's graph).

    Its noise is drawn after the update's: drawn first, it would be the update's
    numbers. And the action is the updated policy's: the old one's differs by far more
    than the tolerance, as the last check shows.
    """
    torch.manual_seed(0)
    sac = SAC(4, 2, np.full(4, 20.0), SACConfig(compile=compile))
    observations = np.random.default_rng(0).uniform(0, 20, size=(4, 4)).astype(np.float32)
    for step, obs in enumerate(observations):
        batch = fixed_batch(seed=step)
        before = copy.deepcopy(sac.state_dict())
        torch.manual_seed(10 + step)
        losses = sac.update(batch)
        action = sac.act(obs)
        sac.load_state_dict(before)
        torch.manual_seed(10 + step)
        losses_together, action_together = sac.update_and_act(batch, obs)
        assert action_together.shape == (2,) and action_together.dtype == np.float32
        np.testing.assert_allclose(losses_together, losses, rtol=1e-5)
        np.testing.assert_allclose(action_together, action, rtol=1e-5, atol=1e-6)
        if not compile:  # eagerly the very same ops: the same bits
            assert losses_together == losses
            assert np.array_equal(action_together, action)
    with pytest.raises(ValueError, match="one observation"):
        sac.update_and_act(batch, observations)  # a roll-out acts at one at a time
    assert sac.updates == len(observations)  # one per step, none for the refused call
    sac.load_state_dict(before)
    torch.manual_seed(10 + step)
    _ = torch.randn(2 * len(batch.rewards), 2)  # the update's noise, without its update
    stale = sac.act(obs)
    assert np.abs(stale - action_together).max() > 1e-4


def test_target_critic_trails_by_tau():
    torch.manual_seed(0)
    sac = SAC(4, 2, np.full(4, 20.0), SACConfig(tau=0.01))
    before = [p.detach().clone() for p in sac.critic_target.parameters()]
    sac.update(fixed_batch())
    for old, new, online in zip(
        before, sac.critic_target.parameters(), sac.critic.parameters(), strict=True
    ):
        torch.testing.assert_close(new, 0.99 * old + 0.01 * online.detach())


def test_fixed_temperature_stays_fixed():
    sac = SAC(4, 2, np.full(4, 20.0), SACConfig(autotune_entropy=False, alpha=0.2))
    for _ in range(5):
        losses = sac.update(fixed_batch())
    assert abs(losses.alpha - 0.2) < 1e-7


def test_state_dict_round_trip():
    torch.manual_seed(0)
    a = SAC(4, 2, np.full(4, 20.0), SACConfig())
    a.update(fixed_batch())
    b = SAC(4, 2, np.full(4, 20.0), SACConfig())
    b.load_state_dict(a.state_dict())
    obs = np.random.default_rng(0).uniform(0, 20, (5, 4)).astype(np.float32)
    np.testing.assert_array_equal(a.act(obs, True), b.act(obs, True))
    assert b.updates == 1
