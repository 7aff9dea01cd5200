"""Soft Actor-Critic (Haarnoja et al. 2018), twin-Q form, in one readable file.

Read it top to bottom: the config, the two networks, then :meth:`SAC.update`,
which is the whole algorithm::

    sac = SAC(obs_dim=4, action_dim=2, obs_high=np.full(4, 20.0), config=SACConfig())
    action = sac.act(obs)                  # stochastic, for roll-outs
    losses = sac.update(replay.sample())   # one gradient step on a Batch
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F
from torch.optim.adam import adam as functional_adam

LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0


@dataclass
class SACConfig:
    """SAC hyper-parameters.

    Network sizes, learning rate, discount, batch and target rate are the reference
    code's; rewards are learned on their raw +-1000 scale with a tuned temperature,
    and the critics' hidden layers are layer-normalised. Without layer norm the
    critics over-estimated actions they had not seen and the policy collapsed again
    and again on nav-1 (docs/results.md, "Choosing the SAC settings").
    """

    hidden: int = 256
    learning_rate: float = 3e-4
    gamma: float = 0.99
    tau: float = 0.01  # soft target update rate
    batch_size: int = 128
    reward_scale: float = 1.0  # rewards are multiplied by this before learning (Haarnoja 2018)
    autotune_entropy: bool = True  # learn the temperature alpha towards target_entropy
    alpha: float = 0.2  # the fixed temperature, or the starting one when autotuned
    target_entropy: float | None = None  # None: -action_dim
    initial_std: float | None = None  # the untrained policy's std; None: exp(-1.5) = 0.22
    critic_layer_norm: bool = True  # layer norm in the critics' hidden layers
    # Bootstrap after n steps' rewards (early/n_step.py); 1 is textbook SAC. The replay
    # builds the n-step rows, so the update is the same either way. An n-step return of
    # off-policy steps is not corrected for the policy having changed, and the entropy
    # bonus of the steps in between is left out.
    n_step: int = 1
    # Compile the two losses and their gradients with torch.compile (inductor's C++
    # backend): fewer, fused kernels per update, the same numbers as eager (the noise
    # is drawn by eager's generator). It costs a compile of a minute or so at the first
    # update, so it pays on long runs (docs/performance.md).
    compile: bool = False


class Batch(NamedTuple):
    """A batch of transitions as float32 tensors; ``terminated`` is 1.0 where the episode ended."""

    observations: torch.Tensor  # (B, obs_dim)
    actions: torch.Tensor  # (B, action_dim)
    rewards: torch.Tensor  # (B,)
    next_observations: torch.Tensor  # (B, obs_dim)
    terminated: torch.Tensor  # (B,)
    # The factor of next_observations' value in the target: gamma, gamma^m for an m-step
    # return, 0 after a terminal step.
    discount: torch.Tensor  # (B,)


class Losses(NamedTuple):
    critic: float
    actor: float
    alpha: float
    mean_q: float


class Actor(nn.Module):
    """Squashed Gaussian policy: ``a = tanh(mean + std * eps)``, actions in ``[-1, 1]``."""

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        hidden: int,
        obs_high: np.ndarray,
        initial_std: float | None = None,
    ):
        super().__init__()
        # Observations are positions on the map; dividing by the map size keeps inputs in [0, 1].
        self.register_buffer("obs_scale", torch.as_tensor(1.0 / obs_high, dtype=torch.float32))
        self.body = nn.Sequential(
            nn.Linear(obs_dim, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU()
        )
        self.mean = nn.Linear(hidden, action_dim)
        self.log_std = nn.Linear(hidden, action_dim)
        if initial_std is not None:
            # Start the squashed log-std at log(initial_std): an exploring first policy
            # instead of one that barely moves (and so rarely meets a wall or the goal).
            target = (math.log(initial_std) - LOG_STD_MIN) / (0.5 * (LOG_STD_MAX - LOG_STD_MIN)) - 1
            with torch.no_grad():
                self.log_std.weight.mul_(0.01)
                self.log_std.bias.fill_(math.atanh(max(-0.999, min(0.999, target))))

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        h = self.body(obs * self.obs_scale)
        log_std = torch.tanh(self.log_std(h))
        log_std = LOG_STD_MIN + 0.5 * (LOG_STD_MAX - LOG_STD_MIN) * (log_std + 1.0)
        return self.mean(h), log_std

    def sample(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """A reparameterised action and its log-probability (tanh-corrected), shape ``(B,)``."""
        mean, log_std = self(obs)
        std = log_std.exp()
        noise = torch.randn_like(mean)
        pre_tanh = mean + std * noise
        action = torch.tanh(pre_tanh)
        log_prob = (-0.5 * noise.pow(2) - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)
        # log|d tanh(u)/du| = 2 (log 2 - u - softplus(-2u)), the numerically stable form.
        log_prob -= (2.0 * (math.log(2.0) - pre_tanh - F.softplus(-2.0 * pre_tanh))).sum(-1)
        return action, log_prob

    def deterministic(self, obs: torch.Tensor) -> torch.Tensor:
        """The evaluation action: tanh of the mean."""
        return torch.tanh(self(obs)[0])


class TwinQ(nn.Module):
    """Two Q-networks evaluated as one batched network: ``forward`` returns ``(2, B)``.

    Stacking the twins' weights and using batched matmuls does both critics in the
    cost of one set of kernel launches; the maths is that of two separate MLPs.
    """

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        hidden: int,
        obs_high: np.ndarray,
        layer_norm: bool = False,
    ):
        super().__init__()
        # Layer norm after each hidden layer bounds how far the critic can extrapolate
        # to actions it has not seen, which is where over-estimation starts.
        self.layer_norm = layer_norm
        scale = np.concatenate([1.0 / obs_high, np.ones(action_dim)])
        self.register_buffer("input_scale", torch.as_tensor(scale, dtype=torch.float32))
        sizes = [obs_dim + action_dim, hidden, hidden, 1]
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for fan_in, fan_out in itertools.pairwise(sizes):
            # The same initialisation as two separate nn.Linear layers.
            bound = 1.0 / math.sqrt(fan_in)
            self.weights.append(
                nn.Parameter(torch.empty(2, fan_in, fan_out).uniform_(-bound, bound))
            )
            self.biases.append(nn.Parameter(torch.empty(2, 1, fan_out).uniform_(-bound, bound)))

    def forward(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        h = (torch.cat([obs, action], dim=-1) * self.input_scale).expand(2, -1, -1)
        last = len(self.weights) - 1
        for i, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            h = torch.baddbmm(b, h, w)
            if i < last:
                if self.layer_norm:
                    h = F.layer_norm(h, h.shape[-1:])
                h = F.relu(h)
        return h.squeeze(-1)

    def min_q(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """``min(Q1, Q2)``, the value SAC trusts, shape ``(B,)``."""
        return self(obs, action).min(dim=0).values


def build_networks(
    obs_dim: int, action_dim: int, obs_high: np.ndarray, config: SACConfig
) -> tuple[Actor, TwinQ]:
    """The policy and twin critics a config describes (for the learner and for actors' copies)."""
    obs_high = np.asarray(obs_high, dtype=np.float64)
    actor = Actor(obs_dim, action_dim, config.hidden, obs_high, config.initial_std)
    critic = TwinQ(obs_dim, action_dim, config.hidden, obs_high, config.critic_layer_norm)
    return actor, critic


def _init_adam_state(optimizer: torch.optim.Adam) -> None:
    """Create Adam's per-parameter state now, as its first ``step()`` would.

    :func:`_adam_step` uses it in place, and ``state_dict()`` has the usual layout.
    """
    for group in optimizer.param_groups:
        for p in group["params"]:
            optimizer.state[p] = {
                "step": torch.tensor(0.0),
                "exp_avg": torch.zeros_like(p, memory_format=torch.preserve_format),
                "exp_avg_sq": torch.zeros_like(p, memory_format=torch.preserve_format),
            }


def _adam_step(optimizer: torch.optim.Adam, grads: Sequence[torch.Tensor]) -> None:
    """``optimizer.step()`` with these gradients, as one fused kernel.

    The maths of ``torch.optim.Adam`` through its functional form: the optimiser's
    own hyper-parameters and state, without ``step()``'s per-call bookkeeping, which
    on small networks costs more than the arithmetic.
    """
    (group,) = optimizer.param_groups
    params = group["params"]
    if not all(optimizer.state[p] for p in params):
        # A state dict saved before the first step (e.g. by an older version) has none.
        _init_adam_state(optimizer)
    states = [optimizer.state[p] for p in params]
    functional_adam(
        params,
        list(grads),
        [s["exp_avg"] for s in states],
        [s["exp_avg_sq"] for s in states],
        [],
        [s["step"] for s in states],
        fused=True,
        amsgrad=False,
        beta1=group["betas"][0],
        beta2=group["betas"][1],
        lr=group["lr"],
        weight_decay=group["weight_decay"],
        eps=group["eps"],
        maximize=False,
    )


def _compiled(*functions: Callable) -> list[Callable]:
    """``torch.compile`` of each function, drawing random numbers as eager torch does.

    Inductor would otherwise generate its own (different) noise, so a compiled run
    would not repeat an eager run of the same seed; with eager's generator the two
    give the same losses to float tolerance (tests/test_fast_path.py).
    """
    import torch._inductor.config

    torch._inductor.config.fallback_random = True
    return [torch.compile(function) for function in functions]


class SAC:
    """The SAC agent: actor, twin critics, their target and the temperature."""

    def __init__(self, obs_dim: int, action_dim: int, obs_high: np.ndarray, config: SACConfig):
        self.config = config
        self.actor, self.critic = build_networks(obs_dim, action_dim, obs_high, config)
        _, self.critic_target = build_networks(obs_dim, action_dim, obs_high, config)
        self.critic_target.load_state_dict(self.critic.state_dict())
        self.critic_target.requires_grad_(False)
        self.target_entropy = (
            -float(action_dim) if config.target_entropy is None else config.target_entropy
        )
        self.log_alpha = torch.tensor(math.log(config.alpha), requires_grad=config.autotune_entropy)
        lr = config.learning_rate
        # fused=True: one kernel per step for all of an optimiser's tensors (CPU fused Adam).
        self.actor_optimizer = torch.optim.Adam(self.actor.parameters(), lr=lr, fused=True)
        self.critic_optimizer = torch.optim.Adam(self.critic.parameters(), lr=lr, fused=True)
        self.alpha_optimizer = torch.optim.Adam([self.log_alpha], lr=lr, fused=True)
        for optimizer in (self.actor_optimizer, self.critic_optimizer, self.alpha_optimizer):
            _init_adam_state(optimizer)
        self._critic_params = list(self.critic.parameters())
        self._target_params = list(self.critic_target.parameters())
        self._actor_params = list(self.actor.parameters())
        self._critic_loss, self._actor_loss = self.critic_loss, self.actor_loss
        if config.compile:
            self._critic_loss, self._actor_loss = _compiled(self.critic_loss, self.actor_loss)
        self.updates = 0

    @property
    def alpha(self) -> torch.Tensor:
        return self.log_alpha.detach().exp()

    def update(self, batch: Batch) -> Losses:
        """One gradient step on the critics, the actor and (if tuned) the temperature.

        The maths is textbook SAC (tests/test_fast_path.py checks it against a plain
        version with ``loss.backward()`` and ``optimizer.step()``); the speed comes from
        taking gradients with ``torch.autograd.grad`` (only the ones needed, no
        ``.grad`` to zero) and stepping Adam with one fused kernel per network.
        """
        alpha = self.alpha

        # Critic: regress both Qs on the soft Bellman target of the slow target critics.
        critic_loss, mean_q = self._critic_loss(batch, alpha)
        critic_grads = torch.autograd.grad(critic_loss, self._critic_params)
        _adam_step(self.critic_optimizer, critic_grads)

        # Actor: maximise min-Q minus alpha * log-prob. Only the actor's gradients are
        # asked for, so the critics' weights get none and need no freezing.
        actor_loss, log_prob = self._actor_loss(batch, alpha)
        actor_grads = torch.autograd.grad(actor_loss, self._actor_params)
        _adam_step(self.actor_optimizer, actor_grads)

        # Temperature: move the policy's entropy towards the target entropy. The loss
        # -mean(log_alpha * (log_prob + H)) has the gradient -mean(log_prob + H).
        if self.config.autotune_entropy:
            alpha_grad = (log_prob + self.target_entropy).mean().neg()
            _adam_step(self.alpha_optimizer, (alpha_grad,))

        # Targets trail the critics slowly: theta_target <- tau theta + (1 - tau) theta_target.
        with torch.no_grad():
            torch._foreach_lerp_(self._target_params, self._critic_params, self.config.tau)
        self.updates += 1
        # One read of the four scalars instead of four.
        critic, actor, alpha_value, mean_q = torch.stack(
            [critic_loss.detach(), actor_loss.detach(), alpha, mean_q]
        ).tolist()
        return Losses(critic=critic, actor=actor, alpha=alpha_value, mean_q=mean_q)

    def critic_loss(self, batch: Batch, alpha: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Both critics' squared error on the soft Bellman target, and their mean Q.

        The target comes from the slow target critics and the current policy at the
        next observation; ``batch.discount`` is 0 after a terminal step.
        """
        with torch.no_grad():
            next_action, next_log_prob = self.actor.sample(batch.next_observations)
            next_q = self.critic_target.min_q(batch.next_observations, next_action)
            soft_next_value = next_q - alpha * next_log_prob
            rewards = self.config.reward_scale * batch.rewards
            target = rewards + batch.discount * soft_next_value
        q = self.critic(batch.observations, batch.actions)
        # The mean squared error of each critic, summed over the two.
        loss = (q - target).square().mean(dim=1).sum()
        return loss, q.detach().mean()

    def actor_loss(self, batch: Batch, alpha: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``mean(alpha * log_prob - min Q)`` of fresh actions, and their log-probabilities."""
        action, log_prob = self.actor.sample(batch.observations)
        loss = (alpha * log_prob - self.critic.min_q(batch.observations, action)).mean()
        return loss, log_prob.detach()

    @torch.no_grad()
    def act(self, obs: np.ndarray, deterministic: bool = False) -> np.ndarray:
        """Actions for a batch (or one) of observations, as float32 numpy."""
        obs_t = torch.as_tensor(np.asarray(obs, dtype=np.float32))
        single = obs_t.ndim == 1
        if single:
            obs_t = obs_t[None]
        action = self.actor.deterministic(obs_t) if deterministic else self.actor.sample(obs_t)[0]
        action = action.numpy()
        return action[0] if single else action

    def state_dict(self) -> dict:
        """Everything needed to resume or to evaluate (networks, optimisers, temperature)."""
        return {
            "actor": self.actor.state_dict(),
            "critic": self.critic.state_dict(),
            "critic_target": self.critic_target.state_dict(),
            "actor_optimizer": self.actor_optimizer.state_dict(),
            "critic_optimizer": self.critic_optimizer.state_dict(),
            "alpha_optimizer": self.alpha_optimizer.state_dict(),
            "log_alpha": self.log_alpha.detach().clone(),
            "updates": self.updates,
        }

    def load_state_dict(self, state: dict) -> None:
        self.actor.load_state_dict(state["actor"])
        self.critic.load_state_dict(state["critic"])
        self.critic_target.load_state_dict(state["critic_target"])
        self.actor_optimizer.load_state_dict(state["actor_optimizer"])
        self.critic_optimizer.load_state_dict(state["critic_optimizer"])
        self.alpha_optimizer.load_state_dict(state["alpha_optimizer"])
        with torch.no_grad():
            self.log_alpha.copy_(state["log_alpha"])
        self.updates = int(state["updates"])
