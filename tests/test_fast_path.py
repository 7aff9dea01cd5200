"""The fast SAC update and replay sampling against a plain reference written here.

The reference is SAC as a textbook writes it, with forward passes of its own (not
early/sac_update.py's, which the networks' ``forward`` methods now call):
``loss.backward()``, ``optimizer.step()`` with a default ``torch.optim.Adam``, the
critics frozen by ``requires_grad_`` for the actor step, the temperature through its
own loss, and batches gathered field by field.
Starting from the same networks, seed and batches, several consecutive updates must
give the same losses and the same parameters within float tolerance; a reference
that differs in one detail must be told apart.
"""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest
import torch
from torch.nn import functional as F

from early.replay import DualReplay
from early.sac import SAC, Batch, SACConfig
from early.trajectory import Trajectory

UPDATES = 6
TOLERANCE = {"rtol": 1e-4, "atol": 5e-5}


def reference_policy(actor: torch.nn.Module, obs: torch.Tensor, layer_norm: bool = False):
    """The policy's mean and log-std written here with the actor's own layers, so the
    reference does not share early/sac_update.py's forward passes."""
    h = obs * actor.obs_scale
    for linear in (actor.body[0], actor.body[2]):
        h = linear(h)
        if layer_norm:
            h = F.layer_norm(h, h.shape[-1:])
        h = F.relu(h)
    log_std = -5.0 + 0.5 * (2.0 - -5.0) * (torch.tanh(actor.log_std(h)) + 1.0)
    return actor.mean(h), log_std


def reference_q(critic: torch.nn.Module, obs: torch.Tensor, action: torch.Tensor):
    """Each of the twin critics as a plain MLP over its slice of the stacked weights."""
    x = torch.cat([obs, action], dim=-1) * critic.input_scale
    qs = []
    for k in range(2):
        h = x
        for i, (w, b) in enumerate(zip(critic.weights, critic.biases, strict=True)):
            h = h @ w[k] + b[k]
            if i < len(critic.weights) - 1:
                if critic.layer_norm:
                    h = F.layer_norm(h, h.shape[-1:])
                h = F.relu(h)
        qs.append(h.squeeze(-1))
    return qs


class ReferenceSAC:
    """Plain SAC on copies of a fast SAC's networks (same initial weights)."""

    def __init__(self, fast: SAC, config: SACConfig):
        self.config = config
        self.actor = copy.deepcopy(fast.actor)
        self.critic = copy.deepcopy(fast.critic)
        self.critic_target = copy.deepcopy(fast.critic_target)
        self.log_alpha = fast.log_alpha.detach().clone().requires_grad_(True)
        lr = config.learning_rate
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=lr, foreach=False)
        self.critic_opt = torch.optim.Adam(self.critic.parameters(), lr=lr, foreach=False)
        self.alpha_opt = torch.optim.Adam([self.log_alpha], lr=lr, foreach=False)
        self.target_entropy = -2.0

    def sample(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mean, log_std = reference_policy(self.actor, obs, self.config.actor_layer_norm)
        std = log_std.exp()
        pre_tanh = mean + std * torch.randn_like(mean)
        log_prob = torch.distributions.Normal(mean, std).log_prob(pre_tanh).sum(-1)
        log_prob = log_prob - (2 * (math.log(2) - pre_tanh - F.softplus(-2 * pre_tanh))).sum(-1)
        return torch.tanh(pre_tanh), log_prob

    def update(self, b: Batch) -> tuple[float, float, float, float]:
        c = self.config
        alpha = self.log_alpha.exp().item()
        with torch.no_grad():
            next_action, next_log_prob = self.sample(b.next_observations)
            q1_next, q2_next = reference_q(self.critic_target, b.next_observations, next_action)
            next_value = torch.min(q1_next, q2_next)
            if c.backup_entropy:
                next_value = next_value - alpha * next_log_prob
            target = c.reward_scale * b.rewards + c.gamma * (1 - b.terminated) * next_value
        q1, q2 = reference_q(self.critic, b.observations, b.actions)
        critic_loss = F.mse_loss(q1, target) + F.mse_loss(q2, target)
        self.critic_opt.zero_grad()
        critic_loss.backward()
        self.critic_opt.step()

        for p in self.critic.parameters():
            p.requires_grad = False
        action, log_prob = self.sample(b.observations)
        q1_pi, q2_pi = reference_q(self.critic, b.observations, action)
        min_pi = torch.min(q1_pi, q2_pi)
        actor_loss = (alpha * log_prob - min_pi).mean()
        if c.demo_bc > 0 and b.demo is not None:
            better = b.demo * (torch.min(q1, q2).detach() > min_pi.detach()).float()
            weight = c.demo_bc * min_pi.abs().mean().detach()
            actor_loss = (
                actor_loss + weight * (better * (action - b.actions).square().sum(-1)).mean()
            )
        if c.mean_action_q > 0:
            mean, _ = reference_policy(self.actor, b.observations, c.actor_layer_norm)
            q1_mean, q2_mean = reference_q(self.critic, b.observations, torch.tanh(mean))
            actor_loss = actor_loss - c.mean_action_q * torch.min(q1_mean, q2_mean).mean()
        self.actor_opt.zero_grad()
        actor_loss.backward()
        self.actor_opt.step()
        for p in self.critic.parameters():
            p.requires_grad = True

        if c.autotune_entropy:
            alpha_loss = -(self.log_alpha * (log_prob.detach() + self.target_entropy)).mean()
            self.alpha_opt.zero_grad()
            alpha_loss.backward()
            self.alpha_opt.step()

        with torch.no_grad():
            for p, p_target in zip(
                self.critic.parameters(), self.critic_target.parameters(), strict=True
            ):
                p_target.copy_(c.tau * p + (1 - c.tau) * p_target)
        return critic_loss.item(), actor_loss.item(), alpha, torch.stack([q1, q2]).mean().item()


def reference_sample(replay: DualReplay, batch_size: int, generator: torch.Generator) -> Batch:
    """Half agent, half demo, gathered one field at a time from plain per-field copies."""

    def fields(buffer, index):
        n = len(buffer)
        return [
            buffer.observations[:n].clone()[index],
            buffer.actions[:n].clone()[index],
            buffer.rewards[:n].clone()[index],
            buffer.next_observations[:n].clone()[index],
            buffer.terminated[:n].clone()[index],
            buffer.discounts[:n].clone()[index],
        ]

    from_demo = batch_size // 2
    agent_index = torch.randint(len(replay.agent), (batch_size - from_demo,), generator=generator)
    demo_index = torch.randint(len(replay.demo), (from_demo,), generator=generator)
    agent, demo = fields(replay.agent, agent_index), fields(replay.demo, demo_index)
    return Batch(*(torch.cat([a, d]) for a, d in zip(agent, demo, strict=True)))


def filled_replay(seed: int = 0, gamma: float = SACConfig.gamma) -> DualReplay:
    """Agent and demo rows whose discounts are ``gamma``'s, as the agent builds its replay."""
    rng = np.random.default_rng(seed)
    replay = DualReplay(4, 2, capacity=500, gamma=gamma)
    for _ in range(3):  # wraps the ring: 3 x 300 into 500
        n = 300
        obs = rng.uniform(0, 20, (n, 4)).astype(np.float32)
        done = rng.random(n) < 0.05
        replay.add_agent(
            obs, rng.uniform(-1, 1, (n, 2)), np.where(done, 1000.0, -1.0), obs + 0.3, done
        )
    for length in (40, 70):
        obs = rng.uniform(0, 20, (length + 1, 4)).astype(np.float32)
        rewards = np.r_[np.full(length - 1, -1.0), 1000.0].astype(np.float32)
        actions = rng.uniform(-1, 1, (length, 2)).astype(np.float32)
        replay.add_demo(Trajectory(obs, actions, rewards, True, False))
    return replay


def run_both(config: SACConfig, reference_config: SACConfig | None = None, batch_size: int = 64):
    """Losses and final parameters of the fast and the reference path, update by update."""
    torch.manual_seed(0)
    fast = SAC(4, 2, np.full(4, 20.0), config)
    reference = ReferenceSAC(fast, reference_config or config)
    replay = filled_replay(gamma=config.gamma)
    fast_gen, ref_gen = torch.Generator().manual_seed(1), torch.Generator().manual_seed(1)
    fast_losses, ref_losses = [], []
    for step in range(UPDATES):
        batch = replay.sample(batch_size, fast_gen)
        ref_batch = reference_sample(replay, batch_size, ref_gen)
        for got, want in zip(batch, ref_batch, strict=True):
            if got is not None:
                torch.testing.assert_close(got, want, rtol=0, atol=0)
        if max(config.demo_bc, reference.config.demo_bc) > 0:
            demo = (torch.arange(batch_size) >= batch_size - replay.demo_rows(batch_size)).float()
            batch, ref_batch = batch._replace(demo=demo), ref_batch._replace(demo=demo.clone())
        # The reference computes where the fast path does (SAC moves its batches itself).
        ref_batch = Batch(*(None if t is None else t.to(fast.device) for t in ref_batch))
        torch.manual_seed(100 + step)
        fast_losses.append(tuple(fast.update(batch)))
        torch.manual_seed(100 + step)
        ref_losses.append(reference.update(ref_batch))
    fast_params = [
        *fast.actor.parameters(),
        *fast.critic.parameters(),
        *fast.critic_target.parameters(),
        fast.log_alpha,
    ]
    ref_params = [
        *reference.actor.parameters(),
        *reference.critic.parameters(),
        *reference.critic_target.parameters(),
        reference.log_alpha,
    ]
    return fast_losses, ref_losses, fast_params, ref_params


def assert_same(fast_losses, ref_losses, fast_params, ref_params, tolerance=TOLERANCE) -> None:
    torch.testing.assert_close(
        torch.tensor(fast_losses, dtype=torch.float64),
        torch.tensor(ref_losses, dtype=torch.float64),
        **tolerance,
    )
    for got, want in zip(fast_params, ref_params, strict=True):
        torch.testing.assert_close(got.detach(), want.detach(), **tolerance)


# The settings the fast path is checked in, by test id.
CONFIGS = {
    "default": SACConfig(),
    "no-layer-norm": SACConfig(critic_layer_norm=False),
    "scaled-rewards": SACConfig(reward_scale=0.01, tau=0.05),
    "fixed-temperature": SACConfig(autotune_entropy=False, alpha=0.05),
    "no-entropy-backup": SACConfig(backup_entropy=False),
    "demo-bc": SACConfig(demo_bc=0.4),
    "actor-layer-norm": SACConfig(actor_layer_norm=True),
    "mean-action-q": SACConfig(mean_action_q=0.5),
    "compiled-mean-action-q": SACConfig(compile=True, mean_action_q=0.5),
    "compiled": SACConfig(compile=True),
    "compiled-no-entropy-backup": SACConfig(compile=True, backup_entropy=False),
    "compiled-demo-bc": SACConfig(compile=True, demo_bc=0.4),
    "compiled-no-layer-norm-fixed-temperature": SACConfig(
        compile=True, critic_layer_norm=False, autotune_entropy=False
    ),
}


def configs(*names: str) -> pytest.MarkDecorator:
    """Parametrize ``config`` over these of :data:`CONFIGS` (all if none named)."""
    names = names or tuple(CONFIGS)
    return pytest.mark.parametrize("config", [CONFIGS[n] for n in names], ids=names)


@configs()
def test_fast_update_matches_plain_reference(config: SACConfig):
    fast_losses, ref_losses, fast_params, ref_params = run_both(config)
    assert_same(fast_losses, ref_losses, fast_params, ref_params)
    # The updates moved the parameters: equality is not of two untouched networks.
    initial = SAC(4, 2, np.full(4, 20.0), config)
    assert not torch.allclose(fast_params[0], initial.actor.body[0].weight)


def test_compiled_update_with_a_normalised_policy_matches_plain_reference():
    """Compiled with the policy's layer norm, the update rounds differently enough that
    after six updates single weights whose Adam second moment is near zero differ by
    up to 6e-5 (one in 1e5 of them); everything else agrees as closely as above."""
    config = SACConfig(compile=True, actor_layer_norm=True)
    assert_same(*run_both(config), tolerance={"rtol": 2e-3, "atol": 1e-4})


NO_CUDA = "no CUDA device here (torch.cuda.is_available() is False): runs where there is one"


@pytest.mark.skipif(not torch.cuda.is_available(), reason=NO_CUDA)
@pytest.mark.parametrize(
    "config",
    [
        SACConfig(device="cuda"),
        SACConfig(device="cuda", demo_bc=0.4, critic_layer_norm=False),
        SACConfig(device="cuda", compile=True),
    ],
    ids=["cuda", "cuda-demo-bc-no-layer-norm", "cuda-compiled"],
)
def test_fast_update_on_cuda_matches_plain_reference(config: SACConfig):
    """The update on the GPU: every tensor it steps lives there, and it is still SAC."""
    fast_losses, ref_losses, fast_params, ref_params = run_both(config)
    assert all(p.device.type == "cuda" for p in fast_params)
    assert_same(fast_losses, ref_losses, fast_params, ref_params)


@pytest.mark.parametrize(
    "changed",
    [
        SACConfig(gamma=0.98),
        SACConfig(tau=0.02),
        SACConfig(learning_rate=3.3e-4),
        SACConfig(backup_entropy=False),
        # On raw coordinates these six updates do not tell the Q-filtered demo term
        # apart from none; on scaled ones they do.
        SACConfig(demo_bc=0.4, scale_inputs=True),
        SACConfig(actor_layer_norm=True),
        SACConfig(mean_action_q=0.5),
    ],
    ids=[
        "gamma",
        "tau",
        "learning-rate",
        "entropy-backup",
        "demo-bc",
        "actor-layer-norm",
        "mean-action-q",
    ],
)
def test_comparison_catches_a_different_update(changed: SACConfig):
    """The check is sharp enough to fail: a reference off in one setting is told apart."""
    base = SACConfig(scale_inputs=changed.scale_inputs)
    with pytest.raises(AssertionError):
        assert_same(*run_both(base, reference_config=changed))


@configs("default", "fixed-temperature", "compiled", "compiled-no-layer-norm-fixed-temperature")
def test_adam_counts_its_steps_as_torch_optim_does(config: SACConfig):
    """Compiled, the update's Adam steps are counted before the graph runs
    (``AdamStates.advance``), not inside it; the counts in the optimisers' state (and
    so in checkpoints) are still those of ``torch.optim.Adam``: one per update, and
    none for a fixed temperature, whose Adam never steps."""
    torch.manual_seed(0)
    sac = SAC(4, 2, np.full(4, 20.0), config)
    replay, generator = filled_replay(), torch.Generator().manual_seed(1)
    for _ in range(3):
        sac.update(replay.sample(64, generator))
    optimizers = {
        "actor": sac.actor_optimizer,
        "critic": sac.critic_optimizer,
        "alpha": sac.alpha_optimizer,
    }
    counts = {
        name: sorted({float(state["step"]) for state in optimizer.state.values()})
        for name, optimizer in optimizers.items()
    }
    alpha_steps = 3.0 if config.autotune_entropy else 0.0
    assert counts == {"actor": [3.0], "critic": [3.0], "alpha": [alpha_steps]}
