"""Weights on the wire: what the learner publishes loads into an actor's networks exactly,
and networks that do not fit are refused before anything changes."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from early.sac import SAC, SACConfig, build_networks
from services.learner.weights import (
    WeightsWire,
    check_tensors,
    load_tensors,
    sac_tensors,
    tensor_parts,
)
from services.messages import BadMessage, Weights, decode, encode

OBS_HIGH = np.full(4, 20.0)


def trained_sac() -> SAC:
    """A SAC whose weights differ from a fresh one's: random noise added to each."""
    torch.manual_seed(3)
    sac = SAC(4, 2, OBS_HIGH, SACConfig(batch_size=8))
    with torch.no_grad():
        for parameter in [*sac.actor.parameters(), *sac.critic.parameters()]:
            parameter.add_(torch.randn_like(parameter))
    return sac


def state(module: torch.nn.Module) -> dict[str, torch.Tensor]:
    return {k: v.clone() for k, v in module.state_dict().items()}


def test_published_weights_load_into_an_actor_exactly() -> None:
    sac = trained_sac()
    payload = encode(Weights(policy_version=4, tensors=sac_tensors(sac)))
    received = decode(payload, Weights)
    actor, critic = build_networks(4, 2, OBS_HIGH, SACConfig(batch_size=8))
    before = state(actor)
    load_tensors(actor, critic, received.tensors)
    for mine, theirs in ((actor, sac.actor), (critic, sac.critic)):
        for (name, got), want in zip(
            mine.state_dict().items(), theirs.state_dict().values(), strict=True
        ):
            assert torch.equal(got, want), name
    assert any(not torch.equal(before[k], v) for k, v in actor.state_dict().items())
    # The actor's tensors are its own, not views of the message's arrays.
    next(iter(received.tensors.values()))[...] = 0.0
    assert torch.equal(
        next(iter(actor.state_dict().values())), next(iter(sac.actor.state_dict().values()))
    )


def test_weights_of_other_networks_are_refused_and_change_nothing() -> None:
    sac = trained_sac()
    tensors = sac_tensors(sac)
    actor, critic = build_networks(4, 2, OBS_HIGH, SACConfig(hidden=64))
    before_actor, before_critic = state(actor), state(critic)
    with pytest.raises(RuntimeError, match="do not fit"):
        load_tensors(actor, critic, tensors)
    with pytest.raises(KeyError, match="unexpected weights tensor"):
        load_tensors(actor, critic, {**tensors, "optimiser.lr": np.zeros(1, np.float32)})
    for module, before in ((actor, before_actor), (critic, before_critic)):
        for name, value in module.state_dict().items():
            assert torch.equal(value, before[name]), name


def test_weights_can_be_checked_against_the_networks_without_loading_them() -> None:
    """What an actor needs to check a message's shapes before it takes its version."""
    sac = trained_sac()
    tensors = sac_tensors(sac)
    actor, critic = build_networks(4, 2, OBS_HIGH, SACConfig(batch_size=8))
    before = state(actor)
    check_tensors(actor, critic, tensors)
    check_tensors(actor, critic, tensors, ("actor",))
    assert all(torch.equal(v, before[k]) for k, v in actor.state_dict().items())
    small_actor, small_critic = build_networks(4, 2, OBS_HIGH, SACConfig(hidden=64))
    with pytest.raises(RuntimeError, match="do not fit"):
        check_tensors(small_actor, small_critic, tensors, ("critic",))
    with pytest.raises(KeyError):
        check_tensors(actor, critic, sac_tensors(sac, ("critic",)), ("actor",))


def test_sending_still_refuses_what_a_receiver_would_and_leaves_the_message_alone() -> None:
    tensors = sac_tensors(trained_sac())
    kept = {k: v.copy() for k, v in tensors.items()}
    first = encode(Weights(policy_version=1, tensors=tensors, sent_at=5.0))
    assert encode(Weights(policy_version=1, tensors=tensors, sent_at=5.0)) == first
    for name, value in tensors.items():
        np.testing.assert_array_equal(value, kept[name])
    broken = {k: v.copy() for k, v in tensors.items()}
    next(iter(broken.values())).flat[0] = np.nan
    with pytest.raises(BadMessage, match="not_finite"):
        encode(Weights(policy_version=2, tensors=broken))
    received = decode(first, Weights)
    assert all(a.flags.writeable for a in received.tensors.values())


def test_a_message_of_one_part_loads_that_part_and_leaves_the_other() -> None:
    sac = trained_sac()
    policy_only = sac_tensors(sac, ("actor",))
    assert tensor_parts(policy_only) == {"actor"}
    assert tensor_parts(sac_tensors(sac)) == {"actor", "critic"}
    actor, critic = build_networks(4, 2, OBS_HIGH, SACConfig(batch_size=8))
    before_critic = state(critic)
    load_tensors(actor, critic, policy_only)
    for (name, got), want in zip(
        actor.state_dict().items(), sac.actor.state_dict().values(), strict=True
    ):
        assert torch.equal(got, want), name
    for name, value in critic.state_dict().items():
        assert torch.equal(value, before_critic[name]), name
    # A part that came must come whole; a message of nothing is refused.
    partial = {k: v for k, v in policy_only.items() if not k.endswith(".bias")}
    with pytest.raises(RuntimeError, match="actor weights do not fit"):
        load_tensors(actor, critic, partial)
    with pytest.raises(KeyError, match="no tensors"):
        load_tensors(actor, critic, {})


@pytest.mark.parametrize("parts", [("actor",), ("critic",), ("actor", "critic")])
def test_the_learners_wire_writes_the_bytes_encode_gives(parts: tuple[str, ...]) -> None:
    """``WeightsWire`` keeps one buffer and copies the live tensors into it: its bytes are
    encode's, at every width of the version number and after the networks change."""
    sac = trained_sac()
    wire = WeightsWire(sac, parts)
    for version in (0, 127, 128, 255, 256, 65_535, 65_536, 1 << 32, 3):
        sent_at = 1000.0 + version
        want = encode(
            Weights(policy_version=version, tensors=sac_tensors(sac, parts), sent_at=sent_at)
        )
        assert bytes(wire.payload(version, sent_at=sent_at)) == want, version
        with torch.no_grad():  # as an update does, in place
            for parameter in [*sac.actor.parameters(), *sac.critic.parameters()]:
                parameter.mul_(0.5)
    received = decode(bytes(wire.payload(7)), Weights)
    assert tensor_parts(received.tensors) == set(parts)


def test_the_learners_wire_refuses_weights_a_receiver_would() -> None:
    sac = trained_sac()
    wire = WeightsWire(sac, ("actor",))
    wire.payload(1)
    with torch.no_grad():
        sac.actor.body[2].weight[3, 4] = float("inf")
    with pytest.raises(BadMessage, match=r"not_finite.*actor\.body\.2\.weight"):
        wire.payload(2)
    sac.actor.body[2] = torch.nn.Linear(256, 128)  # other networks than it was laid out for
    with pytest.raises(ValueError, match="tensors changed"):
        wire.payload(3)
