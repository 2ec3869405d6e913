"""Model-predictive control through one MPEN, in JAX: the decision of the online protocol's ``mpc``
controller (condition ``mpen-mpc``). The deployable float64 NumPy controller is :mod:`mpen.deploy.mpc`; both
score the same candidate plans (:func:`mpen.deploy.mpc.candidate_plans`) the same way.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from mpen.models import mpen as net


def plan_inputs(plans: np.ndarray, n_actions: int) -> np.ndarray:
    """The MPEN's action inputs (C, H, A) of plans (C, H) of action indices (one-hot rows)."""
    return np.eye(n_actions, dtype=np.float32)[np.asarray(plans)]


def plan_scores(params: dict, s0: jax.Array, inputs: jax.Array, weights: jax.Array) -> jax.Array:
    """Every plan's score (C,): its forecast rewards from the recalled state ``s0`` (network units), weighted
    by ``weights`` (H,) and summed. ``inputs`` (C, H, A): the plans' action inputs."""
    rewards = jax.vmap(net.rollout_rewards, in_axes=(None, None, 0))(params, s0, inputs)  # (C, H)
    return rewards @ weights


def plan_action(params: dict, s0: jax.Array, plans: jax.Array, inputs: jax.Array, weights: jax.Array):
    """The action index to apply: the first action of the best-scored plan (the first best on ties)."""
    return plans[jnp.argmax(plan_scores(params, s0, inputs, weights)), 0]
