"""Recurrent control on the MPEN (the paper's outlook, its ref. [9]): a policy trained through the frozen
MPEN's own future network, by gradient ascent on the discounted sum of predicted rewards.

Discrete actions are handled as *expected* (probability-weighted) actions: the policy's softmax vector is fed
as the action input of f_present / f_future and of the reward output g. This is exactly the expected
one-hot action, keeps the whole objective smooth (no straight-through or Gumbel noise), and the MPEN saw
one-hot actions, so the inputs stay inside the convex hull of its training inputs. At deployment the policy
acts greedily (argmax). An entropy bonus, fading linearly to zero, keeps early training from collapsing onto
one action.

Continuous actions, planned on a discrete set of them (``action_set`` (K, A), e.g. {-1, 0, 1}^3): the
policy's K probabilities weight the set's actions, and the MPEN's action input is their mean p @ action_set,
a point inside the set's convex hull (inside the logged range when the set is); greedy at deployment, as for
discrete actions.

    u_0 = expand(s_0),   p_k = softmax(pi(u_k)),   r_k = g(u_k, p_k),   u_{k+1} = f(u_k, p_k)
    objective = sum_k gamma^k r_k  (+ entropy bonus), k = 0..H-1, f = f_present at k = 0, else f_future

with M the identity (discrete actions, one-hot inputs) or the action set (continuous actions).
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
import optax

from mpen.models import mpen as net
from mpen.models.settings import ControlConfig


def init_policy(key: jax.Array, in_dim: int, n_actions: int, hidden: int) -> dict:
    k1, k2 = jax.random.split(key)
    return {
        "hid": {"w": jax.random.normal(k1, (in_dim, hidden)) / jnp.sqrt(in_dim), "b": jnp.zeros(hidden)},
        "out": {"w": jax.random.normal(k2, (hidden, n_actions)) * 0.01, "b": jnp.zeros(n_actions)},
    }


def policy_logits(pi: dict, u: jax.Array) -> jax.Array:
    h = jnp.tanh(u @ pi["hid"]["w"] + pi["hid"]["b"])
    return h @ pi["out"]["w"] + pi["out"]["b"]


def greedy_action(mpen_params: dict, pi: dict, s0: jax.Array) -> jax.Array:
    """The deployed action (its index) for the recalled state s_0."""
    return jnp.argmax(policy_logits(pi, net.expand(mpen_params, s0)), axis=-1)


def predicted_return(
    mpen_params: dict,
    pi: dict,
    s0: jax.Array,
    horizon: int,
    gamma: float,
    action_set: jax.Array | None = None,
):
    """Discounted predicted reward of following the soft policy from s_0, and the mean policy entropy.

    ``action_set`` (K, A): the MPEN's action input is p @ action_set (continuous actions); None: p itself
    (one-hot inputs of discrete actions)."""
    u0 = net.expand(mpen_params, s0)

    def step(carry, k):
        u, ret, ent = carry
        p = jax.nn.softmax(policy_logits(pi, u))
        a = p if action_set is None else p @ action_set
        r = net.reward_head(mpen_params, u, a)
        nxt = jnp.where(
            k == 0, net.transition(mpen_params, u, a, True), net.transition(mpen_params, u, a, False)
        )
        ent = ent - jnp.sum(p * jnp.log(p + 1e-9))
        return (nxt, ret + gamma**k * r, ent), None

    (_, ret, ent), _ = jax.lax.scan(step, (u0, 0.0, 0.0), jnp.arange(horizon))
    return ret, ent / horizon


def ensemble_return(
    members: dict,
    pi: dict,
    s0: jax.Array,
    lead: int,
    horizon: int,
    gamma: float,
    action_set: jax.Array | None = None,
    pessimism: float = 0.0,
):
    """:func:`predicted_return` through M networks at once (``members``: their parameters stacked on a
    leading axis; ``s0`` (M, S): each one's recalled state of the same history). The policy acts on network
    ``lead``'s latent, every network predicts the reward of those actions, and step k adds
    gamma^k (mean - pessimism * sd) of the M predictions: a policy cannot gain from what one network
    alone believes."""
    u0 = jax.vmap(net.expand)(members, s0)
    rewards = jax.vmap(net.reward_head, in_axes=(0, 0, None))
    present = jax.vmap(lambda m, u, a: net.transition(m, u, a, True), in_axes=(0, 0, None))
    future = jax.vmap(lambda m, u, a: net.transition(m, u, a, False), in_axes=(0, 0, None))

    def step(carry, k):
        u, ret, ent = carry
        p = jax.nn.softmax(policy_logits(pi, u[lead]))
        a = p if action_set is None else p @ action_set
        r = rewards(members, u, a)
        nxt = jnp.where(k == 0, present(members, u, a), future(members, u, a))
        ent = ent - jnp.sum(p * jnp.log(p + 1e-9))
        return (nxt, ret + gamma**k * (r.mean() - pessimism * r.std()), ent), None

    (_, ret, ent), _ = jax.lax.scan(step, (u0, 0.0, 0.0), jnp.arange(horizon))
    return ret, ent / horizon


# size: jitted and vmapped over trials; the arrays and static sizes are separate arguments
def train_policies(
    mpen_params: dict,
    start_states: np.ndarray,
    cfg: ControlConfig,
    seeds: list[int],
    n_actions: int,
    future: int,
    progress: Callable[[int], None] | None = None,
    action_set: np.ndarray | None = None,
    lead: int | None = None,
) -> dict:
    """Train one policy per trial (leading axis of ``mpen_params`` and ``start_states``) as one program.

    ``progress(step)`` (optional) is called from inside the program after every gradient step.
    ``action_set`` (n_actions, A): the actions the policy chooses among, for an MPEN trained on continuous
    actions (see the module docstring); None for one-hot discrete actions. ``lead``: train through several
    networks (:func:`ensemble_return`, ``cfg.pessimism``): ``mpen_params`` then has a member axis after the
    trial axis, ``start_states`` is (trials, N, members, S), and the policy reads member ``lead``."""
    horizon = cfg.horizon or future + 1
    aset = None if action_set is None else jnp.asarray(action_set, jnp.float32)
    if aset is not None and aset.shape[0] != n_actions:
        raise ValueError(f"action_set has {aset.shape[0]} actions for n_actions {n_actions}")
    opt = optax.adam(cfg.learning_rate)
    width = mpen_params["future"]["out"]["b"].shape[-1]

    def loss(pi, mp, s0, ent_w):
        if lead is None:
            ret, ent = jax.vmap(predicted_return, in_axes=(None, None, 0, None, None, None))(
                mp, pi, s0, horizon, cfg.gamma, aset
            )
        else:
            ret, ent = jax.vmap(ensemble_return, in_axes=(None, None, 0, None, None, None, None, None))(
                mp, pi, s0, lead, horizon, cfg.gamma, aset, cfg.pessimism
            )
        return -(ret.mean() + ent_w * ent.mean())

    def one_trial(mp, states, key):
        k_init, k_loop = jax.random.split(key)
        pi = init_policy(k_init, width, n_actions, cfg.hidden)

        def step(carry, i):
            pi, st, key = carry
            key, k = jax.random.split(key)
            rows = jax.random.randint(k, (cfg.batch_size,), 0, states.shape[0])
            ent_w = cfg.entropy * (1.0 - i / cfg.steps)
            g = jax.grad(loss)(pi, mp, states[rows], ent_w)
            upd, st = opt.update(g, st, pi)
            if progress is not None:
                jax.debug.callback(lambda k: progress(int(k)), i + 1)
            return (optax.apply_updates(pi, upd), st, key), None

        (pi, _, _), _ = jax.lax.scan(step, (pi, opt.init(pi), k_loop), jnp.arange(cfg.steps))
        return pi

    keys = jnp.stack([jax.random.PRNGKey(s + 7_919) for s in seeds])
    return jax.jit(jax.vmap(one_trial))(mpen_params, jnp.asarray(start_states), keys)
