"""Counted (maximum-likelihood plus priors) tabular MDP models estimated from transition samples."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import scipy.sparse as sp

__all__ = ["TabularModel", "estimate_model"]


@dataclass
class TabularModel:
    """A finite MDP with an implicit absorbing terminal state of value 0.

    counts: (S, A) int64 samples per pair. reward: (S, A) expected immediate reward.
    terminal_prob: (S, A) probability of moving to the absorbing terminal.
    transitions: CSR (S*A, S); row ``s * A + a`` holds P(s' | s, a) over non-terminal successors,
    so each row sums to ``1 - terminal_prob[s, a]``.
    """

    n_states: int
    n_actions: int
    counts: np.ndarray
    reward: np.ndarray
    terminal_prob: np.ndarray
    transitions: sp.csr_matrix

    def __post_init__(self) -> None:
        shape = (self.n_states, self.n_actions)
        for name in ("counts", "reward", "terminal_prob"):
            if np.shape(getattr(self, name)) != shape:
                raise ValueError(f"{name} must have shape {shape}, got {np.shape(getattr(self, name))}")
        if self.transitions.shape != (self.n_states * self.n_actions, self.n_states):
            raise ValueError(
                f"transitions must have shape {(self.n_states * self.n_actions, self.n_states)}, "
                f"got {self.transitions.shape}"
            )
        if not sp.issparse(self.transitions) or self.transitions.format != "csr":
            self.transitions = sp.csr_matrix(self.transitions)


def _int_array(value: Any, name: str) -> np.ndarray:
    arr = np.asarray(value)
    if arr.ndim != 1:
        raise ValueError(f"{name} must be 1-D, got shape {arr.shape}")
    if arr.size and not np.issubdtype(arr.dtype, np.integer):
        raise ValueError(f"{name} must hold integers, got dtype {arr.dtype}")
    return arr.astype(np.int64, copy=False)


# size: the model's settings as keyword arguments (min_count, failure_prior, rare, rare_reward,
# optimistic_value)
def estimate_model(
    s: Any,
    a: Any,
    r: Any,
    s_next: Any,
    terminal: Any,
    n_states: int,
    n_actions: int,
    min_count: int = 5,
    failure_prior: float = 0.02,
    rare: Literal["fail", "optimistic"] = "fail",
    rare_reward: float | None = None,
    optimistic_value: float = 0.0,
) -> TabularModel:
    """Estimate a :class:`TabularModel` from N transitions ``(s, a, r, s_next, terminal)`` (each (N,)).

    Let n be the samples of a pair, F its terminal ones, N(s') its non-terminal moves to s' and
    p = ``failure_prior``. A terminal transition goes to the absorbing terminal (its s_next is ignored).

    - Pairs with n >= ``min_count`` get p pseudo-counts of a failing transition with reward
      ``rare_reward``: terminal_prob = (F + p) / (n + p), P(s') = N(s') / (n + p),
      reward = (sum r + p * rare_reward) / (n + p).
    - Pairs with n < ``min_count`` (always including untried pairs) follow ``rare``:
      "fail" (default) makes them certain failure: reward ``rare_reward``, terminal_prob 1, no successors;
      "optimistic" makes them terminal with reward ``optimistic_value``, so Q(s, a) = optimistic_value
      exactly for every discount (R-max style; 0 is an upper bound on returns when rewards are <= 0,
      as on cart-pole; with positive rewards pass r_max / (1 - gamma)).

    ``rare_reward`` defaults to the minimum reward in the data. ``min_count=1, failure_prior=0`` gives
    the plain counted (maximum-likelihood) model, with untried pairs still failing.
    """
    n_states, n_actions = _check_settings(
        n_states, n_actions, min_count, failure_prior, rare, optimistic_value
    )
    s, a, r, s_next, terminal = _checked_transitions(s, a, r, s_next, terminal, n_states, n_actions)
    n = s.shape[0]
    if rare_reward is None:
        if n == 0:
            raise ValueError("rare_reward must be given when there are no transitions")
        rare_reward = float(r.min())
    elif not np.isfinite(rare_reward):
        raise ValueError("rare_reward must be finite")

    n_pairs = n_states * n_actions
    pair = s * n_actions + a
    counts = np.bincount(pair, minlength=n_pairs)
    fails = np.bincount(pair, weights=terminal, minlength=n_pairs)
    reward_sum = np.bincount(pair, weights=r, minlength=n_pairs)

    known = counts >= min_count
    denom = np.where(known, counts + failure_prior, 1.0)
    rare_value = rare_reward if rare == "fail" else optimistic_value
    reward = np.where(known, (reward_sum + failure_prior * rare_reward) / denom, rare_value)
    terminal_prob = np.where(known, (fails + failure_prior) / denom, 1.0)

    # Non-terminal successor counts of known pairs: unique (pair, s') keys come out sorted by pair.
    live = ~terminal & known[pair]
    keys, key_counts = np.unique(pair[live] * n_states + s_next[live], return_counts=True)
    rows = keys // n_states
    cols = keys - rows * n_states
    indptr = np.zeros(n_pairs + 1, dtype=np.int64)
    np.cumsum(np.bincount(rows, minlength=n_pairs), out=indptr[1:])
    data = key_counts / denom[rows]
    transitions = sp.csr_matrix((data, cols, indptr), shape=(n_pairs, n_states))
    transitions.has_sorted_indices = True

    return TabularModel(
        n_states=n_states,
        n_actions=n_actions,
        counts=counts.reshape(n_states, n_actions).astype(np.int64),
        reward=reward.reshape(n_states, n_actions),
        terminal_prob=terminal_prob.reshape(n_states, n_actions),
        transitions=transitions,
    )


def _check_settings(
    n_states: Any, n_actions: Any, min_count: Any, failure_prior: float, rare: str, optimistic_value: float
) -> tuple[int, int]:
    """ValueError for settings :func:`estimate_model` cannot use; the sizes as ints."""
    if isinstance(n_states, bool) or not isinstance(n_states, int | np.integer) or n_states < 1:
        raise ValueError(f"n_states must be a positive integer, got {n_states!r}")
    if isinstance(n_actions, bool) or not isinstance(n_actions, int | np.integer) or n_actions < 1:
        raise ValueError(f"n_actions must be a positive integer, got {n_actions!r}")
    if isinstance(min_count, bool) or not isinstance(min_count, int | np.integer) or min_count < 1:
        raise ValueError(f"min_count must be an integer >= 1, got {min_count!r}")
    if not (np.isfinite(failure_prior) and failure_prior >= 0):
        raise ValueError(f"failure_prior must be finite and >= 0, got {failure_prior!r}")
    if rare not in ("fail", "optimistic"):
        raise ValueError(f"rare must be 'fail' or 'optimistic', got {rare!r}")
    if not np.isfinite(optimistic_value):
        raise ValueError("optimistic_value must be finite")
    return int(n_states), int(n_actions)


def _checked_transitions(
    s: Any, a: Any, r: Any, s_next: Any, terminal: Any, n_states: int, n_actions: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The transitions as arrays of one length (integer states and actions in range, finite rewards, boolean
    terminals); ValueError otherwise."""
    s = _int_array(s, "s")
    a = _int_array(a, "a")
    s_next = _int_array(s_next, "s_next")
    r = np.asarray(r, dtype=np.float64)
    terminal = np.asarray(terminal)
    n = s.shape[0]
    for name, arr in (("a", a), ("r", r), ("s_next", s_next), ("terminal", terminal)):
        if arr.shape != (n,):
            raise ValueError(f"{name} must have shape ({n},) like s, got {arr.shape}")
    if terminal.dtype != np.bool_:
        if n and not np.all((terminal == 0) | (terminal == 1)):
            raise ValueError("terminal must be boolean (or 0/1)")
        terminal = terminal.astype(bool)
    if n:
        if s.min() < 0 or s.max() >= n_states:
            raise ValueError(f"s must lie in [0, {n_states})")
        if a.min() < 0 or a.max() >= n_actions:
            raise ValueError(f"a must lie in [0, {n_actions})")
        live_next = s_next[~terminal]
        if live_next.size and (live_next.min() < 0 or live_next.max() >= n_states):
            raise ValueError(f"s_next of non-terminal transitions must lie in [0, {n_states})")
        if not np.all(np.isfinite(r)):
            raise ValueError("r must be finite")
    return s, a, r, s_next, terminal
