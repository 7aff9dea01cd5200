"""The stable-baselines3 SAC that the speed benchmarks measure us against.

One construction for every benchmark, with the settings of our :class:`SACConfig`
(network width, learning rate, discount, target rate, tuned temperature), so a
ratio compares implementations, not hyper-parameters::

    model = sb3_sac(batch_size=128, buffer_size=1_000_000, seed=0)
    model.train(gradient_steps=100, batch_size=128)
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym

import early  # noqa: F401  (registers the early/Nav*-v0 environments)
from early.sac import SACConfig


def sb3_sac(batch_size: int, buffer_size: int, seed: int) -> Any:
    """A quiet SB3 SAC on ``early/Nav1-v0`` (its logger writes nothing; train() still runs)."""
    from stable_baselines3 import SAC as SB3SAC
    from stable_baselines3.common.logger import configure

    config = SACConfig()
    model = SB3SAC(
        "MlpPolicy",
        gym.make("early/Nav1-v0"),
        learning_rate=config.learning_rate,
        buffer_size=buffer_size,
        learning_starts=0,
        batch_size=batch_size,
        tau=config.tau,
        gamma=config.gamma,
        ent_coef="auto",
        policy_kwargs={"net_arch": [config.hidden, config.hidden]},
        device="cpu",
        seed=seed,
    )
    model.set_logger(configure(None, [""]))
    return model
