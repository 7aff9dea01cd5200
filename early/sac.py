"""Soft Actor-Critic (Haarnoja et al. 2018), twin-Q form, in one readable file.

Read it top to bottom: the two networks, then :meth:`SAC.update`, which is the
whole algorithm; its settings, :class:`SACConfig`, live with the run's others in
:mod:`early.config`::

    sac = SAC(obs_dim=4, action_dim=2, obs_high=np.full(4, 20.0), config=SACConfig())
    action = sac.act(obs)                  # stochastic, for roll-outs
    losses = sac.update(replay.sample())   # one gradient step on a Batch
    losses, action = sac.update_and_act(replay.sample(), obs)  # a roll-out's step: both
"""

from __future__ import annotations

import copy
import dataclasses
import itertools
import math
from collections.abc import Callable
from typing import Any, NamedTuple

import numpy as np
import torch
from torch import nn

from early.config import SACConfig
from early.sac_update import (
    LOG_STD_HALF_RANGE,
    LOG_STD_MIN,
    ActorParams,
    AdamSettings,
    AdamState,
    AdamStates,
    Batch,
    CriticParams,
    UpdateInputs,
    UpdateSettings,
    actor_forward,
    actor_heads,
    check_order,
    critic_forward,
    draw_action,
    log_std_of,
    sac_update,
    sac_update_and_draw,
)
from early.torch_setup import resolve_device
from early.trajectory import Trajectory
from early.uncertainty import td_errors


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
        layer_norm: bool = False,
    ):
        super().__init__()
        self.layer_norm = layer_norm  # normalise each hidden layer before its ReLU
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
            target = (math.log(initial_std) - LOG_STD_MIN) / LOG_STD_HALF_RANGE - 1
            with torch.no_grad():
                self.log_std.weight.mul_(0.01)
                self.log_std.bias.fill_(math.atanh(max(-0.999, min(0.999, target))))

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The mean and log-std of the action before tanh (:func:`early.sac_update.actor_heads`)."""
        heads = actor_heads(ActorParams.of(self), self.obs_scale, obs, self.layer_norm)
        return heads.mean, log_std_of(heads.squashed_log_std)

    def sample(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """A reparameterised action and its log-probability (tanh-corrected), shape ``(B,)``.

        The maths is :func:`early.sac_update.actor_forward`, which the update uses too.
        """
        drawn = actor_forward(ActorParams.of(self), self.obs_scale, obs, self.layer_norm)
        return drawn.action, drawn.log_prob

    def draw(self, obs: torch.Tensor) -> torch.Tensor:
        """The action :meth:`sample` gives for the same noise, without its log-probability.

        What acting needs: a roll-out draws one action per env step, and the
        log-probability was about a third of that draw's time (docs/performance.md).
        """
        return draw_action(ActorParams.of(self), self.obs_scale, obs, self.layer_norm).action

    def deterministic(self, obs: torch.Tensor) -> torch.Tensor:
        """The evaluation action: tanh of the mean."""
        heads = actor_heads(ActorParams.of(self), self.obs_scale, obs, self.layer_norm)
        return torch.tanh(heads.mean)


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
        """Both critics' values, ``(2, B)`` (:func:`early.sac_update.critic_forward`)."""
        params = CriticParams.of(self)
        return critic_forward(params, self.input_scale, self.layer_norm, obs, action).q

    def min_q(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """``min(Q1, Q2)``, the value SAC trusts, shape ``(B,)``."""
        return self(obs, action).min(dim=0).values


def build_networks(
    obs_dim: int, action_dim: int, obs_high: np.ndarray, config: SACConfig
) -> tuple[Actor, TwinQ]:
    """The policy and twin critics a config describes (for the learner and for actors' copies)."""
    obs_high = np.asarray(obs_high, dtype=np.float64)
    if not config.scale_inputs:
        obs_high = np.ones_like(obs_high)
    actor = Actor(
        obs_dim, action_dim, config.hidden, obs_high, config.initial_std, config.actor_layer_norm
    )
    critic = TwinQ(obs_dim, action_dim, config.hidden, obs_high, config.critic_layer_norm)
    return actor, critic


def _init_adam_state(optimizer: torch.optim.Adam) -> None:
    """Create Adam's per-parameter state now, as its first ``step()`` would.

    The update steps it in place (:func:`early.sac_update.adam_step`), and
    ``state_dict()`` has the usual layout. Each step counter sits on its parameter's
    device, as the fused kernel wants it (a loaded state brings them on the CPU).
    """
    for group in optimizer.param_groups:
        for p in group["params"]:
            state = optimizer.state[p]
            if not state:
                optimizer.state[p] = {
                    "step": torch.tensor(0.0, device=p.device),
                    "exp_avg": torch.zeros_like(p, memory_format=torch.preserve_format),
                    "exp_avg_sq": torch.zeros_like(p, memory_format=torch.preserve_format),
                }
            elif state["step"].device != p.device:
                state["step"] = state["step"].to(p.device)


def on_cpu(state: Any) -> Any:
    """``state`` (tensors in dicts and lists) with every tensor on the CPU, so that a
    checkpoint of a run on a GPU loads anywhere."""
    if isinstance(state, torch.Tensor):
        return state.cpu()
    if isinstance(state, dict):
        return {key: on_cpu(value) for key, value in state.items()}
    if isinstance(state, list | tuple):
        return type(state)(on_cpu(value) for value in state)
    return state


def _compiled(update: Callable) -> Callable:
    """``torch.compile`` of the update, drawing random numbers as eager torch does.

    Inductor would otherwise generate its own (different) noise, so a compiled run
    would not repeat an eager run of the same seed; with eager's generator the two
    give the same losses to float tolerance (tests/test_fast_path.py). The C++
    wrapper calls the fused loops and the matmuls without a Python line between them.
    """
    return torch.compile(update, options={"fallback_random": True, "cpp_wrapper": True})


@torch.no_grad()
def policy_actions(actor: nn.Module, obs: np.ndarray, deterministic: bool) -> np.ndarray:
    """A policy's actions (its ``deterministic`` or ``draw``) for one observation or a batch,
    as float32 numpy: how every SAC-style learner acts."""
    device = next(actor.parameters()).device
    obs_t = torch.as_tensor(np.asarray(obs, dtype=np.float32), device=device)
    single = obs_t.ndim == 1
    if single:
        obs_t = obs_t[None]
    action = actor.deterministic(obs_t) if deterministic else actor.draw(obs_t)
    action = action.cpu().numpy()
    return action[0] if single else action


class SAC:
    """The SAC agent: actor, twin critics, their target and the temperature.

    Everything lives on ``config.device`` (:func:`early.torch_setup.resolve_device`);
    batches and observations come from the CPU and actions go back to it.
    """

    def __init__(self, obs_dim: int, action_dim: int, obs_high: np.ndarray, config: SACConfig):
        self.config = config
        self.device = resolve_device(config.device)
        # Built on the CPU and then moved: the same initial weights on every device.
        self.actor, self.critic = build_networks(obs_dim, action_dim, obs_high, config)
        _, self.critic_target = build_networks(obs_dim, action_dim, obs_high, config)
        self.critic_target.load_state_dict(self.critic.state_dict())
        self.critic_target.requires_grad_(False)
        for network in (self.actor, self.critic, self.critic_target):
            network.to(self.device)
        self.target_entropy = (
            -float(action_dim) if config.target_entropy is None else config.target_entropy
        )
        self.log_alpha = torch.tensor(
            math.log(config.alpha), requires_grad=config.autotune_entropy, device=self.device
        )
        lr = config.learning_rate
        # The optimisers hold Adam's settings and state (and so the checkpoints'); the
        # update steps them itself (early/sac_update.py, adam_step).
        self.actor_optimizer = torch.optim.Adam(self.actor.parameters(), lr=lr)
        self.critic_optimizer = torch.optim.Adam(self.critic.parameters(), lr=lr)
        self.alpha_optimizer = torch.optim.Adam([self.log_alpha], lr=lr)
        # Each compiles at its first call: the inline loop uses only the second, a learner
        # service only the first.
        self._update = _compiled(sac_update) if config.compile else sac_update
        self._update_and_draw = (
            _compiled(sac_update_and_draw) if config.compile else sac_update_and_draw
        )
        self._bind_update()
        self.updates = 0
        # The evaluated policy when config.policy_average is on (see SACConfig).
        self.averaged_actor: Actor | None = None
        if config.policy_average > 0:
            self.averaged_actor = copy.deepcopy(self.actor).requires_grad_(False)

    def _bind_update(self) -> None:
        """Gather the tensors the update steps in place (again after a state load, which
        replaces the optimisers' state tensors)."""
        for optimizer in (self.actor_optimizer, self.critic_optimizer, self.alpha_optimizer):
            _init_adam_state(optimizer)  # a state saved before the first step has none
        adam = AdamSettings.of(self.critic_optimizer)
        if any(AdamSettings.of(o) != adam for o in (self.actor_optimizer, self.alpha_optimizer)):
            raise ValueError("the actor's, critics' and temperature's Adam must share settings")
        self._settings = UpdateSettings(
            reward_scale=self.config.reward_scale,
            tau=self.config.tau,
            target_entropy=self.target_entropy,
            autotune_entropy=self.config.autotune_entropy,
            layer_norm=self.critic.layer_norm,
            backup_entropy=self.config.backup_entropy,
            demo_bc=self.config.demo_bc,
            actor_layer_norm=self.actor.layer_norm,
            mean_action_q=self.config.mean_action_q,
            adam=adam,
        )
        self._actor_params = ActorParams.of(self.actor)
        self._critic_params = CriticParams.of(self.critic)
        self._target_params = CriticParams.of(self.critic_target)
        # Adam steps the gradients in the tuples' order: it must be the optimisers'.
        check_order(self._actor_params, self.actor_optimizer)
        check_order(self._critic_params, self.critic_optimizer)
        self._adam_states = AdamStates(
            actor=AdamState.of(self.actor_optimizer),
            critic=AdamState.of(self.critic_optimizer),
            alpha=AdamState.of(self.alpha_optimizer),
        )

    @property
    def alpha(self) -> torch.Tensor:
        return self.log_alpha.detach().exp()

    def _begin_update(self, batch: Batch) -> UpdateInputs:
        """What :func:`early.sac_update.sac_update` takes for one batch. Compiled, this
        also counts the update's Adam steps (eagerly the update's Adam counts them)."""
        states = self._adam_states
        corrections = states.advance(self._settings) if self.config.compile else None
        if self.device.type != "cpu":
            batch = Batch(*(None if t is None else t.to(self.device) for t in batch))
        return UpdateInputs(
            self._settings,
            self._actor_params,
            self.actor.obs_scale,
            self._critic_params,
            self._target_params,
            self.critic.input_scale,
            self.log_alpha,
            states,
            corrections,
            batch,
        )

    def _finish_update(self, values: torch.Tensor) -> Losses:
        self.updates += 1
        if self.averaged_actor is not None:
            torch._foreach_lerp_(
                list(self.averaged_actor.parameters()),
                list(self.actor.parameters()),
                self.config.policy_average,
            )
        # One read of the four scalars instead of four.
        critic, actor, alpha, mean_q = values.tolist()
        return Losses(critic=critic, actor=actor, alpha=alpha, mean_q=mean_q)

    @torch.no_grad()
    def update(self, batch: Batch) -> Losses:
        """One gradient step on the critics, the actor and (if tuned) the temperature.

        The maths is textbook SAC, written out with its gradients in
        :func:`early.sac_update.sac_update` (tests/test_fast_path.py checks it against
        a plain version with ``loss.backward()`` and ``optimizer.step()``).
        """
        return self._finish_update(self._update(*self._begin_update(batch)))

    @torch.no_grad()
    def update_and_act(self, batch: Batch, obs: np.ndarray) -> tuple[Losses, np.ndarray]:
        """:meth:`update`, then :meth:`act` at one observation with the updated policy.

        The same losses and action as the two calls (bit for bit eagerly); compiled,
        one call does both (:func:`early.sac_update.sac_update_and_draw`), which saves
        most of what the action costs right after an update (docs/performance.md).
        """
        obs_t = torch.as_tensor(np.asarray(obs, dtype=np.float32), device=self.device)
        if obs_t.ndim != 1:
            raise ValueError(f"update_and_act acts at one observation, got shape {obs_t.shape}")
        values, action = self._update_and_draw(self._begin_update(batch), obs_t)
        return self._finish_update(values), action.cpu().numpy()

    def act(self, obs: np.ndarray, deterministic: bool = False) -> np.ndarray:
        """Actions for a batch (or one) of observations, as float32 numpy."""
        return policy_actions(self.actor, obs, deterministic)

    def act_evaluated(self, obs: np.ndarray, deterministic: bool = False) -> np.ndarray:
        """:meth:`act` with the policy the run evaluates and saves: the averaged actor
        when ``config.policy_average`` is on, else the actor itself."""
        actor = self.actor if self.averaged_actor is None else self.averaged_actor
        return policy_actions(actor, obs, deterministic)

    def can_update(self, agent_steps: int, demo_steps: int, batch_size: int) -> bool:
        """Whether to update on buffers of this many agent and demo transitions: once the
        agent's alone holds a batch (:meth:`early.replay.DualReplay.ready`)."""
        return agent_steps >= batch_size

    def td_errors(self, trajectory: Trajectory) -> np.ndarray:
        """Each step's TD error under the current twin critics, on the scale they learn
        (:func:`early.uncertainty.td_errors`)."""
        config = self.config
        return td_errors(trajectory, self.critic, self.actor, config.gamma, config.reward_scale)

    def checkpoint(self) -> dict[str, Any]:
        """What ``policy.pt`` holds of SAC: its state and the config that shapes it."""
        return {"sac": self.state_dict(), "sac_config": dataclasses.asdict(self.config)}

    def state_dict(self) -> dict:
        """Everything needed to resume or to evaluate (networks, optimisers, temperature),
        on the CPU whatever the device."""
        return on_cpu(
            {
                "actor": self.actor.state_dict(),
                "critic": self.critic.state_dict(),
                "critic_target": self.critic_target.state_dict(),
                "actor_optimizer": self.actor_optimizer.state_dict(),
                "critic_optimizer": self.critic_optimizer.state_dict(),
                "alpha_optimizer": self.alpha_optimizer.state_dict(),
                "log_alpha": self.log_alpha.detach().clone(),
                "updates": self.updates,
                **(
                    {}
                    if self.averaged_actor is None
                    else {"averaged_actor": self.averaged_actor.state_dict()}
                ),
            }
        )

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
        if self.averaged_actor is not None:
            self.averaged_actor.load_state_dict(state.get("averaged_actor", state["actor"]))
        self._bind_update()
