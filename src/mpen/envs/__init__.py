"""Cart-pole environments: functional JAX core, NumPy twin and gymnasium registration."""

from __future__ import annotations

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
from mpen.registration import ENV_IDS, register_envs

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
