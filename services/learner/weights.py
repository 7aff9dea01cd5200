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
    states: dict[str, dict[str, torch.Tensor]] = {part: {} for part in PARTS}
    for key, value in tensors.items():
        part, _, name = key.partition(".")
        if part not in states or not name:
            raise KeyError(f"unexpected weights tensor {key!r}")
        states[part][name] = torch.from_numpy(np.array(value, dtype=np.float32))
    for module, part in ((actor, "actor"), (critic, "critic")):
        # strict: a missing or extra tensor is an error, not a half-loaded network
        expected = {k: v.shape for k, v in module.state_dict().items()}
        got = {k: v.shape for k, v in states[part].items()}
        if expected != got:
            raise RuntimeError(f"{part} weights do not fit: expected {expected}, got {got}")
    actor.load_state_dict(states["actor"])
    critic.load_state_dict(states["critic"])
