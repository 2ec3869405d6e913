"""Training windows for the MPEN: past lags -P..0 as inputs, present and future lags 0..F as reward targets.

For the present row t (position i in its episode), past slot k = 0..P holds lag k-P:
  ``obs[:, k]``         the normalized observation z_{t+k-P},
  ``prev_action[:, k]`` the encoded action a_{t+k-P-1} that led to it,
  ``valid[:, k]``       1 where z_{t+k-P} exists in the episode.
Padding rule (identical in training and online recall): slots before the episode start hold zeros with
valid = 0, and the action before an episode's first observation is the zero vector. So the state for acting
at t summarizes every observation up to and including z_t and every action up to a_{t-1}.

Future slot j = 0..F holds the action a_{t+j}, the reward r_{t+j} and ``mask[:, j]``: 1 for the steps that
exist in the episode up to and including a terminal (failing) step, 0 after a failure or past the end of a
truncated episode. Masked steps add nothing to the loss.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mpen.data.transitions import Transitions


@dataclass(frozen=True)
class Normalizer:
    """Per-column standardization fitted on training data (stored with the model)."""

    mean: np.ndarray
    std: np.ndarray

    @classmethod
    def fit(cls, x: np.ndarray) -> Normalizer:
        x = np.asarray(x, dtype=np.float64)
        std = x.std(axis=0)
        return cls(x.mean(axis=0), np.where(std > 1e-8, std, 1.0))

    def __call__(self, x: np.ndarray) -> np.ndarray:
        return ((np.asarray(x, dtype=np.float64) - self.mean) / self.std).astype(np.float32)

    def inverse(self, x: np.ndarray) -> np.ndarray:
        return np.asarray(x, dtype=np.float64) * self.std + self.mean

    def to_dict(self) -> dict:
        return {"mean": np.atleast_1d(self.mean).tolist(), "std": np.atleast_1d(self.std).tolist()}

    @classmethod
    def from_dict(cls, d: dict) -> Normalizer:
        return cls(np.asarray(d["mean"], dtype=np.float64), np.asarray(d["std"], dtype=np.float64))


def encode_actions(action: np.ndarray, n_actions: int | None) -> np.ndarray:
    """One-hot for discrete actions (``n_actions`` given), float32 columns for continuous ones."""
    action = np.asarray(action)
    if n_actions is None:
        return action.astype(np.float32).reshape(len(action), -1)
    if action.ndim != 1 or np.any((action < 0) | (action >= n_actions)) or np.any(action != np.round(action)):
        raise ValueError(f"discrete actions must be integers in [0, {n_actions})")
    return np.eye(n_actions, dtype=np.float32)[action.astype(np.int64)]


@dataclass(frozen=True)
class Windows:
    """One MPEN training example per row of a Transitions batch (see module docstring)."""

    obs: np.ndarray  # (M, P+1, obs_dim) float32, normalized
    prev_action: np.ndarray  # (M, P+1, action_dim) float32
    valid: np.ndarray  # (M, P+1) float32
    future_action: np.ndarray  # (M, F+1, action_dim) float32
    reward: np.ndarray  # (M, F+1) float32, as given (normalize before if wanted); (M, F+1, Z) observations
    # z_{t+j} (normalized) for target="observation"
    mask: np.ndarray  # (M, F+1) float32
    episode: np.ndarray  # (M,) episode id of the present row
    observation: np.ndarray | None = None  # (M, F+1, Z) normalized z_{t+j} beside the rewards (aux targets)

    def __len__(self) -> int:
        return len(self.obs)

    def past(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return self.obs, self.prev_action, self.valid

    def take(self, rows: np.ndarray) -> Windows:
        return Windows(
            *(None if getattr(self, f) is None else getattr(self, f)[rows] for f in self.__dataclass_fields__)
        )


def make_windows(
    data: Transitions,
    past: int,
    future: int,
    normalizer: Normalizer,
    n_actions: int | None,
    reward_scale: tuple[float, float] = (0.0, 1.0),
    target: str = "reward",
    with_observation: bool = False,
) -> Windows:
    """Build one window per row of ``data`` without ever mixing two episodes.

    ``reward_scale = (offset, scale)`` maps the targets to (r - offset) / scale. ``target="observation"``
    puts the normalized observations z_{t+j} (j = 0..F, same mask) into ``reward`` instead of the rewards;
    ``with_observation`` puts them into ``observation`` beside the rewards (the auxiliary head's targets).
    """
    if target not in ("reward", "observation"):
        raise ValueError(f"unknown target {target!r}: use 'reward' or 'observation'")
    n = data.n
    pos = data.position
    start = np.arange(n) - pos
    length = np.repeat(np.diff(np.r_[data.episode_starts, n]), np.diff(np.r_[data.episode_starts, n]))
    obs = normalizer(data.obs)
    act = encode_actions(data.action, n_actions)

    lag = np.arange(-past, 1)  # past slots
    p_idx = np.arange(n)[:, None] + lag[None, :]
    p_valid = p_idx >= start[:, None]
    a_idx = p_idx - 1
    a_valid = a_idx >= start[:, None]
    w_obs = np.where(p_valid[..., None], obs[np.clip(p_idx, 0, n - 1)], 0.0).astype(np.float32)
    w_prev = np.where(a_valid[..., None], act[np.clip(a_idx, 0, n - 1)], 0.0).astype(np.float32)

    f_idx = np.arange(n)[:, None] + np.arange(future + 1)[None, :]
    inside = f_idx < (start + length)[:, None]
    f_clip = np.clip(f_idx, 0, n - 1)
    term = data.terminal[f_clip] & inside
    # a step is kept if it exists and no failure happened strictly before it within the window
    failed_before = np.cumsum(term, axis=1) - term > 0
    mask = inside & ~failed_before
    offset, scale = reward_scale
    z_future = (
        np.where(mask[..., None], obs[f_clip], 0.0).astype(np.float32)
        if target == "observation" or with_observation
        else None
    )
    if target == "observation":
        reward = z_future
    else:
        reward = np.where(mask, (data.reward[f_clip] - offset) / scale, 0.0).astype(np.float32)
    f_act = np.where(mask[..., None], act[f_clip], 0.0).astype(np.float32)
    return Windows(
        obs=w_obs,
        prev_action=w_prev,
        valid=p_valid.astype(np.float32),
        future_action=f_act,
        reward=reward,
        mask=mask.astype(np.float32),
        episode=data.episode.copy(),
        observation=z_future if with_observation and target == "reward" else None,
    )
