"""What a regulator should keep at its set-point, read from the log: the observation columns that the
actions move (:func:`action_response`), each weighted by Bryson's rule on the spread the log shows and held
at the log's median (:func:`infer_regulation`).

An observable responds to the actions when the actions of the last few steps explain part of its change
over those steps beyond what the current observation explains (a linear fit either way): the plant's own
quantities respond, observables the plant does not drive (distractors, disturbances) do not. Bryson's rule
weighs each regulated column by one over the square of its largest acceptable deviation, here the
deviation from the median that the log exceeds in 1 % of its rows.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mpen.data.transitions import Transitions
from mpen.deploy.limits import check_memory

RESPONSE_STEPS = 4  # steps over which an action's effect is looked for (a position shows it after two)
RESPONSE_THRESHOLD = 0.05  # share of a column's unexplained change the actions must explain
SPREAD_QUANTILE = 0.99  # the deviation from the median exceeded in 1 % of rows: the column's scale
MAX_WINDOWS = 100_000  # windows the response is measured on (evenly spaced beyond this many)


@dataclass(frozen=True)
class Regulation:
    """The regulated columns with their weights and set-points, and why each column was or was not
    chosen (its response to the actions, for every observation column)."""

    columns: tuple[str, ...]
    weights: tuple[float, ...]
    setpoints: tuple[float, ...]
    response: dict[str, float]  # every observation column -> share of its change the actions explain

    def describe(self) -> str:
        """One line: what is regulated, with weights and set-points, and the columns left out."""
        kept = ", ".join(
            f"{c} (weight {w:.3g}, set-point {s:.3g})"
            for c, w, s in zip(self.columns, self.weights, self.setpoints, strict=True)
        )
        left = len(self.response) - len(self.columns)
        return f"regulating the columns the actions move: {kept}" + (
            f"; {left} column{'s' if left != 1 else ''} left out (the actions explain under "
            f"{RESPONSE_THRESHOLD:.0%} of their change)"
            if left
            else ""
        )


def _levels(t: Transitions, n_actions: int | None) -> np.ndarray | None:
    """The action labels beyond the first (the one-hot features of discrete actions); None for continuous
    actions, whose vectors are the features."""
    if t.continuous_actions:
        return None
    return np.arange(1, int(n_actions if n_actions is not None else t.action.max() + 1))


def _action_features(t: Transitions, rows: np.ndarray, levels: np.ndarray | None) -> np.ndarray:
    """The actions of ``rows`` as regression features: one-hot on ``levels`` (discrete), or the action
    vectors (continuous)."""
    if levels is None:
        return np.asarray(t.action[rows], np.float64).reshape(len(rows), -1)
    return (t.action[rows][:, None] == levels[None, :]).astype(np.float64)


def action_response(t: Transitions, n_actions: int | None = None, steps: int = RESPONSE_STEPS) -> np.ndarray:
    """Per observation column, the share of its change over ``steps`` steps that the actions of those steps
    explain beyond the current observation (partial R^2 of two least-squares fits; 0 for a column that does
    not change). Only windows inside one episode count (at most :data:`MAX_WINDOWS`, evenly spaced); the
    rows' failures do not matter. ValueError when the fits would pass the memory limit."""
    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    n = t.n
    start = np.arange(max(n - steps, 0))
    start = start[t.episode[start + steps] == t.episode[start]] if len(start) else start
    levels = _levels(t, n_actions)
    per_step = np.asarray(t.action).reshape(t.n, -1).shape[1] if levels is None else len(levels)
    n_features = 1 + t.obs_dim + steps * per_step
    if len(start) <= 2 * n_features:
        raise ValueError(
            f"too few rows to tell which observables the actions move ({len(start):,} windows of {steps} "
            f"steps inside episodes for {n_features:,} regressors)"
        )
    start = start[:: -(-len(start) // MAX_WINDOWS)]  # at most MAX_WINDOWS, evenly spaced
    # the two design matrices, the changes and their residuals, and lstsq's copies of each
    need = 8 * len(start) * (4 * n_features + 6 * t.obs_dim)
    check_memory(need, "telling which observables the actions move", "name the columns instead of auto")
    obs = np.asarray(t.obs, np.float64)
    base = np.column_stack([np.ones(len(start)), obs[start]])
    acts = np.column_stack([_action_features(t, start + j, levels) for j in range(steps)])
    full = np.column_stack([base, acts])
    change = obs[start + steps] - obs[start]
    left0 = change - base @ np.linalg.lstsq(base, change, rcond=None)[0]
    left1 = change - full @ np.linalg.lstsq(full, change, rcond=None)[0]
    v0, v1 = left0.var(axis=0), left1.var(axis=0)
    scale = np.maximum(np.abs(change).max(axis=0), 1e-300) ** 2
    moving = v0 > 1e-12 * scale  # a column whose change the observation explains fully has none left
    out = np.zeros(t.obs_dim)
    out[moving] = np.clip(1.0 - v1[moving] / v0[moving], 0.0, 1.0)
    return out


def responding_columns(
    t: Transitions, columns: tuple[str, ...] | list[str], n_actions: int | None = None
) -> tuple[tuple[int, ...], str]:
    """The indices of the columns whose response to the actions (:func:`action_response`) is at least
    :data:`RESPONSE_THRESHOLD`, and one line that names them and how many were left out. ValueError when
    none responds (then the columns must be named)."""
    columns = tuple(columns)
    keep = _responding(action_response(t, n_actions), columns, "name the columns")
    left = t.obs_dim - len(keep)
    why = "the actions move: " + ", ".join(columns[i] for i in keep)
    if left:
        why += (
            f" ({left} column{'s' if left != 1 else ''} left out: the actions explain under "
            f"{RESPONSE_THRESHOLD:.0%} of their change)"
        )
    return keep, why


def _responding(response: np.ndarray, columns: tuple[str, ...], hint: str) -> tuple[int, ...]:
    if len(columns) != len(response):
        raise ValueError(f"{len(columns)} column names for {len(response)} observation columns")
    keep = tuple(i for i in range(len(response)) if response[i] >= RESPONSE_THRESHOLD)
    if not keep:
        best = int(np.argmax(response))
        raise ValueError(
            "no observation column responds to the actions in this log (the most: "
            f"{columns[best]!r}, {response[best]:.1%} of its change): {hint}"
        )
    return keep


def infer_regulation(
    t: Transitions, columns: tuple[str, ...] | list[str], n_actions: int | None = None
) -> Regulation:
    """The regulation the log suggests: the columns that respond to the actions
    (:func:`responding_columns`), each at its median over the log with weight 1 / s^2, s the
    :data:`SPREAD_QUANTILE` quantile of its deviation from the median (a column the log holds constant is
    left out). ValueError when no column responds (then the columns to regulate must be named)."""
    columns = tuple(columns)
    response = action_response(t, n_actions)
    keep = _responding(response, columns, "name what to regulate, --regulate COLUMN=WEIGHT,...")
    obs = np.asarray(t.obs, np.float64)
    median = np.median(obs, axis=0)
    spread = np.quantile(np.abs(obs - median), SPREAD_QUANTILE, axis=0)
    keep = tuple(i for i in keep if spread[i] > 0)
    return Regulation(
        columns=tuple(columns[i] for i in keep),
        weights=tuple(float(1.0 / spread[i] ** 2) for i in keep),
        setpoints=tuple(float(median[i]) for i in keep),
        response={c: float(r) for c, r in zip(columns, response, strict=True)},
    )
