"""Policy weights on the wire: the actor's and critic's state dicts as named float32 arrays.

The learner publishes what an actor needs to act (the policy) after every update,
and what it needs to score a finished roll-out (the online critics) once it has
trained on that roll-out's last step; each tensor is named ``actor.<param>`` or
``critic.<param>``, so a message says which parts it carries::

    Weights(policy_version=7, tensors=sac_tensors(learner.sac, ("actor",)))  # the learner
    load_tensors(sac.actor, sac.critic, msg.tensors)    # an actor: whichever parts came
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np
import torch
from torch import nn

from early.sac import SAC

PARTS = ("actor", "critic")


def module_tensors(modules: dict[str, nn.Module]) -> dict[str, np.ndarray]:
    """Every entry of every module's state dict (buffers too), prefixed by its part name."""
    return {
        f"{part}.{name}": value.detach().cpu().numpy().astype(np.float32)
        for part, module in modules.items()
        for name, value in module.state_dict().items()
    }


def sac_tensors(sac: SAC, parts: Iterable[str] = PARTS) -> dict[str, np.ndarray]:
    """``parts`` of ``sac`` an actor uses: the policy (``actor``), the online twin critics
    (``critic``) or both."""
    modules = {"actor": sac.actor, "critic": sac.critic}
    return module_tensors({part: modules[part] for part in parts})


def tensor_parts(tensors: dict[str, np.ndarray]) -> set[str]:
    """The parts (``actor``, ``critic``) a message's tensors carry, by their names."""
    return {key.partition(".")[0] for key in tensors}


def load_tensors(
    actor: nn.Module,
    critic: nn.Module,
    tensors: dict[str, np.ndarray],
    parts: Iterable[str] = PARTS,
) -> None:
    """Load the ``parts`` of what :func:`sac_tensors` gave into an actor's copies;
    ``KeyError``/``RuntimeError`` on a mismatch (a learner with other network sizes),
    before anything is changed. A part that came is loaded whole; one that did not
    is left; ``KeyError`` if none of ``parts`` came."""
    wanted = set(parts)
    received: dict[str, dict[str, np.ndarray]] = {}
    for key, value in tensors.items():
        part, _, name = key.partition(".")
        if part not in PARTS or not name:
            raise KeyError(f"unexpected weights tensor {key!r}")
        if part in wanted:
            received.setdefault(part, {})[name] = value
    if not received:
        raise KeyError(f"a weights message with no tensors of {', '.join(sorted(wanted))}")
    # The live tensors themselves (keep_vars), copied into in place: an actor loads
    # weights after every update, and load_state_dict's per-module walk cost more
    # than the copies.
    modules = dict(zip(PARTS, (actor, critic), strict=True))
    live = {part: modules[part].state_dict(keep_vars=True) for part in received}
    for part, arrays in received.items():
        # strict: a missing or extra tensor is an error, not a half-loaded network
        expected = {k: tuple(v.shape) for k, v in live[part].items()}
        got = {k: v.shape for k, v in arrays.items()}
        if expected != got:
            raise RuntimeError(f"{part} weights do not fit: expected {expected}, got {got}")
    with torch.no_grad():
        for part, arrays in received.items():
            for name, value in live[part].items():
                value.copy_(torch.from_numpy(_writable(arrays[name])))


def _writable(array: np.ndarray) -> np.ndarray:
    """``array`` as float32 torch may wrap: a decoded message's arrays are already."""
    array = np.asarray(array, dtype=np.float32)
    return array if array.flags.writeable else array.copy()
