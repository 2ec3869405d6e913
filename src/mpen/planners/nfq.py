"""The fitted-Q planner: neural fitted Q iteration (:mod:`mpen.rl.nfq`) on the continuous recalled states."""

from __future__ import annotations

import dataclasses
from itertools import pairwise

import jax
import numpy as np

from mpen.data.io import Dataset
from mpen.deploy.policy import Policy
from mpen.models.checkpoint import MPENModel
from mpen.planners.common import (
    Steps,
    model_summary,
    n_actions,
    network_policy,
    planning_actions,
    recalled_states,
    transition_records,
)
from mpen.rl import nfq as nfq_
from mpen.rl.nfq import NFQConfig

Settings = NFQConfig
MEMORY_HINT = "use a smaller --ensemble or fewer rows"


def memory(model: MPENModel, n_rows: int, nfq: NFQConfig, n_actions: int, observation: bool = False) -> int:
    """Estimated peak bytes of fitting: per ensemble member the Q values and activations of every row and
    its successor (forward and backward), one minibatch, the weights with Adam's state; and the records."""
    width = model.config.state_dim + (model.config.obs_dim if observation else 0)
    sizes = [width, *nfq.hidden, n_actions]
    params = sum((a + 1) * b for a, b in pairwise(sizes))
    units = sum(nfq.hidden) + n_actions
    member = 4 * (4 * n_rows * units + 4 * nfq.batch_size * units + 4 * params)
    return nfq.ensemble * member + 8 * 3 * n_rows * (2 * width + 3)


def plan(
    model: MPENModel,
    data: Dataset,
    nfq: NFQConfig,
    seed: int = 0,
    progress: Steps | None = None,
    action_set: np.ndarray | None = None,
    observation: bool = False,
) -> Policy:
    """Neural fitted Q iteration on the recalled (continuous) states: a Policy with a Q network.

    ``observation``: the Q network sees the current observation (normalized as the MPEN's input) beside the
    recalled state (the policy's ``controller_input`` "state+observation").

    Continuous-action models plan on a discrete ``action_set`` (K, A) (default {-1, 0, 1}^A; see
    :func:`mpen.planners.common.planning_actions`): one Q output per action of the set, and the policy
    emits the action vector of the largest.

    Rewards are divided by their largest magnitude for fitting (the greedy policy does not change under a
    positive scale). A truncated episode's last row has no successor and is left out; failures are absorbing.
    The iterations run in up to ten chunks (the network carried over); ``progress(done, total)`` after each.
    """
    t = data.transitions
    action, aset = planning_actions(model, data, action_set)
    states = recalled_states(model, data)
    if observation:
        z = (np.asarray(t.obs, np.float64) - model.obs_normalizer.mean) / model.obs_normalizer.std
        states = np.concatenate([states, z], axis=1)  # as the policy computes them (float64)
    records = transition_records(t, states, action)
    scale = float(np.max(np.abs(t.reward))) or 1.0
    records["reward"] = records["reward"] / scale
    key = jax.random.PRNGKey(seed)[None]
    q = nfq_.init_batch(key, states.shape[1], n_actions(model, aset), nfq)
    done = 0
    for i, part in enumerate(np.array_split(np.arange(nfq.iterations), min(10, nfq.iterations))):
        k = key if i == 0 else jax.random.fold_in(key[0], i)[None]
        q = nfq_.fit_q(dataclasses.replace(nfq, iterations=len(part)), q, [records], k)
        done += len(part)
        if progress is not None:
            progress(done, nfq.iterations)
    q = jax.tree.map(lambda v: v[0], q)
    meta = {
        "method": "nfq",
        "nfq": nfq.to_dict(),
        "transitions": len(records["x"]),
        "reward_scale": scale,
        "model": model_summary(model),
    }
    if aset is not None:
        meta["action_counts"] = np.bincount(records["action"], minlength=len(aset)).tolist()
    inputs = "state+observation" if observation else "state"
    return network_policy(model, data, nfq_.as_head(q), meta, aset, inputs)
