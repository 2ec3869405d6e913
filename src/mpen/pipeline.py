"""Your own data, end to end: the library functions behind `mpen fit`, `evaluate`, `encode` and `plan`.

    data = read_dataset("log.csv", Columns(obs=("x", "v"), action=("a",), reward="r", episode="run"))
    model = fit(data)                       # an MPENModel trained to predict present and future rewards
    report = evaluate(model, data)          # MSE and R^2 per horizon against two references
    states = encode(model, data)            # the recalled state for every row
    policy = plan(model, data)              # discretize, count, policy iteration: a deployable Policy
    policy = plan_nfq(model, data)          # or neural fitted Q iteration on the continuous state
    policy = plan_rcnn(model, data)         # or a policy trained through the MPEN (recurrent control)

Later commands read files with the column settings stored in the model (``model_columns``).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import jax
import numpy as np

from mpen.data.io import Columns, DataError, Dataset, read_dataset
from mpen.data.transitions import Transitions
from mpen.data.windows import Normalizer, Windows, make_windows
from mpen.experiments.protocol import TableConfig, fit_grid
from mpen.models.checkpoint import MPENModel
from mpen.models.mpen import MPENConfig, predict
from mpen.models.rcnn import ControlConfig, train_policies
from mpen.models.recall import encode_transitions
from mpen.models.training import TrainConfig, train_mpens
from mpen.policy import Policy, RecallNet
from mpen.rl import nfq as nfq_
from mpen.rl.nfq import NFQConfig
from mpen.rl.policy_iteration import policy_iteration
from mpen.rl.tabular import estimate_model

DEFAULT_BINS = 8  # per state dimension when TableConfig.bins is 0 (8**4 = 4,096 cells for a 4-D state)
MAX_TABLE_STATES = 2_000_000
Progress = Callable[[int, np.ndarray, np.ndarray], None]


def model_columns(model: MPENModel) -> Columns:
    """The column settings a model was trained with."""
    try:
        return Columns.from_dict(model.meta["columns"])
    except (KeyError, TypeError, ValueError) as e:
        raise ValueError(
            f"the model does not record its data columns ({e}); was it made by `mpen fit`?"
        ) from None


def read_for_model(path: str | Path, model: MPENModel, **overrides: Any) -> Dataset:
    """Read a file the way the model's training data was read (``overrides``: Columns fields to change; a
    model that records no columns needs at least obs, action and reward)."""
    given = {k: v for k, v in overrides.items() if v is not None}
    if "columns" not in model.meta and {"obs", "action", "reward"} <= set(given):
        cols = Columns(**given)
    else:
        cols = dataclasses.replace(model_columns(model), **given)
    if len(cols.obs) != model.config.obs_dim:
        raise DataError(f"the model takes {model.config.obs_dim} observation columns, got {len(cols.obs)}")
    if not model.discrete and len(cols.action) != model.config.action_dim:
        raise DataError(f"the model takes {model.config.action_dim} action columns, got {len(cols.action)}")
    return read_dataset(path, cols, action_labels=model.action_labels, continuous=not model.discrete)


def _n_actions(model: MPENModel) -> int | None:
    return len(model.action_labels) if model.discrete else None


# --------------------------------------------------------------------------------------------------------
# fit


def reward_scale(reward: np.ndarray) -> tuple[float, float]:
    """(offset, scale) that standardize the reward targets (scale 1 for a constant reward)."""
    r = np.asarray(reward, np.float64)
    offset, std = float(r.mean()), float(r.std())
    return offset, std if std > 1e-12 * max(1.0, abs(offset)) else 1.0


def _check_training(tcfg: TrainConfig) -> None:
    checks = [
        (tcfg.max_epochs >= 1, "max_epochs must be at least 1"),
        (tcfg.batch_size >= 1, "batch_size must be at least 1"),
        (tcfg.patience >= 1, "patience must be at least 1"),
        (tcfg.learning_rate > 0, "learning_rate must be positive"),
        (0.0 <= tcfg.val_fraction < 1.0, "val_fraction must be in [0, 1)"),
        (tcfg.grad_clip > 0, "grad_clip must be positive"),
    ]
    for ok, msg in checks:
        if not ok:
            raise ValueError(msg)


@dataclasses.dataclass(frozen=True)
class FitSetup:
    """Everything checked before training starts: the data used, the architecture and the settings."""

    data: Dataset  # without the skipped short episodes
    config: MPENConfig
    training: TrainConfig
    min_episode_length: int
    skipped_episodes: int


def prepare_fit(
    data: Dataset,
    network: Mapping[str, Any] | None = None,
    training: TrainConfig | None = None,
    min_episode_length: int | None = None,
    warn: Callable[[str], None] | None = None,
) -> FitSetup:
    """Check the settings; skip episodes shorter than ``min_episode_length`` (default P+1) with a warning."""
    training = training or TrainConfig()
    _check_training(training)
    action_dim = len(data.action_labels) if not data.continuous else data.transitions.action.shape[1]
    cfg = MPENConfig(obs_dim=data.transitions.obs_dim, action_dim=action_dim, **dict(network or {}))
    min_len = cfg.past + 1 if min_episode_length is None else int(min_episode_length)
    used = data.drop_short(min_len, warn)
    return FitSetup(used, cfg, training, min_len, data.n_episodes - used.n_episodes)


def train_prepared(setup: FitSetup, seed: int = 0, progress: Progress | None = None) -> MPENModel:
    """Train the MPEN of a :func:`prepare_fit` result; returns the best-validation model."""
    used, cfg, training = setup.data, setup.config, setup.training
    t = used.transitions
    norm = Normalizer.fit(t.obs)
    scale = reward_scale(t.reward)
    n_actions = None if used.continuous else len(used.action_labels)
    windows = make_windows(t, cfg.past, cfg.future, norm, n_actions, reward_scale=scale)
    (result,) = train_mpens([windows], cfg, training, [seed], progress)
    meta = {
        "columns": used.columns.to_dict(),
        "data": {
            "file": Path(used.path).name if used.path else None,
            "rows": int(t.n),
            "episodes": used.n_episodes,
            "skipped_episodes": setup.skipped_episodes,
            "terminal_rows": int(t.terminal.sum()),
        },
        "training": training.to_dict(),
        "seed": seed,
        "min_episode_length": setup.min_episode_length,
        "train_loss": result.train_loss,
        "val_loss": result.val_loss,
        "best_epoch": result.best_epoch,
    }
    params = jax.tree.map(np.asarray, result.params)
    return MPENModel(cfg, params, norm, used.action_labels, scale, meta)


def fit(
    data: Dataset,
    network: Mapping[str, Any] | None = None,
    training: TrainConfig | None = None,
    seed: int = 0,
    min_episode_length: int | None = None,
    progress: Progress | None = None,
    warn: Callable[[str], None] | None = None,
) -> MPENModel:
    """Train an MPEN on ``data`` to predict the present and future rewards; returns the best-validation model.

    network: MPENConfig fields other than obs_dim/action_dim (e.g. past, future, state_dim, hidden_dim).
    Episodes with fewer than ``min_episode_length`` rows (default: the past window, P+1) are skipped with a
    warning. Observations are standardized, and so are the reward targets (``reward_scale``), so rewards of
    any scale train alike. ``progress(epoch, best_val, active)`` is called after every epoch. Same seed, same
    model.
    """
    return train_prepared(prepare_fit(data, network, training, min_episode_length, warn), seed, progress)


# --------------------------------------------------------------------------------------------------------
# evaluate


@jax.jit
def _predict_batch(params, obs, prev_action, valid, future_action):
    return jax.vmap(predict, in_axes=(None, 0, 0, 0, 0))(params, obs, prev_action, valid, future_action)


def predict_rewards(model: MPENModel, w: Windows, chunk: int = 8192) -> np.ndarray:
    """Predicted rewards (M, F+1) in the reward's own units, in chunks of one shape (one compile)."""
    n = len(w)
    fields = (w.obs, w.prev_action, w.valid, w.future_action)
    out = []
    for i in range(0, n, chunk):
        m = min(chunk, n - i)
        pad = chunk - m if n > chunk else 0
        parts = [np.concatenate([x[i : i + m], np.zeros((pad, *x.shape[1:]), x.dtype)]) for x in fields]
        out.append(np.asarray(_predict_batch(model.params, *parts))[:m])
    offset, scale = model.reward_scale
    return np.concatenate(out).astype(np.float64) * scale + offset


def _ridge_features(w: Windows, lags: int, horizon: int) -> np.ndarray:
    """The last ``lags`` observations, actions before them and valid flags, plus the actions a_0..a_h."""
    k = min(lags, w.obs.shape[1])
    past = [w.obs[:, -k:].reshape(len(w), -1), w.prev_action[:, -k:].reshape(len(w), -1), w.valid[:, -k:]]
    return np.concatenate([*past, w.future_action[:, : horizon + 1].reshape(len(w), -1)], axis=1)


def _ridge_mse(x: np.ndarray, y: np.ndarray, alpha: float) -> float:
    """In-sample MSE of a ridge regression with an unpenalized intercept."""
    x = x.astype(np.float64)
    xm, ym = x.mean(0), y.mean()
    xc = x - xm
    coef = np.linalg.solve(xc.T @ xc + alpha * np.eye(x.shape[1]), xc.T @ (y - ym))
    return float(np.mean((y - ym - xc @ coef) ** 2))


def evaluate(
    model: MPENModel, data: Dataset, ridge_lags: int | None = None, ridge_alpha: float = 1.0
) -> dict:
    """Reward-prediction quality per horizon (present = 0, then each future step), in the reward's units.

    Each horizon uses the rows whose target exists (not past a failure or the end of an episode). References
    on the same rows: ``mse_mean`` predicts their mean (so r2 = 1 - mse / mse_mean), ``mse_ridge`` is an
    in-sample ridge regression on the last ``ridge_lags`` (default P+1) normalized observations and actions
    and the actions a_0..a_h the network is given.
    """
    cfg = model.config
    lags = cfg.past + 1 if ridge_lags is None else int(ridge_lags)
    if lags < 1:
        raise ValueError("ridge_lags must be at least 1")
    if not ridge_alpha >= 0:
        raise ValueError("ridge_alpha must be >= 0")
    t = data.transitions
    w = make_windows(t, cfg.past, cfg.future, model.obs_normalizer, _n_actions(model))
    w_past = (
        w
        if lags <= cfg.past + 1
        else make_windows(t, lags - 1, cfg.future, model.obs_normalizer, _n_actions(model))
    )
    pred = predict_rewards(model, w)
    horizons = []
    for h in range(cfg.future + 1):
        rows = w.mask[:, h] > 0
        n = int(rows.sum())
        entry: dict[str, Any] = {"horizon": h, "rows": n}
        if n == 0:
            entry.update({"mse": None, "r2": None, "mse_mean": None, "mse_ridge": None})
            horizons.append(entry)
            continue
        y = t.reward[np.flatnonzero(rows) + h]  # the target r_{t+h} of row t
        mse = float(np.mean((pred[rows, h] - y) ** 2))
        mse_mean = float(np.var(y))
        x = _ridge_features(w_past.take(np.flatnonzero(rows)), lags, h)
        entry.update(
            {
                "mse": mse,
                "r2": (1.0 - mse / mse_mean) if mse_mean > 0 else None,
                "mse_mean": mse_mean,
                "mse_ridge": _ridge_mse(x, y, ridge_alpha),
            }
        )
        horizons.append(entry)
    return {"rows": int(t.n), "episodes": data.n_episodes, "horizons": horizons}


# --------------------------------------------------------------------------------------------------------
# encode and plan


def encode(model: MPENModel, data: Dataset) -> np.ndarray:
    """The recalled state (N, state_dim) for every row of ``data``: the state for acting at that row."""
    return np.asarray(encode_transitions(model, data.transitions), np.float64)


def table_transitions(t: Transitions, cells: np.ndarray) -> dict[str, np.ndarray]:
    """(s, a, r, s_next, terminal) per row that has a successor or failed (a truncated episode's last row has
    neither and is left out). ``cells``: one grid cell (N,) or one continuous state (N, D) per row; after a
    failure s_next is the row's own s (failures are absorbing)."""
    n = t.n
    last = np.zeros(n, bool)
    last[np.r_[t.episode_starts[1:], n] - 1] = True
    keep = ~last | t.terminal
    s_next = np.r_[cells[1:], cells[-1:]]
    failed = t.terminal.reshape(-1, *([1] * (cells.ndim - 1)))
    s_next = np.where(failed, cells, s_next)
    return {
        "s": cells[keep],
        "a": t.action[keep].astype(np.int64),
        "r": t.reward[keep],
        "s_next": s_next[keep],
        "terminal": t.terminal[keep],
    }


def plan(model: MPENModel, data: Dataset, table: TableConfig | None = None) -> Policy:
    """Discretize the recalled states, estimate the tabular model, run policy iteration: a deployable Policy.

    The grid is fitted on ``data``'s recalled states (``table.method``: "fixed" means the robust uniform range
    for learned states, also "uniform", "sigma", "quantile"; ``bins`` 0 means 8 per dimension). Pairs tried
    fewer than ``min_count`` times count as certain failure, every other pair gets ``failure_prior``
    pseudo-counts of failure (see :func:`mpen.rl.tabular.estimate_model`).
    """
    table = table or TableConfig()
    _check_discrete(model)
    bins = table.bins or DEFAULT_BINS
    if bins < 2:
        raise ValueError(f"bins must be at least 2, got {bins}")
    if table.method not in ("fixed", "uniform", "sigma", "quantile"):
        raise ValueError(f"unknown method {table.method!r}: use fixed, uniform, sigma or quantile")
    n_states = bins**model.config.state_dim
    if n_states > MAX_TABLE_STATES:
        raise ValueError(
            f"{bins} bins per dimension of a {model.config.state_dim}-D state make {n_states:,} table "
            f"states; use fewer bins (at most {MAX_TABLE_STATES:,} states)"
        )
    t = data.transitions
    states = encode(model, data)
    grid = fit_grid(states, "partial", bins, table, use_mpen=True)
    cells = grid.transform(states)
    tr = table_transitions(t, cells)
    if len(tr["s"]) == 0:
        raise DataError("no transitions to plan with (every episode has a single row)")
    n_actions = len(model.action_labels)
    tab = estimate_model(
        tr["s"],
        tr["a"],
        tr["r"],
        tr["s_next"],
        tr["terminal"],
        grid.n_states,
        n_actions,
        min_count=table.min_count,
        failure_prior=table.failure_prior,
    )
    pi = policy_iteration(tab, gamma=table.gamma)
    d = grid.dims
    meta = {
        "table": dataclasses.asdict(table) | {"bins": bins},
        "transitions": len(tr["s"]),
        "visited_cells": len(np.unique(cells)),
        "known_pairs": int((tab.counts >= table.min_count).sum()),
        "cells": int(grid.n_states),
        "iterations": int(pi.iterations),
        "converged": bool(pi.converged),
        "data_file": Path(data.path).name if data.path else None,
        "model": {"best_epoch": model.meta.get("best_epoch"), "columns": model.meta.get("columns")},
    }
    return Policy(
        net=RecallNet.from_model(model),
        action_labels=list(model.action_labels),
        obs_names=list(data.columns.obs),
        edges=grid.edges,
        center=np.zeros(d) if grid.center is None else grid.center,
        rotation=np.eye(d) if grid.rotation is None else grid.rotation,
        table=pi.policy.astype(np.int64),
        q=pi.q,
        meta=meta,
    )


def _network_policy(model: MPENModel, data: Dataset, head: dict, meta: dict) -> Policy:
    return Policy(
        net=RecallNet.from_model(model),
        action_labels=list(model.action_labels),
        obs_names=list(data.columns.obs),
        meta=meta | {"data_file": Path(data.path).name if data.path else None},
        head=jax.tree.map(lambda v: np.asarray(v, np.float64), head),
    )


def _check_discrete(model: MPENModel) -> None:
    if not model.discrete:
        raise ValueError("plan needs discrete actions; this model was trained on continuous actions")


def plan_nfq(model: MPENModel, data: Dataset, nfq: NFQConfig | None = None, seed: int = 0) -> Policy:
    """Neural fitted Q iteration on the recalled (continuous) states: a Policy with a Q network.

    Rewards are divided by their largest magnitude for fitting (the greedy policy does not change under a
    positive scale). A truncated episode's last row has no successor and is left out; failures are absorbing.
    """
    nfq = nfq or NFQConfig()
    _check_discrete(model)
    t = data.transitions
    states = encode(model, data)
    tr = table_transitions(t, states)
    if len(tr["s"]) == 0:
        raise DataError("no transitions to plan with (every episode has a single row)")
    scale = float(np.max(np.abs(t.reward))) or 1.0
    rows = {
        "x": tr["s"],
        "x_next": tr["s_next"],
        "action": tr["a"],
        "reward": tr["r"] / scale,
        "terminal": tr["terminal"],
    }
    key = jax.random.PRNGKey(seed)[None]
    q = nfq_.init_batch(key, states.shape[1], len(model.action_labels), nfq)
    q = jax.tree.map(lambda v: v[0], nfq_.fit_q(nfq, q, [rows], key))
    meta = {
        "method": "nfq",
        "nfq": nfq.to_dict(),
        "transitions": len(tr["s"]),
        "reward_scale": scale,
        "model": {"best_epoch": model.meta.get("best_epoch"), "columns": model.meta.get("columns")},
    }
    return _network_policy(model, data, q, meta)


def plan_rcnn(model: MPENModel, data: Dataset, control: ControlConfig | None = None, seed: int = 0) -> Policy:
    """Recurrent control: a policy network trained through the frozen MPEN's future network (no plant
    interaction), started from the recalled states of ``data``."""
    control = control or ControlConfig()
    _check_discrete(model)
    states = encode(model, data).astype(np.float32)
    params = jax.tree.map(lambda v: np.asarray(v)[None], model.params)
    pi = train_policies(params, states[None], control, [seed], len(model.action_labels), model.config.future)
    pi = jax.tree.map(lambda v: np.asarray(v[0], np.float64), pi)
    s = model.config.state_dim
    head = {"mean": np.zeros(s), "std": np.ones(s), "layers": {"l0": pi["hid"], "l1": pi["out"]}}
    if "expand" in model.params:
        head["expand"] = model.params["expand"]
    meta = {
        "method": "rcnn",
        "rcnn": control.to_dict(),
        "start_states": len(states),
        "model": {"best_epoch": model.meta.get("best_epoch"), "columns": model.meta.get("columns")},
    }
    return _network_policy(model, data, head, meta)
