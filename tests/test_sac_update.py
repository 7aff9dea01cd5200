"""The hand-written gradients of early/sac_update.py against autograd, term by term.

tests/test_fast_path.py compares whole updates, but Adam divides each gradient by
its own running scale, so a gradient off by a constant factor would still step
almost the same. Here each gradient is compared with autograd's directly.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from early.sac import SAC, SACConfig
from early.sac_update import (
    ActorParams,
    CriticParams,
    actor_backward,
    actor_forward,
    critic_backward,
    critic_forward,
    critic_input_backward,
)

TOLERANCE = {"rtol": 1e-4, "atol": 1e-6}


def agent(layer_norm: bool) -> SAC:
    torch.manual_seed(0)
    # Scaled inputs keep float32 rounding within the comparisons' 1e-6: on raw map
    # coordinates the activations are 20 times larger (the maths is the same).
    config = SACConfig(critic_layer_norm=layer_norm, scale_inputs=True)
    sac = SAC(4, 2, np.full(4, 20.0), config)
    with torch.no_grad():  # away from the initial weights, so no gradient is trivially small
        for p in [*sac.actor.parameters(), *sac.critic.parameters()]:
            p.add_(0.05 * torch.randn_like(p))
    return sac


def observations(n: int = 64) -> torch.Tensor:
    return torch.rand(n, 4, generator=torch.Generator().manual_seed(1)) * 20


def assert_grads_equal(got, want) -> None:
    for g, w in zip(got, want, strict=True):
        torch.testing.assert_close(g, w, **TOLERANCE)


@pytest.mark.parametrize("layer_norm", [True, False], ids=["layer-norm", "plain"])
def test_critic_gradients_are_autograds(layer_norm: bool):
    sac = agent(layer_norm)
    obs = observations()
    actions = torch.rand(len(obs), 2, generator=torch.Generator().manual_seed(2)) * 2 - 1
    weight = torch.randn(2, len(obs), generator=torch.Generator().manual_seed(3))
    loss = (weight * sac.critic(obs, actions)).sum()  # any loss: its d/dq is weight
    want = torch.autograd.grad(loss, list(sac.critic.parameters()))

    params = CriticParams.of(sac.critic)
    with torch.no_grad():
        saved = critic_forward(params, sac.critic.input_scale, layer_norm, obs, actions)
        got = critic_backward(params, saved, weight)
    assert_grads_equal(got, want)


@pytest.mark.parametrize("layer_norm", [True, False], ids=["layer-norm", "plain"])
def test_critic_input_gradient_is_autograds(layer_norm: bool):
    sac = agent(layer_norm)
    obs = observations()
    actions = (
        torch.rand(len(obs), 2, generator=torch.Generator().manual_seed(2)) * 2 - 1
    ).requires_grad_()
    weight = torch.randn(2, len(obs), generator=torch.Generator().manual_seed(3))
    (want,) = torch.autograd.grad((weight * sac.critic(obs, actions)).sum(), [actions])

    params = CriticParams.of(sac.critic)
    with torch.no_grad():
        saved = critic_forward(params, sac.critic.input_scale, layer_norm, obs, actions)
        got = critic_input_backward(params, sac.critic.input_scale, saved, weight)[:, 4:]
    torch.testing.assert_close(got, want, **TOLERANCE)


def test_actor_gradients_are_autograds():
    """Through both routes: the action (into some critic) and the log-probability."""
    sac = agent(layer_norm=True)
    obs = observations()
    d_log_prob = 0.37
    action_weight = torch.randn(len(obs), 2, generator=torch.Generator().manual_seed(4))

    torch.manual_seed(5)
    action, log_prob = sac.actor.sample(obs)
    loss = (action_weight * action).sum() + d_log_prob * log_prob.sum()
    want = torch.autograd.grad(loss, list(sac.actor.parameters()))

    params = ActorParams.of(sac.actor)
    torch.manual_seed(5)  # the same noise
    with torch.no_grad():
        saved = actor_forward(params, sac.actor.obs_scale, obs)
        got = actor_backward(params, saved, action_weight, torch.tensor(d_log_prob))
    assert_grads_equal(got, want)


def test_a_wrong_gradient_is_told_apart():
    """The comparison is sharp: one bias gradient 1 % off fails it."""
    sac = agent(layer_norm=True)
    obs = observations()
    actions = torch.zeros(len(obs), 2)
    weight = torch.ones(2, len(obs))
    want = torch.autograd.grad(
        (weight * sac.critic(obs, actions)).sum(), list(sac.critic.parameters())
    )
    params = CriticParams.of(sac.critic)
    with torch.no_grad():
        got = list(
            critic_backward(
                params, critic_forward(params, sac.critic.input_scale, True, obs, actions), weight
            )
        )
    got[3] = got[3] * 1.01
    with pytest.raises(AssertionError):
        assert_grads_equal(got, want)
