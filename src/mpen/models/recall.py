"""State recall: the MPEN state for a whole dataset, and an online filter fed one time step at a time.

Both use the window convention of :mod:`mpen.data.windows`: the filter keeps the last P+1 normalized
observations, the action before each, and a valid flag, padded with zeros after ``reset()``. So both give the
same states for the same history (tested).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mpen.data.transitions import Transitions
from mpen.data.windows import encode_actions
from mpen.models.checkpoint import MPENModel
from mpen.models.mpen import clip_inputs, encode, windows_for


class FilterBuffer(NamedTuple):
    """The last P+1 inputs of the past network (oldest first)."""

    obs: jax.Array  # (P+1, Z) normalized
    prev_action: jax.Array  # (P+1, A)
    valid: jax.Array  # (P+1,)


def filter_reset(past: int, obs_dim: int, action_dim: int) -> FilterBuffer:
    """An empty history (an episode start)."""
    return FilterBuffer(
        jnp.zeros((past + 1, obs_dim)), jnp.zeros((past + 1, action_dim)), jnp.zeros(past + 1)
    )


def filter_push(buf: FilterBuffer, obs: jax.Array, prev_action: jax.Array) -> FilterBuffer:
    """Append the newest normalized observation and the encoded action that led to it (zeros at a start)."""
    return FilterBuffer(
        jnp.concatenate([buf.obs[1:], obs[None]]),
        jnp.concatenate([buf.prev_action[1:], prev_action[None]]),
        jnp.concatenate([buf.valid[1:], jnp.ones((1,), buf.valid.dtype)]),
    )


@jax.jit
def _encode_batch(params, obs, prev_action, valid):
    return jax.vmap(encode, in_axes=(None, 0, 0, 0))(params, obs, prev_action, valid)


def encode_windows(
    params: dict, obs: np.ndarray, prev_action: np.ndarray, valid: np.ndarray, chunk: int = 16384
) -> np.ndarray:
    """States s_0 for a batch of past windows, in chunks of equal shape (one compile)."""
    n = len(obs)
    out = []
    for i in range(0, n, chunk):
        sl = slice(i, min(i + chunk, n))
        pad = chunk - (sl.stop - sl.start) if n > chunk else 0
        o, a, v = (
            np.concatenate([x[sl], np.zeros((pad, *x.shape[1:]), x.dtype)]) for x in (obs, prev_action, valid)
        )
        out.append(np.asarray(_encode_batch(params, o, a, v))[: sl.stop - sl.start])
    return np.concatenate(out) if out else np.zeros((0, 0), np.float32)


def encode_transitions(model: MPENModel, data: Transitions, params: dict | None = None) -> np.ndarray:
    """The recalled state for every row of ``data`` (the state for acting at that row); ``params``: another
    network of the same shape (one of the model's forecast members) in place of the model's."""
    n_actions = len(model.action_labels) if model.discrete else None
    w = windows_for(model.config, data, model.obs_normalizer, n_actions, future=0, target="reward")
    return encode_windows(model.params if params is None else params, w.obs, w.prev_action, w.valid)


class OnlineFilter:
    """Recall as the agent acts: ``reset()`` at an episode start, then ``update(obs, last_action)``."""

    def __init__(self, model: MPENModel):
        self.model = model
        cfg = model.config
        self._n_actions = len(model.action_labels) if model.discrete else None
        self._empty = filter_reset(cfg.past, cfg.obs_dim, cfg.action_dim)
        self._step = jax.jit(lambda p, b, o, a: (lambda nb: (nb, encode(p, *nb)))(filter_push(b, o, a)))
        self.reset()

    def reset(self) -> None:
        self._buf = self._empty
        self._started = False

    def update(self, obs: np.ndarray, last_action=None) -> np.ndarray:
        """Feed z_t and a_{t-1} (None at the first step of an episode); returns the state s_t."""
        z = self.model.obs_normalizer(np.asarray(obs, dtype=np.float64)[None])[0]
        z = clip_inputs(z, self.model.config.input_clip)
        if last_action is None or not self._started:
            a = np.zeros(self.model.config.action_dim, np.float32)
        else:
            a = encode_actions(
                np.asarray([last_action]) if self._n_actions else np.atleast_2d(last_action), self._n_actions
            )[0]
        self._buf, s = self._step(self.model.params, self._buf, jnp.asarray(z), jnp.asarray(a))
        self._started = True
        return np.asarray(s)
