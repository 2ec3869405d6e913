"""Transitions: the one in-memory form of logged or simulated plant data.

Row convention (as logged plants and gymnasium rollouts record them): row t holds the observation z_t made
at time t, the action a_t applied at t, the reward r_t of the transition t -> t+1 and ``terminal[t]``, true
when that transition ended in an absorbing failure. The rows of one episode are contiguous and in time
order; an episode that ends without a terminal row was truncated.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Transitions:
    """A batch of episodes in row convention (see module docstring)."""

    obs: np.ndarray  # (N, obs_dim) float
    action: np.ndarray  # (N,) int discrete labels in [0, n_actions), or (N, action_dim) float continuous
    reward: np.ndarray  # (N,) float
    terminal: np.ndarray  # (N,) bool
    episode: np.ndarray  # (N,) int, contiguous blocks

    def __post_init__(self) -> None:
        n = len(self.obs)
        if self.obs.ndim != 2:
            raise ValueError(f"obs must be 2-D (rows, observables), got shape {self.obs.shape}")
        for name in ("action", "reward", "terminal", "episode"):
            if len(getattr(self, name)) != n:
                raise ValueError(f"{name} has {len(getattr(self, name))} rows, obs has {n}")
        if self.reward.ndim != 1 or self.terminal.ndim != 1 or self.episode.ndim != 1:
            raise ValueError("reward, terminal and episode must be 1-D")
        if self.action.ndim not in (1, 2):
            raise ValueError(
                f"action must be 1-D (discrete) or 2-D (continuous), got shape {self.action.shape}"
            )
        if not np.all(np.isfinite(self.obs)):
            raise ValueError("obs contains NaN or inf")
        if not np.all(np.isfinite(self.reward)):
            raise ValueError("reward contains NaN or inf")
        if self.continuous_actions and not np.all(np.isfinite(self.action)):
            raise ValueError("action contains NaN or inf")
        starts = self.episode_starts
        if len(np.unique(self.episode[starts])) != len(starts):
            raise ValueError("the rows of each episode must be contiguous")
        ends = np.r_[starts[1:], n] - 1
        if np.any(self.terminal & ~np.isin(np.arange(n), ends)):
            raise ValueError("a terminal row must be the last row of its episode")

    @property
    def n(self) -> int:
        return len(self.obs)

    @property
    def obs_dim(self) -> int:
        return self.obs.shape[1]

    @property
    def continuous_actions(self) -> bool:
        return self.action.ndim == 2

    @property
    def episode_starts(self) -> np.ndarray:
        """Row index of the first row of every episode."""
        if self.n == 0:
            return np.zeros(0, dtype=np.int64)
        return np.flatnonzero(np.r_[True, self.episode[1:] != self.episode[:-1]])

    @property
    def last_rows(self) -> np.ndarray:
        """True on every episode's last row (N,)."""
        last = np.zeros(self.n, bool)
        if self.n:
            last[np.r_[self.episode_starts[1:], self.n] - 1] = True
        return last

    @property
    def position(self) -> np.ndarray:
        """Position of every row within its episode (0 at the episode's first row)."""
        starts = self.episode_starts
        lengths = np.diff(np.r_[starts, self.n])
        return np.arange(self.n) - np.repeat(starts, lengths)

    def select_episodes(self, keep: np.ndarray) -> Transitions:
        """The rows of the episodes whose ids are in ``keep``."""
        rows = np.isin(self.episode, keep)
        return Transitions(
            self.obs[rows], self.action[rows], self.reward[rows], self.terminal[rows], self.episode[rows]
        )

    @staticmethod
    def concatenate(parts: list[Transitions]) -> Transitions:
        """Join several batches, renumbering episodes so they stay distinct."""
        eps, offset = [], 0
        for p in parts:
            _, ep = np.unique(p.episode, return_inverse=True)
            eps.append(ep + offset)
            offset += int(ep.max()) + 1 if p.n else 0
        return Transitions(
            np.concatenate([p.obs for p in parts]),
            np.concatenate([p.action for p in parts]),
            np.concatenate([p.reward for p in parts]),
            np.concatenate([p.terminal for p in parts]),
            np.concatenate(eps),
        )
