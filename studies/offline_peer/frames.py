"""Stacked frames of a log for a memoryless learner (the d3rlpy peer): the input at row t is the
observation z_t, then for j = 1..k-1 the observation z_{t-j} and the action a_{t-j} (one-hot on the
cart-pole, the vector for continuous actions; zeros before the episode's first row), so k = 1 is the
observation alone; and the same frames kept by a policy on the plant.
No d3rlpy or torch here (the tests use it)."""

from __future__ import annotations

from collections import deque

import numpy as np

N_ACTIONS = 3


def frames(obs: np.ndarray, action: np.ndarray, first: np.ndarray, k: int) -> np.ndarray:
    """The stacked inputs (N, D + (k - 1)(D + A)) of a log's rows, in file order of episodes (``action``:
    the cart-pole's action indices, one-hot in the frames)."""
    return stack(obs, np.eye(N_ACTIONS, dtype=np.float32)[action], first, k)


def stack(obs: np.ndarray, actions: np.ndarray, first: np.ndarray, k: int) -> np.ndarray:
    """:func:`frames` of action vectors ``actions`` (N, A): one-hot labels or continuous actions."""
    n, d = obs.shape
    vec = np.asarray(actions, np.float32)
    parts = [obs.astype(np.float32)]
    episode = np.cumsum(first) - 1
    for j in range(1, k):
        o, a = np.zeros((n, d), np.float32), np.zeros((n, vec.shape[1]), np.float32)
        ok = np.zeros(n, bool)
        ok[j:] = episode[j:] == episode[:-j]
        o[j:][ok[j:]], a[j:][ok[j:]] = obs[:-j][ok[j:]], vec[:-j][ok[j:]]
        parts += [o, a]
    return np.concatenate(parts, axis=1)


class Stacked:
    """A trained algorithm as a plant policy (``reset``/``act``) that keeps its own k frames; its actions
    the cart-pole's indices, or with ``action_dim`` continuous vectors of that width."""

    def __init__(self, algo, k: int, obs_dim: int, action_dim: int | None = None):
        self.algo, self.k, self.obs_dim, self.action_dim = algo, k, obs_dim, action_dim
        self.past: deque = deque(maxlen=max(k - 1, 0))
        self.last: tuple[np.ndarray, np.ndarray] | None = None

    def reset(self) -> None:
        self.past.clear()
        self.last = None

    def act(self, observation: np.ndarray) -> int:
        z = np.asarray(observation, np.float32)[: self.obs_dim]
        if self.k > 1 and self.last is not None:
            self.past.appendleft(self.last)
        width = N_ACTIONS if self.action_dim is None else self.action_dim
        blank = (np.zeros(self.obs_dim, np.float32), np.zeros(width, np.float32))
        older = list(self.past) + [blank] * (self.k - 1 - len(self.past))
        x = np.concatenate([z, *(np.concatenate(p) for p in older)])[None]
        if self.action_dim is not None:
            vec = np.asarray(self.algo.predict(x)[0], np.float32).reshape(self.action_dim)
            if self.k > 1:
                self.last = (z, vec)
            return vec
        action = int(self.algo.predict(x)[0])
        if self.k > 1:
            self.last = (z, np.eye(N_ACTIONS, dtype=np.float32)[action])
        return action
