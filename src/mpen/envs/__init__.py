"""Cart-pole environments: functional JAX core, NumPy twin and gymnasium registration."""

from __future__ import annotations

import gymnasium

from mpen.envs.cartpole import (
    DEFAULT_PARAMS,
    N_ACTIONS,
    PARTIAL_INDICES,
    STATE_DIM,
    STATE_NAMES,
    CartPoleParams,
    is_failure,
    observe,
    reset,
    step,
    step_numpy,
)
from mpen.envs.gym_envs import CartPoleEnv

ENV_IDS = {"mpen/CartPole-v0": "full", "mpen/CartPolePO-v0": "partial"}


def register_envs() -> None:
    """Register ``mpen/CartPole-v0`` (full) and ``mpen/CartPolePO-v0`` (partial); idempotent."""
    for env_id, observation in ENV_IDS.items():
        if env_id not in gymnasium.registry:
            gymnasium.register(
                id=env_id, entry_point="mpen.envs.gym_envs:CartPoleEnv", kwargs={"observation": observation}
            )


__all__ = [
    "DEFAULT_PARAMS",
    "ENV_IDS",
    "N_ACTIONS",
    "PARTIAL_INDICES",
    "STATE_DIM",
    "STATE_NAMES",
    "CartPoleEnv",
    "CartPoleParams",
    "is_failure",
    "observe",
    "register_envs",
    "reset",
    "step",
    "step_numpy",
]
