"""The fitted-Q stage: neural fitted Q iteration (:mod:`mpen.rl.nfq`) on the continuous states.

Offline, :func:`plan` makes a deployable policy with a Q network from a trained MPEN and a log; online,
:class:`Online` refits every trial's Q networks on its records so far and :func:`act` takes the argmax."""

from __future__ import annotations

import dataclasses
from itertools import pairwise

import jax
import jax.numpy as jnp
import numpy as np

from mpen.data.io import Dataset
from mpen.deploy.policy import Policy
from mpen.models.checkpoint import MPENModel
from mpen.rl import nfq as nfq_
from mpen.rl.nfq import NFQConfig
from mpen.stages.common import (
    Steps,
    model_summary,
    n_actions,
    network_policy,
    planning_actions,
    recalled_states,
    transition_records,
)
from mpen.stages.online import Builder, Grids, Setup, joined_rows, planning_rows

Settings = NFQConfig
REFRESH_STREAM = 0x2E5E7  # fold_in data of the fresh Q networks' keys after a refresh (+ transitions)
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
    :func:`mpen.stages.common.planning_actions`): one Q output per action of the set, and the policy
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


def act(agent: dict, x: jax.Array) -> jax.Array:
    """The online agent's action for features x: the argmax of its Q networks (``agent["q"]``)."""
    return nfq_.greedy_action(agent["q"], x)


def online(nfq: NFQConfig, snapshots: int = 1, reset_q: bool = True) -> Builder:
    """The fitted-Q stage of ``run_online`` with these settings (``snapshots``: ``protocol.q_snapshots``;
    ``reset_q``: fresh Q networks after the features were retrained)."""
    return lambda setup: Online(setup, nfq, snapshots, reset_q)


class Online(Grids):
    """Online, neural fitted Q iteration on the continuous features: every re-plan a warm-started fit of each
    trial's Q networks on all planning rows; with ``snapshots`` k > 1 the agent acts on the ensemble
    members of the last k fits together. After a refresh with ``reset_q`` the networks start afresh."""

    controller = "q"

    def __init__(self, setup: Setup, nfq: NFQConfig, snapshots: int, reset_q: bool):
        super().__init__(**setup.grid())
        self.nfq, self.q_keys, self.n_actions, self.gamma = nfq, setup.keys, setup.n_actions, nfq.gamma
        self.snapshots, self.reset_q, self.capacity = snapshots, reset_q, setup.capacity
        self.dims = setup.dims
        self.params = nfq_.init_batch(self.q_keys, self.dims, self.n_actions, nfq)
        self.fits: list[dict] = []  # the layers of the last snapshots fits (snapshots > 1)

    def batched(self) -> dict:
        return {"q": self.acting_q()}

    def acting_q(self) -> dict:
        """The Q networks the policy acts on: the newest fit, or its members beside the fits' before it
        (always ``snapshots`` fits' worth: until there are that many, the oldest counts for the missing
        ones, which leaves the members' mean and standard deviation as they are)."""
        if self.snapshots == 1:
            return self.params
        if self.params["layers"]["l0"]["w"].ndim != 4:
            raise ValueError("protocol.q_snapshots > 1 needs an ensemble (nfq.ensemble > 1)")
        held = self.fits or [self.params["layers"]]
        held = [held[0]] * (self.snapshots - len(held)) + held
        layers = jax.tree.map(lambda *ws: jnp.concatenate(ws, axis=1), *held)
        return {**self.params, "layers": layers}

    def replan(self, done: int, point: int, data: list[dict]) -> None:
        joined = [planning_rows(joined_rows(d)) for d in data]
        fit_keys = jax.vmap(jax.random.fold_in, in_axes=(0, None))(self.q_keys, point)
        self.params = nfq_.fit_q(self.nfq, self.params, joined, fit_keys, capacity=self.capacity)
        if self.snapshots > 1:
            self.fits[:] = [*self.fits, self.params["layers"]][-self.snapshots :]

    def refreshed(self, done: int, grids) -> None:
        super().refreshed(done, grids)
        if self.reset_q:  # the state changed meaning: fresh Q networks, their scaling refitted
            fresh = jax.vmap(jax.random.fold_in, in_axes=(0, None))(self.q_keys, REFRESH_STREAM + done)
            self.params = nfq_.init_batch(fresh, self.dims, self.n_actions, self.nfq)
            self.fits.clear()
