"""One SAC update written out as tensor maths: forward passes, their gradients, Adam.

:meth:`early.sac.SAC.update` calls :func:`sac_update`. Autograd would record about
850 ops per update on these small networks and replay them backwards; here each
backward pass is the few matmuls and elementwise ops it needs, written next to its
forward pass, and nothing is recorded. The same function runs eagerly, or whole
under ``torch.compile``, where inductor fuses everything between the matmuls (layer
norms, ReLUs, the policy's squashing, Adam, the target update) into a few loops::

    values = sac_update(settings, ActorParams.of(actor), actor.obs_scale,
                        CriticParams.of(critic), CriticParams.of(critic_target),
                        critic.input_scale, log_alpha, adam_states, None, batch)
    critic_loss, actor_loss, alpha, mean_q = values.tolist()

``tests/test_fast_path.py`` checks it against textbook SAC written with
``loss.backward()`` and ``torch.optim.Adam``: the same losses and parameters to
float tolerance, so the hand-written gradients are the gradients.

Shapes: B is the batch, H the hidden width, the twin critics are stacked on a
leading axis of 2 (:class:`early.sac.TwinQ`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import torch
from torch import nn
from torch.nn import functional as F

LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0
LOG_STD_HALF_RANGE = 0.5 * (LOG_STD_MAX - LOG_STD_MIN)
_LOG_2 = math.log(2.0)
_HALF_LOG_2PI = 0.5 * math.log(2 * math.pi)
_LAYER_NORM_EPS = 1e-5  # F.layer_norm's default

_relu_backward = torch.ops.aten.threshold_backward
_layer_norm_backward = torch.ops.aten.native_layer_norm_backward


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
    # 1.0 on rows drawn from the demo buffer; only set where an update uses it (demo_bc).
    demo: torch.Tensor | None = None  # (B,)


# --- Matmuls ------------------------------------------------------------------------

# Products over an inner size this small (the first layers' few inputs, the policy's
# two action gradients) cost MKL's call overhead, 15-50 us each, not their arithmetic.
_SMALL_INNER = 8


def _matmul(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``a @ b`` for 2-D or batched 3-D operands.

    Compiled, a product over an inner size of at most ``_SMALL_INNER`` is written as a
    broadcast product summed over that axis, which inductor fuses into the loop of the
    elementwise work around it (the layer norm after a first layer). Few rows or
    columns with a long inner axis stay matmuls: summed that way they are slower.
    Eagerly the broadcast would be materialised, so every product stays a matmul.
    """
    if torch.compiler.is_compiling() and a.shape[-1] <= _SMALL_INNER:
        return (a.unsqueeze(-1) * b.unsqueeze(-3)).sum(-2)
    return a @ b


def _affine(bias: torch.Tensor, x: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """``bias + x @ weight``: one addmm (baddbmm) eagerly. Compiled, the bias is added
    in the loop that follows (a ReLU, a layer norm) instead of being copied into the
    matmul's output before it."""
    if torch.compiler.is_compiling():
        return _matmul(x, weight) + bias
    return torch.addmm(bias, x, weight) if x.dim() == 2 else torch.baddbmm(bias, x, weight)


Stats = tuple[torch.Tensor, torch.Tensor] | None  # a layer norm's mean and 1/std per row


def _normed(x: torch.Tensor, layer_norm: bool) -> tuple[torch.Tensor, Stats]:
    if not layer_norm:
        return x, None
    out, mean, rstd = torch.native_layer_norm(x, x.shape[-1:], None, None, _LAYER_NORM_EPS)
    return out, (mean, rstd)


def _normed_backward(grad: torch.Tensor, x: torch.Tensor, stats: Stats) -> torch.Tensor:
    if stats is None:
        return grad
    mean, rstd = stats
    return _layer_norm_backward(
        grad, x, x.shape[-1:], mean, rstd, None, None, [True, False, False]
    )[0]


# --- The policy ---------------------------------------------------------------------


class ActorParams(NamedTuple):
    """The policy's tensors in ``Actor.parameters()`` order (nn.Linear's (out, in) weights)."""

    w1: torch.Tensor
    b1: torch.Tensor
    w2: torch.Tensor
    b2: torch.Tensor
    w_mean: torch.Tensor
    b_mean: torch.Tensor
    w_log_std: torch.Tensor
    b_log_std: torch.Tensor

    @classmethod
    def of(cls, actor: nn.Module) -> ActorParams:
        """The tensors of an :class:`early.sac.Actor`."""
        body, mean, log_std = actor.body, actor.mean, actor.log_std
        return cls(
            body[0].weight,
            body[0].bias,
            body[2].weight,
            body[2].bias,
            mean.weight,
            mean.bias,
            log_std.weight,
            log_std.bias,
        )


class ActorNorms(NamedTuple):
    """The policy's hidden layers before layer norm, and each norm's mean and 1/std per row."""

    pre_norm1: torch.Tensor  # (B, H)
    mean1: torch.Tensor  # (B, 1)
    rstd1: torch.Tensor  # (B, 1)
    pre_norm2: torch.Tensor
    mean2: torch.Tensor
    rstd2: torch.Tensor


class ActorHeads(NamedTuple):
    """The policy's two heads on a batch of observations, and the activations below them."""

    inputs: torch.Tensor  # (B, obs_dim), scaled observations
    h1: torch.Tensor  # (B, H), after ReLU
    h2: torch.Tensor  # (B, H), after ReLU
    mean: torch.Tensor  # (B, A)
    squashed_log_std: torch.Tensor  # (B, A), tanh of the log-std head
    norms: ActorNorms | None  # None without layer norm


def actor_heads(
    p: ActorParams, obs_scale: torch.Tensor, obs: torch.Tensor, layer_norm: bool = False
) -> ActorHeads:
    """``Actor.forward`` before the log-std's affine map, keeping its activations.

    With ``layer_norm`` each hidden layer is normalised (no affine) before its ReLU,
    as the critics' are."""
    inputs = obs * obs_scale
    pre_norm1 = _affine(p.b1, inputs, p.w1.t())
    normed1, stats1 = _normed(pre_norm1, layer_norm)
    h1 = torch.relu(normed1)
    pre_norm2 = _affine(p.b2, h1, p.w2.t())
    normed2, stats2 = _normed(pre_norm2, layer_norm)
    h2 = torch.relu(normed2)
    mean = _affine(p.b_mean, h2, p.w_mean.t())
    squashed = torch.tanh(_affine(p.b_log_std, h2, p.w_log_std.t()))
    norms = None
    if stats1 is not None and stats2 is not None:
        norms = ActorNorms(pre_norm1, *stats1, pre_norm2, *stats2)
    return ActorHeads(inputs, h1, h2, mean, squashed, norms)


def log_std_of(squashed_log_std: torch.Tensor) -> torch.Tensor:
    """The log-std head's tanh, mapped onto ``[LOG_STD_MIN, LOG_STD_MAX]``."""
    return LOG_STD_MIN + LOG_STD_HALF_RANGE * (squashed_log_std + 1.0)


class ActorPass(NamedTuple):
    """A reparameterised action, its log-probability, and what its gradient needs."""

    action: torch.Tensor  # (B, A), tanh(pre_tanh)
    log_prob: torch.Tensor  # (B,)
    inputs: torch.Tensor  # (B, obs_dim), scaled observations
    h1: torch.Tensor  # (B, H), after ReLU
    h2: torch.Tensor  # (B, H), after ReLU
    squashed_log_std: torch.Tensor  # (B, A), tanh of the log-std head
    std: torch.Tensor  # (B, A)
    noise: torch.Tensor  # (B, A)
    mean: torch.Tensor  # (B, A), before tanh
    norms: ActorNorms | None

    def split(self, rows: int) -> tuple[ActorPass, ActorPass]:
        """The pass over the first ``rows`` observations, and over the rest."""
        tensors, norms = self[:-1], self.norms
        head = None if norms is None else ActorNorms(*(t[:rows] for t in norms))
        tail = None if norms is None else ActorNorms(*(t[rows:] for t in norms))
        return (
            ActorPass(*(t[:rows] for t in tensors), head),
            ActorPass(*(t[rows:] for t in tensors), tail),
        )


class ActorDraw(NamedTuple):
    """A reparameterised action, ``tanh(mean + std * noise)``, and the values it came from."""

    heads: ActorHeads
    log_std: torch.Tensor  # (B, A)
    std: torch.Tensor  # (B, A)
    noise: torch.Tensor  # (B, A), standard normal
    pre_tanh: torch.Tensor  # (B, A)
    action: torch.Tensor  # (B, A)


def draw_action(
    p: ActorParams, obs_scale: torch.Tensor, obs: torch.Tensor, layer_norm: bool = False
) -> ActorDraw:
    """``Actor.draw``: a sampled action, without its log-probability. Acting needs no
    more, and this is the first half of :func:`actor_forward`, so the two draw the
    same action from the same noise."""
    heads = actor_heads(p, obs_scale, obs, layer_norm)
    log_std = log_std_of(heads.squashed_log_std)
    std = log_std.exp()
    noise = torch.randn_like(heads.mean)
    pre_tanh = heads.mean + std * noise
    return ActorDraw(heads, log_std, std, noise, pre_tanh, torch.tanh(pre_tanh))


def actor_forward(
    p: ActorParams, obs_scale: torch.Tensor, obs: torch.Tensor, layer_norm: bool = False
) -> ActorPass:
    """``Actor.sample``: a reparameterised action and its log-probability, keeping what
    :func:`actor_backward` needs."""
    heads, log_std, std, noise, pre_tanh, action = draw_action(p, obs_scale, obs, layer_norm)
    log_prob = (-0.5 * noise.square() - log_std - _HALF_LOG_2PI).sum(-1)
    # log|d tanh(u)/du| = 2 (log 2 - u - softplus(-2u)), the numerically stable form.
    log_prob = log_prob - (2.0 * (_LOG_2 - pre_tanh - F.softplus(-2.0 * pre_tanh))).sum(-1)
    return ActorPass(
        action,
        log_prob,
        heads.inputs,
        heads.h1,
        heads.h2,
        heads.squashed_log_std,
        std,
        noise,
        heads.mean,
        heads.norms,
    )


def actor_backward(
    p: ActorParams,
    saved: ActorPass,
    d_action: torch.Tensor,
    d_log_prob: torch.Tensor,
    d_mean: torch.Tensor | None = None,
) -> ActorParams:
    """Gradients of a loss w.r.t. the policy's tensors, given its gradient w.r.t. the action
    (``(B, A)``) and w.r.t. each log-probability (one value, the same for every row), and
    optionally w.r.t. the mean before tanh through terms other than the action.

    With ``u = mean + std * noise`` and ``a = tanh(u)``: ``d log_prob / du = 2a`` (the
    tanh correction's derivative) and ``d log_prob / d log_std = -1`` at fixed noise.
    """
    a = saved.action
    d_pre_tanh = d_action * (1.0 - a.square()) + (2.0 * d_log_prob) * a
    d_log_std = d_pre_tanh * saved.noise * saved.std - d_log_prob
    d_head = d_log_std * (LOG_STD_HALF_RANGE * (1.0 - saved.squashed_log_std.square()))
    d_mean_head = d_pre_tanh if d_mean is None else d_pre_tanh + d_mean
    d_h2 = _matmul(d_mean_head, p.w_mean) + _matmul(d_head, p.w_log_std)
    d_h2 = _relu_backward(d_h2, saved.h2, 0)
    norms = saved.norms
    if norms is not None:
        d_h2 = _normed_backward(d_h2, norms.pre_norm2, (norms.mean2, norms.rstd2))
    d_h1 = _relu_backward(d_h2 @ p.w2, saved.h1, 0)
    if norms is not None:
        d_h1 = _normed_backward(d_h1, norms.pre_norm1, (norms.mean1, norms.rstd1))
    return ActorParams(
        d_h1.t() @ saved.inputs,
        d_h1.sum(0),
        d_h2.t() @ saved.h1,
        d_h2.sum(0),
        d_mean_head.t() @ saved.h2,
        d_mean_head.sum(0),
        d_head.t() @ saved.h2,
        d_head.sum(0),
    )


# --- The twin critics ---------------------------------------------------------------


class CriticParams(NamedTuple):
    """The twin critics' stacked tensors in ``TwinQ.parameters()`` order: weights (2, in, out)
    then biases (2, 1, out)."""

    w1: torch.Tensor
    w2: torch.Tensor
    w3: torch.Tensor
    b1: torch.Tensor
    b2: torch.Tensor
    b3: torch.Tensor

    @classmethod
    def of(cls, critic: nn.Module) -> CriticParams:
        """The tensors of an :class:`early.sac.TwinQ`."""
        return cls(*critic.weights, *critic.biases)


class CriticPass(NamedTuple):
    """Both critics' values and what their gradients need."""

    q: torch.Tensor  # (2, B)
    inputs: torch.Tensor  # (2, B, obs_dim + A), scaled, the same for both critics
    pre_norm1: torch.Tensor  # (2, B, H), the first layer before layer norm
    norm1: Stats
    h1: torch.Tensor  # (2, B, H), after ReLU
    pre_norm2: torch.Tensor
    norm2: Stats
    h2: torch.Tensor


def critic_forward(
    p: CriticParams,
    input_scale: torch.Tensor,
    layer_norm: bool,
    obs: torch.Tensor,
    action: torch.Tensor,
) -> CriticPass:
    """``TwinQ.forward``, keeping its activations."""
    inputs = (torch.cat([obs, action], dim=-1) * input_scale).expand(2, -1, -1)
    pre_norm1 = _affine(p.b1, inputs, p.w1)
    normed1, norm1 = _normed(pre_norm1, layer_norm)
    h1 = torch.relu(normed1)
    pre_norm2 = _affine(p.b2, h1, p.w2)
    normed2, norm2 = _normed(pre_norm2, layer_norm)
    h2 = torch.relu(normed2)
    q = _affine(p.b3, h2, p.w3).squeeze(-1)
    return CriticPass(q, inputs, pre_norm1, norm1, h1, pre_norm2, norm2, h2)


def _critic_first_layer_grad(
    p: CriticParams, saved: CriticPass, d_q: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Back from ``d loss / dq`` (2, B) to the gradients at the two hidden layers' inputs."""
    d_q = d_q.unsqueeze(-1)  # (2, B, 1)
    d_h2 = d_q * p.w3.transpose(1, 2)  # an outer product: the last layer has one output
    d_pre2 = _normed_backward(_relu_backward(d_h2, saved.h2, 0), saved.pre_norm2, saved.norm2)
    d_h1 = torch.bmm(d_pre2, p.w2.transpose(1, 2))
    d_pre1 = _normed_backward(_relu_backward(d_h1, saved.h1, 0), saved.pre_norm1, saved.norm1)
    return d_q, d_pre2, d_pre1


def critic_backward(p: CriticParams, saved: CriticPass, d_q: torch.Tensor) -> CriticParams:
    """Gradients of a loss w.r.t. the critics' tensors, given its gradient w.r.t. ``q``."""
    d_q, d_pre2, d_pre1 = _critic_first_layer_grad(p, saved, d_q)
    return CriticParams(
        torch.bmm(saved.inputs.transpose(1, 2), d_pre1),
        torch.bmm(saved.h1.transpose(1, 2), d_pre2),
        torch.bmm(saved.h2.transpose(1, 2), d_q),
        d_pre1.sum(1, keepdim=True),
        d_pre2.sum(1, keepdim=True),
        d_q.sum(1, keepdim=True),
    )


def critic_input_backward(
    p: CriticParams, input_scale: torch.Tensor, saved: CriticPass, d_q: torch.Tensor
) -> torch.Tensor:
    """Gradient of a loss w.r.t. the critics' unscaled input ``[obs | action]``, (B, in)."""
    _, _, d_pre1 = _critic_first_layer_grad(p, saved, d_q)
    return torch.bmm(d_pre1, p.w1.transpose(1, 2)).sum(0) * input_scale


# --- Adam ---------------------------------------------------------------------------


@dataclass(frozen=True)
class AdamSettings:
    lr: float
    beta1: float
    beta2: float
    eps: float

    @classmethod
    def of(cls, optimizer: torch.optim.Adam) -> AdamSettings:
        (group,) = optimizer.param_groups
        if group["weight_decay"] or group["amsgrad"] or group["maximize"]:
            raise ValueError("SAC's Adam has no weight decay, amsgrad or maximize")
        beta1, beta2 = group["betas"]
        return cls(float(group["lr"]), float(beta1), float(beta2), float(group["eps"]))


class AdamState(NamedTuple):
    """An optimiser's per-tensor state, in its parameters' order (``optimizer.state``)."""

    exp_avgs: list[torch.Tensor]
    exp_avg_sqs: list[torch.Tensor]
    steps: list[torch.Tensor]

    @classmethod
    def of(cls, optimizer: torch.optim.Adam) -> AdamState:
        (group,) = optimizer.param_groups
        states = [optimizer.state[p] for p in group["params"]]
        return cls(
            [s["exp_avg"] for s in states],
            [s["exp_avg_sq"] for s in states],
            [s["step"] for s in states],
        )


def adam_step(
    params: list[torch.Tensor],
    grads: list[torch.Tensor],
    state: AdamState,
    settings: AdamSettings,
    corrections: torch.Tensor | None,
) -> None:
    """``torch.optim.Adam.step()`` with these gradients, in place.

    Eagerly (``corrections`` None) it is the fused CPU kernel, one call for all the
    tensors, and it counts the step. Compiled, it is the same formula in plain ops,
    which inductor fuses into the loops around it (the fused kernel cannot be
    traced); the step was counted before the call (:meth:`AdamStates.advance`),
    whose bias corrections come in precomputed so the loops do not compute powers
    per element.
    """
    if corrections is None:
        torch._foreach_add_(state.steps, 1)
        torch._fused_adam_(
            params,
            grads,
            state.exp_avgs,
            state.exp_avg_sqs,
            [],
            state.steps,
            amsgrad=False,
            lr=settings.lr,
            beta1=settings.beta1,
            beta2=settings.beta2,
            weight_decay=0.0,
            eps=settings.eps,
            maximize=False,
            grad_scale=None,
            found_inf=None,
        )
        return
    step_size, bias_correction2_sqrt = corrections[0], corrections[1]
    for param, grad, exp_avg, exp_avg_sq in zip(
        params, grads, state.exp_avgs, state.exp_avg_sqs, strict=True
    ):
        exp_avg.lerp_(grad, 1 - settings.beta1)
        exp_avg_sq.mul_(settings.beta2).addcmul_(grad, grad, value=1 - settings.beta2)
        denom = exp_avg_sq.sqrt() / bias_correction2_sqrt + settings.eps
        param.sub_(step_size * exp_avg / denom)


def check_order(params: tuple[torch.Tensor, ...], optimizer: torch.optim.Optimizer) -> None:
    """Raise unless ``params`` are the optimiser's tensors in its order, as Adam needs."""
    (group,) = optimizer.param_groups
    if len(group["params"]) != len(params) or any(
        a is not b for a, b in zip(params, group["params"], strict=False)
    ):
        raise ValueError("the update's tensors are not the optimiser's, in its order")


# --- The update ---------------------------------------------------------------------


@dataclass(frozen=True)
class UpdateSettings:
    """What an update needs besides tensors; fixed for a run (compiled in as constants)."""

    reward_scale: float
    tau: float
    target_entropy: float
    autotune_entropy: bool
    layer_norm: bool
    backup_entropy: bool
    adam: AdamSettings
    demo_bc: float = 0.0
    actor_layer_norm: bool = False
    mean_action_q: float = 0.0


class AdamStates(NamedTuple):
    actor: AdamState
    critic: AdamState
    alpha: AdamState

    def advance(self, settings: UpdateSettings) -> torch.Tensor:
        """Count the coming step of each optimiser that steps and return that step's bias
        corrections, the ``corrections`` of a compiled :func:`sac_update`.

        They are ``[lr / (1 - beta1^t), sqrt(1 - beta2^t)]`` for step t of the
        critic's, the actor's and the temperature's Adam, computed in float64 as
        ``torch.optim.Adam`` does (float32 powers drift by 1e-4), then stored in
        float32. The counters are stepped here, outside the compiled graph: as 15 more
        inputs of the graph they cost 0.8-2.7 % of an update on 2 threads, nothing
        measurable on 1 (docs/performance.md).
        A fixed temperature's Adam never steps, as eagerly.
        """
        stepping = [self.critic, self.actor] + ([self.alpha] if settings.autotune_entropy else [])
        torch._foreach_add_([t for state in stepping for t in state.steps], 1)
        adam, rows = settings.adam, []
        for state in (self.critic, self.actor, self.alpha):
            t = state.steps[0].item()
            t = max(t, 1.0)  # a fixed temperature's counter stays at 0; its row goes unused
            rows.append([adam.lr / (1 - adam.beta1**t), math.sqrt(1 - adam.beta2**t)])
        return torch.tensor(rows, dtype=torch.float32, device=self.critic.steps[0].device)


def sac_update(
    settings: UpdateSettings,
    actor: ActorParams,
    obs_scale: torch.Tensor,
    critic: CriticParams,
    critic_target: CriticParams,
    input_scale: torch.Tensor,
    log_alpha: torch.Tensor,
    states: AdamStates,
    corrections: torch.Tensor | None,
    batch: Batch,
) -> torch.Tensor:
    """One SAC update in place; returns ``[critic loss, actor loss, alpha, mean Q]``.

    ``corrections`` is None eagerly, or, compiled, the (3, 2) bias corrections
    :meth:`AdamStates.advance` returned as it counted this step (:func:`adam_step`).
    """
    n = batch.observations.shape[0]
    alpha = log_alpha.detach().exp()
    critic_corr, actor_corr, alpha_corr = (None,) * 3 if corrections is None else corrections

    # Critic: regress both Qs on the soft Bellman target of the slow target critics and
    # the current policy at the next observation; discount is 0 after a terminal step.
    # The policy acts at the next observations (for this target) and at the observations
    # (for its own loss below) with the same weights, so one pass over both serves.
    next_obs = batch.next_observations
    next_pass, pi = actor_forward(
        actor, obs_scale, torch.cat([next_obs, batch.observations]), settings.actor_layer_norm
    ).split(n)
    target_pass = critic_forward(
        critic_target, input_scale, settings.layer_norm, next_obs, next_pass.action
    )
    next_q = target_pass.q.min(dim=0).values
    soft_next_value = next_q - alpha * next_pass.log_prob if settings.backup_entropy else next_q
    target = settings.reward_scale * batch.rewards + batch.discount * soft_next_value
    q_pass = critic_forward(
        critic, input_scale, settings.layer_norm, batch.observations, batch.actions
    )
    error = q_pass.q - target
    # The loss sums each critic's mean squared error; its gradient w.r.t. q is 2 error / n.
    critic_loss = error.square().mean(dim=1).sum()
    critic_grads = critic_backward(critic, q_pass, error * (2.0 / n))
    adam_step(list(critic), list(critic_grads), states.critic, settings.adam, critic_corr)

    # Actor: maximise min-Q of fresh actions minus alpha * their log-prob, through the
    # critics just updated. min passes its gradient to the smaller critic only.
    pi_q = critic_forward(critic, input_scale, settings.layer_norm, batch.observations, pi.action)
    min_q, smaller = pi_q.q.min(dim=0)
    actor_loss = (alpha * pi.log_prob - min_q).mean()
    d_q = torch.zeros_like(pi_q.q).scatter_(0, smaller.unsqueeze(0), -1.0 / n)
    d_action = critic_input_backward(critic, input_scale, pi_q, d_q)[:, -pi.action.shape[1] :]
    if settings.demo_bc > 0 and batch.demo is not None:
        # Clone a demo's action only where the critics (before this step's update) rate
        # it above the policy's own, so a poor demo is not copied against the critics.
        better = batch.demo * (q_pass.q.min(dim=0).values > min_q).to(min_q.dtype)
        weight = settings.demo_bc * min_q.abs().mean()
        miss = pi.action - batch.actions
        actor_loss = actor_loss + weight * (better * miss.square().sum(-1)).mean()
        d_action = d_action + (2.0 * weight / n) * better.unsqueeze(1) * miss
    d_mean = None
    if settings.mean_action_q > 0:
        # Evaluation acts with tanh(mean), which the sampled term alone can leave at a
        # saddle between the samples' good directions: push that action up the critics too.
        mean_action = torch.tanh(pi.mean)
        det = critic_forward(
            critic, input_scale, settings.layer_norm, batch.observations, mean_action
        )
        det_q, det_smaller = det.q.min(dim=0)
        actor_loss = actor_loss - settings.mean_action_q * det_q.mean()
        d_det = torch.zeros_like(det.q)
        d_det.scatter_(0, det_smaller.unsqueeze(0), -settings.mean_action_q / n)
        d_mean_action = critic_input_backward(critic, input_scale, det, d_det)
        d_mean = d_mean_action[:, -pi.action.shape[1] :] * (1.0 - mean_action.square())
    actor_grads = actor_backward(actor, pi, d_action, alpha / n, d_mean)
    adam_step(list(actor), list(actor_grads), states.actor, settings.adam, actor_corr)

    # Temperature: the loss -mean(log_alpha * (log_prob + H)) has the gradient
    # -mean(log_prob + H).
    if settings.autotune_entropy:
        alpha_grad = (pi.log_prob + settings.target_entropy).mean().neg()
        adam_step([log_alpha], [alpha_grad], states.alpha, settings.adam, alpha_corr)

    # Targets trail the critics slowly: theta_target <- tau theta + (1 - tau) theta_target.
    torch._foreach_lerp_(list(critic_target), list(critic), settings.tau)
    return torch.stack([critic_loss, actor_loss, alpha, q_pass.q.mean()])


class UpdateInputs(NamedTuple):
    """The arguments of :func:`sac_update`, in its order (``sac_update(*inputs)``)."""

    settings: UpdateSettings
    actor: ActorParams
    obs_scale: torch.Tensor
    critic: CriticParams
    critic_target: CriticParams
    input_scale: torch.Tensor
    log_alpha: torch.Tensor
    states: AdamStates
    corrections: torch.Tensor | None
    batch: Batch


def sac_update_and_draw(
    inputs: UpdateInputs, obs: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`sac_update`, then the action the updated policy draws at one observation.

    Returns the update's four values and the action ``(A,)`` for ``obs`` ``(obs_dim,)``:
    a roll-out's step, whose next action needs this update's policy. Compiled, the
    draw runs inside the update's graph, where the policy's weights are still in the
    caches; drawn by a separate call after an update it costs about three times what
    it costs warm (docs/performance.md). Eagerly it is the two calls, in the same
    order on the same random generator.
    """
    values = sac_update(*inputs)
    layer_norm = inputs.settings.actor_layer_norm
    return values, draw_action(inputs.actor, inputs.obs_scale, obs[None], layer_norm).action[0]
