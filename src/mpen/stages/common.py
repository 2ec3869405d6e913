"""What the planners share: the transitions of a file as records, the recalled states, and the policy
around a controller network."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path

import jax
import numpy as np

from mpen.data.failures import check_reward_signal
from mpen.data.io import DataError, Dataset
from mpen.data.transitions import Transitions
from mpen.deploy.controllers import Controller, NetworkController
from mpen.deploy.limits import MAX_ACTIONS, MAX_LAGS
from mpen.deploy.policy import Policy, RecallNet
from mpen.models.checkpoint import MPENModel
from mpen.models.recall import encode_transitions

Steps = Callable[[int, int], None]  # progress(done, total) of a planner's iterations or steps


def check_through_model(model: MPENModel, name: str, horizon: int, pessimism: float, members: bool) -> None:
    """The settings a planner through the model's networks shares (rcnn, mpc): ``horizon`` in [0, MAX_LAGS]
    (0: F+1), ``pessimism`` finite and >= 0 and only with ``members``, which needs the model's forecast
    members. ValueError naming the planner ``name``."""
    if not 0 <= horizon <= MAX_LAGS:
        raise ValueError(f"horizon must be in [1, {MAX_LAGS:,}] (0: F+1), got {horizon:,}")
    if pessimism < 0 or not np.isfinite(pessimism):
        raise ValueError(f"pessimism must be finite and >= 0, got {pessimism}")
    if pessimism and not members:
        raise ValueError(f"{name}.pessimism needs members (through every network of the model)")
    if members and model.forecast_members is None:
        raise ValueError(
            f"{name}.members needs a model fitted with restarts and a mean forecast (mpen fit --restarts K "
            "--forecast mean)"
        )


def recalled_states(model: MPENModel, data: Dataset, params: dict | None = None) -> np.ndarray:
    """The recalled state (N, state_dim) for every row of ``data``: the state for acting at that row
    (``params``: by another network of the model's shape, e.g. one of its forecast members)."""
    return np.asarray(encode_transitions(model, data.transitions, params), np.float64)


DEFAULT_LEVELS = (-1.0, 0.0, 1.0)  # per action dimension: the default action set {-1, 0, 1}^A


def centred_label_values(labels: Sequence[str]) -> np.ndarray | None:
    """Numeric action labels as their own values centred on the middle of their range (0, 1, 2 -> -1, 0, 1:
    the label of value 0 is the action without force), or None when a label is not a number (values that
    are not finite are returned as they come out, for the caller to refuse)."""
    try:
        values = np.asarray([float(n) for n in labels])
    except ValueError:
        return None
    return values - (values.min() + values.max()) / 2


def action_grid(levels: Sequence[float], action_dim: int) -> np.ndarray:
    """The product set levels^action_dim as a (K, action_dim) array, the first dimension slowest
    (index k = sum_d i_d * L^(A-1-d) with i_d the position of the level in dimension d)."""
    lv = np.asarray(levels, np.float64)
    if lv.ndim != 1 or len(lv) < 1 or not np.all(np.isfinite(lv)) or len(np.unique(lv)) != len(lv):
        raise ValueError(f"action levels must be distinct finite numbers, got {list(levels)}")
    if len(lv) ** action_dim > MAX_ACTIONS or len(lv) ** action_dim < 2:
        raise ValueError(
            f"{len(lv)} levels for {action_dim} action dimensions make {len(lv) ** action_dim:,} actions "
            f"(2 to {MAX_ACTIONS:,} allowed)"
        )
    mesh = np.meshgrid(*[lv] * action_dim, indexing="ij")
    return np.stack([m.reshape(-1) for m in mesh], axis=1)


def check_action_set(action_set: np.ndarray, action_dim: int) -> np.ndarray:
    """``action_set`` as a (K, action_dim) float64 array of distinct finite rows, 2 <= K <= MAX_ACTIONS."""
    a = np.asarray(action_set, np.float64)
    if a.ndim != 2 or a.shape[1] != action_dim or not 2 <= len(a) <= MAX_ACTIONS:
        raise ValueError(f"an action set must be 2 to {MAX_ACTIONS:,} actions of {action_dim} numbers")
    if not np.all(np.isfinite(a)) or len(np.unique(a, axis=0)) != len(a):
        raise ValueError("an action set must hold distinct, finite actions")
    return a


def planning_actions(
    model: MPENModel, data: Dataset, action_set: np.ndarray | None
) -> tuple[np.ndarray, np.ndarray | None]:
    """The action index of every row and the action set behind the indices (None for discrete models).

    Continuous actions are planned on a discrete set (default {-1, 0, 1}^A): every logged action counts as
    the set's nearest action (Euclidean), so action k's effect is estimated from the logged actions of its
    cell. The set must stay within the logged range of every action column (no extrapolation)."""
    t = data.transitions
    if model.discrete:
        if action_set is not None:
            raise ValueError("an action set is for models trained on continuous actions, not discrete ones")
        return t.action.astype(np.int64), None
    a_dim = model.config.action_dim
    aset = action_grid(DEFAULT_LEVELS, a_dim) if action_set is None else check_action_set(action_set, a_dim)
    logged = np.asarray(t.action, np.float64).reshape(t.n, a_dim)
    lo, hi = logged.min(0), logged.max(0)
    slack = 0.05 * np.maximum(hi - lo, 1e-12)
    outside = np.flatnonzero((aset.min(0) < lo - slack) | (aset.max(0) > hi + slack))
    if len(outside):
        d = int(outside[0])
        name = data.columns.action[d] if len(data.columns.action) > d else f"action {d}"
        raise ValueError(
            f"the action set leaves the logged range [{lo[d]:.4g}, {hi[d]:.4g}] of {name}: the model never "
            "saw such actions (choose levels inside the range)"
        )
    return nearest_action(logged, aset), aset


def nearest_action(actions: np.ndarray, action_set: np.ndarray) -> np.ndarray:
    """The index (N,) of the nearest action of ``action_set`` (K, A) to every row of ``actions`` (N, A)."""
    out = np.empty(len(actions), np.int64)
    for lo in range(0, len(actions), 65536):  # (chunk, K) distances at a time
        part = actions[lo : lo + 65536]
        d = ((part[:, None, :] - action_set[None, :, :]) ** 2).sum(-1)
        out[lo : lo + len(part)] = np.argmin(d, axis=1)
    return out


def n_actions(model: MPENModel, action_set: np.ndarray | None) -> int:
    """The controller's number of actions: the model's labels, or the action set's size."""
    return len(model.action_labels) if action_set is None else len(action_set)


def transition_records(
    t: Transitions, x: np.ndarray, action: np.ndarray | None = None
) -> dict[str, np.ndarray]:
    """The records (``x``, ``action``, ``reward``, ``x_next``, ``terminal``; see :mod:`mpen.rl.table`) of
    every row that has a successor or failed (a truncated episode's last row has neither and is left out).
    ``x``: one grid cell (N,) or one continuous state (N, D) per row; after a failure x_next is the row's own
    x (failures are absorbing). ``action``: the action index (N,) of every row (default: ``t.action``, the
    indices of discrete labels). Rows with one reward and no failure are refused (ValueError: nothing to
    plan on, :func:`mpen.data.failures.check_reward_signal`)."""
    check_reward_signal(t)
    keep = ~t.last_rows | t.terminal
    x_next = np.r_[x[1:], x[-1:]]
    failed = t.terminal.reshape(-1, *([1] * (x.ndim - 1)))
    x_next = np.where(failed, x, x_next)
    records = {
        "x": x[keep],
        "action": (t.action if action is None else action)[keep].astype(np.int64),
        "reward": t.reward[keep],
        "x_next": x_next[keep],
        "terminal": t.terminal[keep],
    }
    if len(records["x"]) == 0:
        raise DataError("no transitions to plan with (every episode has a single row)")
    return records


def model_summary(model: MPENModel) -> dict:
    """What a policy's meta records of the model it was planned with."""
    return {"best_epoch": model.meta.get("best_epoch"), "columns": model.meta.get("columns")}


def model_policy(
    model: MPENModel,
    data: Dataset,
    meta: dict,
    controller: Controller,
    action_set: np.ndarray | None = None,
) -> Policy:
    """The policy of ``controller`` (:mod:`mpen.deploy.controllers`) on the model's recall; its actions are
    the model's action labels, or the actions of ``action_set`` (continuous models); ``meta`` gets the
    data file's name."""
    return Policy(
        net=RecallNet.from_model(model),
        action_labels=None if action_set is not None else list(model.action_labels),
        action_set=action_set,
        obs_names=list(data.columns.obs),
        controller=controller,
        meta=meta | {"data_file": Path(data.path).name if data.path else None},
    )


def network_policy(
    model: MPENModel,
    data: Dataset,
    head: dict,
    meta: dict,
    action_set: np.ndarray | None = None,
    inputs: str = "state",
) -> Policy:
    """The policy of a controller network ``head`` on the model's recalled state (:func:`model_policy`);
    ``inputs``: what the network sees (:class:`mpen.deploy.controllers.NetworkController`)."""
    head = jax.tree.map(lambda v: np.asarray(v, np.float64), head)
    return model_policy(model, data, meta, NetworkController(head, inputs), action_set)
