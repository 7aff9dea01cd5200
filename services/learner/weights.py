"""Policy weights on the wire: the actor's and critic's state dicts as named float32 arrays.

The learner publishes what an actor needs to act and to score its roll-outs
(the policy and the online critics), named ``actor.<param>`` and ``critic.<param>``::

    Weights(policy_version=7, tensors=sac_tensors(learner.sac))   # the learner
    load_tensors(sac.actor, sac.critic, msg.tensors)             # an actor
"""

from __future__ import annotations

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


def sac_tensors(sac: SAC) -> dict[str, np.ndarray]:
    """What an actor needs from ``sac``: the policy and the online twin critics."""
    return module_tensors({"actor": sac.actor, "critic": sac.critic})


def load_tensors(actor: nn.Module, critic: nn.Module, tensors: dict[str, np.ndarray]) -> None:
    """Load :func:`sac_tensors` into an actor's copies; ``KeyError``/``RuntimeError`` on a
    mismatch (a learner with other network sizes), before anything is changed."""
    received: dict[str, dict[str, np.ndarray]] = {part: {} for part in PARTS}
    for key, value in tensors.items():
        part, _, name = key.partition(".")
        if part not in received or not name:
            raise KeyError(f"unexpected weights tensor {key!r}")
        received[part][name] = value
    # The live tensors themselves (keep_vars), copied into in place: an actor loads
    # weights after every update, and load_state_dict's per-module walk cost more
    # than the copies.
    live = {
        part: module.state_dict(keep_vars=True)
        for part, module in zip(PARTS, (actor, critic), strict=True)
    }
    for part in PARTS:
        # strict: a missing or extra tensor is an error, not a half-loaded network
        expected = {k: tuple(v.shape) for k, v in live[part].items()}
        got = {k: v.shape for k, v in received[part].items()}
        if expected != got:
            raise RuntimeError(f"{part} weights do not fit: expected {expected}, got {got}")
    with torch.no_grad():
        for part in PARTS:
            for name, value in live[part].items():
                value.copy_(torch.from_numpy(_writable(received[part][name])))


def _writable(array: np.ndarray) -> np.ndarray:
    """``array`` as float32 torch may wrap: a decoded message's arrays are already."""
    array = np.asarray(array, dtype=np.float32)
    return array if array.flags.writeable else array.copy()
