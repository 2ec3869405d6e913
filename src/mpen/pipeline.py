"""Your own data, end to end: the library functions behind `mpen fit`, `evaluate`, `encode` and `plan`.

    data = read_dataset("log.csv", Columns(obs=("x", "v"), action=("a",), reward="r", episode="run"))
    model = fit(data)                       # an MPENModel trained to predict present and future rewards
    report = evaluate(model, data)          # MSE and R^2 per horizon against two references
    states = encode(model, data)            # the recalled state for every row
    policy = plan(model, data)              # discretize, count, policy iteration: a deployable Policy
    policy = plan(model, data, "nfq")       # or neural fitted Q iteration on the continuous state
    policy = plan(model, data, "rcnn")      # or a policy trained through the MPEN (recurrent control)

Later commands read files with the column settings stored in the model (``model_columns``); ``evaluate``,
``encode`` and ``plan`` also take a DataFrame or a path and read it that way. The planners are the table
of :mod:`mpen.planners`. Settings that would exhaust
memory are refused before training (:func:`training_memory`, :mod:`mpen.deploy.limits`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import jax
import numpy as np
import pandas as pd

from mpen import planners
from mpen.data.io import Columns, DataError, Dataset, read_dataset
from mpen.data.windows import Normalizer, Windows, make_windows
from mpen.deploy.limits import MAX_LAGS, MAX_RIDGE_FEATURES, check_memory
from mpen.deploy.policy import Policy
from mpen.models.checkpoint import MPENModel
from mpen.models.mpen import MPENConfig, predict, windows_for
from mpen.models.noise_weights import inverse_variance_weights, local_noise_variance, weigh_targets
from mpen.models.training import TrainConfig, train_mpens
from mpen.presets import check_forecast, check_restarts, get_preset
from mpen.stages.common import Steps, recalled_states

Progress = Callable[[int, np.ndarray, np.ndarray], None]
History = Callable[[int, np.ndarray, np.ndarray], None]
SPLITS = ("auto", "validation", "train", "all")


def model_columns(model: MPENModel) -> Columns:
    """The column settings a model was trained with."""
    try:
        return Columns.from_dict(model.meta["columns"])
    except (KeyError, TypeError, ValueError) as e:
        raise ValueError(
            f"the model does not record its data columns ({e}); was it made by `mpen fit`?"
        ) from None


def columns_for_model(model: MPENModel, **overrides: Any) -> Columns:
    """The model's column mapping with ``overrides`` (Columns fields, None = keep) applied; a terminal
    column given replaces terminal-on-last and the other way round. A model that records no columns needs
    at least obs, action and reward."""
    given = {k: v for k, v in overrides.items() if v is not None}
    if given.get("terminal"):
        given.setdefault("terminal_on_last", False)
    if given.get("terminal_on_last"):
        given.setdefault("terminal", None)
        given["terminal"] = None
    if "columns" not in model.meta and {"obs", "action", "reward"} <= set(given):
        return Columns(**given)
    return dataclasses.replace(model_columns(model), **given)


def read_for_model(
    path: str | Path | pd.DataFrame, model: MPENModel, name: str | None = None, **overrides: Any
) -> Dataset:
    """Read a file (or a DataFrame) the way the model's training data was read (``overrides``: Columns
    fields to change, see :func:`columns_for_model`; ``name``: the file a DataFrame came from)."""
    cols = columns_for_model(model, **overrides)
    if len(cols.obs) != model.config.obs_dim:
        raise DataError(f"the model takes {model.config.obs_dim} observation columns, got {len(cols.obs)}")
    if not model.discrete and len(cols.action) != model.config.action_dim:
        raise DataError(f"the model takes {model.config.action_dim} action columns, got {len(cols.action)}")
    return read_dataset(path, cols, model.action_labels, continuous=not model.discrete, name=name)


def as_dataset(data: Dataset | str | Path | pd.DataFrame, model: MPENModel) -> Dataset:
    """``data`` itself, or a path or DataFrame read with the model's column mapping."""
    return data if isinstance(data, Dataset) else read_for_model(data, model)


def _n_actions(model: MPENModel) -> int | None:
    return len(model.action_labels) if model.discrete else None


# --------------------------------------------------------------------------------------------------------
# fit


def reward_scale(reward: np.ndarray) -> tuple[float, float]:
    """(offset, scale) that standardize the reward targets (scale 1 for a constant reward)."""
    r = np.asarray(reward, np.float64)
    offset, std = float(r.mean()), float(r.std())
    return offset, std if std > 1e-12 * max(1.0, abs(offset)) else 1.0


def _window_bytes(cfg: MPENConfig, n_rows: int, future: bool = True) -> int:
    """Bytes of the float32 windows of ``n_rows`` rows (inputs, and targets when ``future``), times three
    for the NumPy intermediates and the device copy."""
    z, a, p, f = cfg.obs_dim, cfg.action_dim, cfg.past + 1, cfg.future + 1
    out = (1 if cfg.target == "reward" else z) + (z if cfg.observation_weight else 0)
    per_row = p * (z + a + 1) + (f * (a + 1 + out) + 1 if future else 0)
    return 3 * 4 * n_rows * per_row


def training_memory(cfg: MPENConfig, training: TrainConfig, n_rows: int) -> int:
    """Estimated peak bytes of training an MPEN on ``n_rows`` rows: the windows, one minibatch's activations
    and gradients, the loss over all windows after each epoch, the weights with Adam's state, and with
    ``noise_window`` the ridge's inputs (float32, and two float64 copies while it is fitted)."""
    steps = cfg.past + cfg.future + 2
    width = cfg.width + cfg.reward_hidden + (cfg.mlp_hidden if cfg.connector == "mlp" else 0)
    batch = 4 * 4 * training.batch_size * steps * (width + cfg.obs_dim + cfg.action_dim)
    full = 2 * 4 * n_rows * steps * width
    ridge_inputs = noise_ridge_lags(cfg) * _ridge_lag_width(cfg) + cfg.action_dim  # + horizon 0's action
    ridge = 20 * n_rows * ridge_inputs if training.noise_window else 0
    return _window_bytes(cfg, n_rows) + batch + full + 6 * 4 * cfg.n_params + ridge


_check_memory = check_memory  # one memory check for every command (mpen.deploy.limits)


def _warn_constant(data: Dataset, warn: Callable[[str], None] | None) -> None:
    t, c = data.transitions, data.columns
    say = warn or (lambda m: None)
    if np.ptp(t.reward) == 0:
        say(
            f"reward column {c.reward!r} is constant ({t.reward[0]:g}) in the rows used: the model has "
            "nothing to predict and its state will carry no information"
        )
    flat = [name for name, col in zip(c.obs, t.obs.T, strict=True) if np.ptp(col) == 0]
    if flat:
        say(f"observation column(s) {', '.join(map(repr, flat))} are constant in the rows used")


@dataclasses.dataclass(frozen=True)
class FitSetup:
    """Everything checked before training starts: the data used, the architecture and the settings."""

    data: Dataset  # without the skipped short episodes
    config: MPENConfig
    training: TrainConfig
    min_episode_length: int
    skipped_episodes: int
    preset: str | None = None  # the named settings the others were taken from (mpen.presets)
    restarts: int = 1  # networks trained from different initializations; the best validation loss is kept
    forecast: str = "kept"  # the reward forecast: the kept restart's, or the "mean" of every restart's


def restart_seeds(seed: int, restarts: int) -> list[int]:
    """Initialization and minibatch seeds of ``restarts`` networks: ``seed`` itself first (so one restart is
    the plain fit), then seeds drawn from ``SeedSequence([seed, k])``."""
    return [seed] + [int(np.random.SeedSequence([seed, k]).generate_state(1)[0]) for k in range(1, restarts)]


def prepare_fit(
    data: Dataset,
    network: Mapping[str, Any] | None = None,
    training: TrainConfig | None = None,
    min_episode_length: int | None = None,
    warn: Callable[[str], None] | None = None,
    preset: str | None = None,
    restarts: int | None = None,
    forecast: str | None = None,
) -> FitSetup:
    """Check the settings; skip episodes shorter than ``min_episode_length`` (default P+1) with a warning.

    ``preset`` (a name in :data:`mpen.presets.PRESETS`): its network fields, overridden by ``network``, and
    its training settings unless ``training`` is given. ``restarts``, ``forecast``: see :func:`fit` (None:
    the preset's)."""
    named = get_preset(preset) if preset is not None else None
    restarts = (named or get_preset("default")).restarts_given(restarts)
    forecast = (named or get_preset("default")).forecast_given(forecast)
    check_restarts(restarts)
    check_forecast(forecast)
    if named is not None:
        network = named.network_settings(**dict(network or {}))
        training = training or named.train_config()
    training = training or TrainConfig()
    action_dim = len(data.action_labels) if not data.continuous else data.transitions.action.shape[1]
    cfg = MPENConfig(obs_dim=data.transitions.obs_dim, action_dim=action_dim, **dict(network or {}))
    min_len = cfg.past + 1 if min_episode_length is None else int(min_episode_length)
    used = data.drop_short(min_len, warn)
    networks = f" {restarts} networks" if restarts > 1 else ""
    _check_memory(
        restarts * training_memory(cfg, training, used.transitions.n),
        f"training{networks} on {used.transitions.n:,} rows with batch size {training.batch_size:,}",
        ("use fewer --restarts, " if restarts > 1 else "use ")
        + "a smaller --batch-size, --past, --future or --hidden-dim, or fewer rows",
    )
    _warn_constant(used, warn)
    skipped = data.n_episodes - used.n_episodes
    return FitSetup(used, cfg, training, min_len, skipped, preset, restarts, forecast)


def train_prepared(
    setup: FitSetup, seed: int = 0, progress: Progress | None = None, history: History | None = None
) -> MPENModel:
    """Train the MPEN of a :func:`prepare_fit` result; returns the best-validation model.

    ``history(epoch, train_loss, val_loss)`` gets every epoch's losses (arrays of ``setup.restarts``
    networks, one program). A training that diverges (non-finite loss or weights) is refused with a
    ValueError instead of a NaN model; with restarts, only when every restart diverged."""
    used, cfg, training = setup.data, setup.config, setup.training
    t = used.transitions
    norm = Normalizer.fit(t.obs)
    scale = reward_scale(t.reward)
    n_actions = None if used.continuous else len(used.action_labels)
    windows = windows_for(cfg, t, norm, n_actions, reward_scale=scale)
    noise = None
    if training.noise_window:
        windows, noise = noise_weighted(windows, t.episode_starts, cfg, training.noise_window)
    seeds = restart_seeds(seed, setup.restarts)
    same_split = [seed] * len(seeds)
    folds = list(range(len(seeds))) if training.val_split == "folds" else [0] * len(seeds)
    results = train_mpens(
        [windows] * len(seeds),
        cfg,
        training,
        seeds,
        progress,
        history=history,
        split_seeds=same_split,
        split_folds=folds,
    )
    finite = [_finite(r) for r in results]
    if not any(finite):
        bad = [i for i, v in enumerate(results[0].train_loss) if not np.isfinite(v)]
        at = f" (first non-finite loss at epoch {bad[0] + 1})" if bad else ""
        raise ValueError(f"training diverged{at}; use a smaller --learning-rate")
    scores = [r.val_loss[r.best_epoch] if ok else np.inf for r, ok in zip(results, finite, strict=True)]
    # shared validation episodes: the lowest validation loss; folds (losses on different episodes do not
    # compare): the first restart that trained, the plain fit's initialization and split
    trained = [i for i, ok in enumerate(finite) if ok]
    chosen = int(np.argmin(scores)) if training.val_split == "shared" else trained[0]
    result = results[chosen]
    in_forecast = trained if setup.forecast == "mean" and len(trained) > 1 else [chosen]
    held = [set(r.held_out) for r in results]
    unseen = set.intersection(*[held[i] for i in in_forecast])  # held out by every network of the forecast
    val_ids = [used.episode_ids[i] for i in sorted(unseen)]
    meta = _fit_meta(setup, seed, result, noise, val_ids)
    if setup.restarts > 1:  # which initialization was kept, and how the others did on the same episodes
        meta["restarts"] = {
            "seeds": seeds,
            "best_val_loss": [float(v) if np.isfinite(v) else None for v in scores],
            "best_epoch": [r.best_epoch for r in results],
            "chosen": chosen,
            **(
                {"validation_episodes": [[used.episode_ids[e] for e in sorted(h)] for h in held]}
                if training.val_split == "folds"
                else {}
            ),
        }
    params = jax.tree.map(np.asarray, result.params)
    members = None
    if setup.forecast == "mean" and len(trained) > 1:  # every restart that trained, in the forecast's mean
        members = jax.tree.map(
            lambda *ps: np.stack([np.asarray(p) for p in ps]), *[results[i].params for i in trained]
        )
        meta["forecast"] = {"method": "mean", "restarts": trained}
    return MPENModel(cfg, params, norm, used.action_labels, scale, meta, members)


def _fit_meta(setup: FitSetup, seed: int, result: Any, noise: Any, val_ids: list) -> dict:
    """What a fitted model's meta records of its data, settings and training (the restarts aside)."""
    used, training = setup.data, setup.training
    t = used.transitions
    return {
        "columns": used.columns.to_dict(),
        "data": {
            "file": Path(used.path).name if used.path else None,
            "rows": int(t.n),
            "episodes": used.n_episodes,
            "skipped_episodes": setup.skipped_episodes,
            "terminal_rows": int(t.terminal.sum()),
            "fingerprint": used.fingerprint,
        },
        # held out for early stopping by every network of the forecast (none: early stop on the training loss,
        # or restarts on folds whose mean forecast has seen every episode)
        "validation_episodes": val_ids,
        "training": training.to_dict(),
        **({"preset": setup.preset} if setup.preset is not None else {}),
        "seed": seed,
        "min_episode_length": setup.min_episode_length,
        "train_loss": result.train_loss,
        "val_loss": result.val_loss,
        "best_epoch": result.best_epoch,
        **({"noise_weights": noise} if noise is not None else {}),
    }


def _finite(result) -> bool:
    return bool(np.all(np.isfinite(result.train_loss))) and all(
        np.all(np.isfinite(v)) for v in jax.tree.leaves(result.params)
    )


def training_files(model: MPENModel) -> dict[str, bytes]:
    """metrics.csv (loss per epoch) and loss.png for a model directory, from the model's loss history."""
    from mpen.models.checkpoint import LOSS_FIGURE, METRICS
    from mpen.report import loss_png, metrics_csv

    m = model.meta
    args = (m["train_loss"], m["val_loss"], m["best_epoch"])
    return {METRICS: metrics_csv(*args), LOSS_FIGURE: loss_png(*args)}


# size: the library's keyword arguments, one per mpen fit setting
def fit(
    data: Dataset,
    network: Mapping[str, Any] | None = None,
    training: TrainConfig | None = None,
    seed: int = 0,
    min_episode_length: int | None = None,
    progress: Progress | None = None,
    warn: Callable[[str], None] | None = None,
    history: History | None = None,
    preset: str | None = None,
    restarts: int | None = None,
    forecast: str | None = None,
) -> MPENModel:
    """Train an MPEN on ``data`` to predict the present and future rewards; returns the best-validation model.

    network: MPENConfig fields other than obs_dim/action_dim (e.g. past, future, state_dim, hidden_dim).
    preset: named settings (:mod:`mpen.presets`, e.g. "plant"); ``network`` overrides its network fields,
    ``training`` (when given) replaces its training settings. Recorded in ``model.meta["preset"]``.
    Episodes with fewer than ``min_episode_length`` rows (default: the past window, P+1) are skipped with a
    warning. Observations are standardized, and so are the reward targets (``reward_scale``), so rewards of
    any scale train alike. ``progress(epoch, best_val, active)`` is called after every epoch. Same seed, same
    model. The validation episodes are recorded in ``model.meta["validation_episodes"]``.
    ``restarts`` > 1 trains that many networks from different initializations (one vmapped program, the same
    validation episodes; the first is the plain fit's) and keeps the one of lowest validation loss; all
    restarts' losses are in ``model.meta["restarts"]``; None: the preset's (``plant``: 4), else 1.
    ``forecast``: "kept" (the kept restart forecasts the rewards) or "mean" (the model also holds every
    restart's network, and its reward forecast, :func:`predict_rewards`, is their mean; its state, for
    encode and plan, stays the kept restart's); None: the preset's (``plant``: mean), else kept.
    """
    setup = prepare_fit(data, network, training, min_episode_length, warn, preset, restarts, forecast)
    return train_prepared(setup, seed, progress, history)


# --------------------------------------------------------------------------------------------------------
# evaluate


@jax.jit
def _predict_batch(params, obs, prev_action, valid, future_action):
    return jax.vmap(predict, in_axes=(None, 0, 0, 0, 0))(params, obs, prev_action, valid, future_action)


@jax.jit
def _predict_mean(members, obs, prev_action, valid, future_action):
    each = jax.vmap(_predict_batch, in_axes=(0, None, None, None, None))
    return each(members, obs, prev_action, valid, future_action).mean(axis=0)


def predict_rewards(model: MPENModel, w: Windows, chunk: int = 8192, members: bool = True) -> np.ndarray:
    """Predicted rewards (M, F+1) in the reward's own units, in chunks of one shape (one compile): the mean
    of the model's forecast networks where it has several (``mpen fit --forecast mean``; ``members=False``:
    the network of its state alone)."""
    n = len(w)
    fields = (w.obs, w.prev_action, w.valid, w.future_action)
    several = members and model.forecast_members is not None
    run, params = (_predict_mean, model.forecast_members) if several else (_predict_batch, model.params)
    out = []
    for i in range(0, n, chunk):
        m = min(chunk, n - i)
        pad = chunk - m if n > chunk else 0
        parts = [np.concatenate([x[i : i + m], np.zeros((pad, *x.shape[1:]), x.dtype)]) for x in fields]
        out.append(np.asarray(run(params, *parts))[:m])
    offset, scale = model.reward_scale
    return np.concatenate(out).astype(np.float64) * scale + offset


def _ridge_features(w: Windows, lags: int, horizon: int) -> np.ndarray:
    """The last ``lags`` observations, actions before them and valid flags, plus the actions a_0..a_h."""
    k = min(lags, w.obs.shape[1])
    past = [w.obs[:, -k:].reshape(len(w), -1), w.prev_action[:, -k:].reshape(len(w), -1), w.valid[:, -k:]]
    return np.concatenate([*past, w.future_action[:, : horizon + 1].reshape(len(w), -1)], axis=1)


def _ridge_fit(x: np.ndarray, y: np.ndarray, alpha: float) -> tuple[np.ndarray, float, np.ndarray]:
    """(input means, target mean, coefficients) of a ridge regression with an unpenalized intercept."""
    x = x.astype(np.float64)
    xm, ym = x.mean(0), float(np.mean(y))
    xc = x - xm
    coef = np.linalg.solve(xc.T @ xc + alpha * np.eye(x.shape[1]), xc.T @ (y - ym))
    return xm, ym, coef


def _ridge_sq_errors(x: np.ndarray, y: np.ndarray, alpha: float, fit_on: tuple | None = None) -> np.ndarray:
    """Per-row squared errors of a ridge regression on (x, y): in sample, or of the one fitted on
    ``fit_on`` = (x, y)."""
    xm, ym, coef = _ridge_fit(*(fit_on or (x, y)), alpha)
    return (y - ym - (x.astype(np.float64) - xm) @ coef) ** 2


def _ridge_lag_width(cfg: MPENConfig) -> int:
    """Inputs of :func:`_ridge_features` per lag: the observation, the action before it and a valid flag."""
    return cfg.obs_dim + cfg.action_dim + 1


def noise_ridge_lags(cfg: MPENConfig) -> int:
    """Lags of the noise weights' ridge: P+1, fewer where its inputs would pass MAX_RIDGE_FEATURES."""
    return min(cfg.past + 1, (MAX_RIDGE_FEATURES - cfg.action_dim) // _ridge_lag_width(cfg))


def noise_weighted(
    windows: Windows, episode_starts: np.ndarray, cfg: MPENConfig, window: int
) -> tuple[Windows, dict]:
    """The training windows with every reward target weighed by its estimated noise
    (:mod:`mpen.models.noise_weights`; the residuals are those of a horizon-0 ridge regression on the same
    inputs as evaluate's reference, P+1 lags, fitted on these rows), and the weights' percentiles."""
    if cfg.target != "reward":
        raise ValueError("noise_window weighs reward targets: it needs a network with target 'reward'")
    lags = noise_ridge_lags(cfg)
    sq = _ridge_sq_errors(_ridge_features(windows, lags, 0), windows.reward[:, 0], 1.0)
    w = inverse_variance_weights(local_noise_variance(sq, episode_starts, window))
    pct = np.percentile(w, [0, 5, 50, 95, 100])
    names = ("min", "p05", "median", "p95", "max")
    return weigh_targets(windows, w), {"ridge_lags": int(lags), **dict(zip(names, pct.tolist(), strict=True))}


def _ridge_mse(x: np.ndarray, y: np.ndarray, alpha: float, fit_on: tuple | None = None) -> float:
    """MSE of a ridge regression on (x, y): in sample, or of the one fitted on ``fit_on`` = (x, y)."""
    return float(np.mean(_ridge_sq_errors(x, y, alpha, fit_on)))


def select_split(model: MPENModel, data: Dataset, split: str = "auto") -> tuple[Dataset, str, str]:
    """The episodes of ``data`` to score, the split's name and a one-line description of the rows.

    "validation" / "train": the episodes ``fit`` held out / trained on; only for the model's training data
    (same content). "all": every row. "auto": validation on the training data when the model has validation
    episodes, else all."""
    if split not in SPLITS:
        raise ValueError(f"split must be one of {', '.join(SPLITS)}, got {split!r}")
    meta = model.meta
    recorded = (meta.get("data") or {}).get("fingerprint") if isinstance(meta.get("data"), dict) else None
    is_training = bool(recorded) and recorded == data.fingerprint
    val_ids = meta.get("validation_episodes")
    known = isinstance(val_ids, list)
    where = "the model's training data" if is_training else "data other than the model's training data"
    if split == "auto":
        split = "validation" if is_training and known and val_ids else "all"
    if split == "all":
        why = "" if not is_training else " (the model has no validation episodes)" if not val_ids else ""
        text = f"all {data.transitions.n:,} rows ({data.n_episodes:,} episodes) of {where}{why}"
        return data, "all", text
    if not is_training:
        raise ValueError(
            f"--split {split} needs the model's training data; this is other data (use --split all)"
        )
    if not known:
        raise ValueError("the model records no validation episodes (fit with an older mpen); use --split all")
    held = {(type(v), v) for v in val_ids}
    is_val = np.array([(type(e), e) in held for e in data.episode_ids], bool)
    if split == "validation":
        if not is_val.any():
            raise ValueError("the model has no validation episodes (one episode, or val_fraction 0)")
        keep = np.flatnonzero(is_val)
    else:
        min_len = int(meta.get("min_episode_length", 0) or 0)
        keep = np.flatnonzero(~is_val & (data.episode_lengths() >= min_len))
    sub = data.select(keep)
    text = f"the {len(keep):,} {split} episodes ({sub.transitions.n:,} rows) of {where}"
    return sub, split, text


def check_ridge(model: MPENModel, ridge_lags: int | None, ridge_alpha: float) -> int:
    """The ridge reference's lags (default P+1), bounded so its inputs stay below MAX_RIDGE_FEATURES."""
    cfg = model.config
    lags = cfg.past + 1 if ridge_lags is None else int(ridge_lags)
    if not 1 <= lags <= MAX_LAGS + 1:
        raise ValueError(f"ridge_lags must be in [1, {MAX_LAGS + 1:,}], got {lags:,}")
    features = lags * (cfg.obs_dim + cfg.action_dim + 1) + (cfg.future + 1) * cfg.action_dim
    if features > MAX_RIDGE_FEATURES:
        raise ValueError(
            f"the ridge reference would have {features:,} inputs (limit {MAX_RIDGE_FEATURES:,}); "
            "use fewer --ridge-lags"
        )
    if not 0 <= ridge_alpha < np.inf:
        raise ValueError("ridge_alpha must be >= 0 and finite")
    return lags


def evaluate(
    model: MPENModel,
    data: Dataset | str | Path | pd.DataFrame,
    ridge_lags: int | None = None,
    ridge_alpha: float = 1.0,
    split: str = "all",
    ridge_train: Dataset | str | Path | pd.DataFrame | None = None,
) -> dict:
    """Reward-prediction quality per horizon (present = 0, then each future step), in the reward's units.

    Each horizon uses the rows whose target exists (not past a failure or the end of an episode). References
    on the same rows: ``mse_mean`` predicts their mean (so r2 = 1 - mse / mse_mean), ``mse_ridge`` is an
    in-sample ridge regression on the last ``ridge_lags`` (default P+1) normalized observations and actions
    and the actions a_0..a_h the network is given: fitted on the very rows it scores, so an optimistic
    reference. With ``ridge_train`` (e.g. the model's training file), ``mse_ridge_train`` is the same ridge
    fitted on those rows and scored on these: an honest out-of-sample reference. ``split`` picks the
    episodes (:func:`select_split`); the report says which (``split``, ``scored``).
    """
    cfg = model.config
    lags = check_ridge(model, ridge_lags, ridge_alpha)
    data, split, scored = select_split(model, as_dataset(data, model), split)
    t = data.transitions
    wide = dataclasses.replace(cfg, past=max(cfg.past, lags - 1))
    _check_memory(2 * _window_bytes(wide, t.n), f"evaluating {t.n:,} rows", "evaluate fewer rows at a time")
    w = windows_for(cfg, t, model.obs_normalizer, _n_actions(model), target="reward")
    w_past = (
        w
        if lags <= cfg.past + 1
        else make_windows(t, lags - 1, cfg.future, model.obs_normalizer, _n_actions(model))
    )
    fit_rows = None
    if ridge_train is not None:
        tr = as_dataset(ridge_train, model).transitions
        _check_memory(
            _window_bytes(wide, tr.n), f"fitting the ridge on {tr.n:,} rows", "use a smaller --ridge-train"
        )
        fit_rows = (tr, make_windows(tr, lags - 1, cfg.future, model.obs_normalizer, _n_actions(model)))
    pred = predict_rewards(model, w)
    alone = predict_rewards(model, w, members=False) if model.forecast_members is not None else None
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
        if alone is not None:  # the network whose state encode and plan use, on its own
            entry["mse_state_network"] = float(np.mean((alone[rows, h] - y) ** 2))
        if fit_rows is not None:
            tr, w_tr = fit_rows
            keep = np.flatnonzero(w_tr.mask[:, h] > 0)
            on = (_ridge_features(w_tr.take(keep), lags, h), tr.reward[keep + h]) if len(keep) else None
            entry["mse_ridge_train"] = None if on is None else _ridge_mse(x, y, ridge_alpha, on)
        horizons.append(entry)
    return {
        "rows": int(t.n),
        "episodes": data.n_episodes,
        "split": split,
        "scored": scored,
        "horizons": horizons,
    }


# --------------------------------------------------------------------------------------------------------
# encode and plan


def _check_encoding(model: MPENModel, data: Dataset) -> None:
    n = data.transitions.n
    _check_memory(_window_bytes(model.config, n, future=False), f"encoding {n:,} rows", "use fewer rows")


def encode(model: MPENModel, data: Dataset | str | Path | pd.DataFrame) -> np.ndarray:
    """The recalled state (N, state_dim) for every row of ``data``: the state for acting at that row."""
    data = as_dataset(data, model)
    _check_encoding(model, data)
    return recalled_states(model, data)


def plan(
    model: MPENModel,
    data: Dataset | str | Path | pd.DataFrame,
    method: str = "table",
    settings: Any = None,
    seed: int = 0,
    progress: Steps | None = None,
    action_set: np.ndarray | None = None,
    observation: bool = False,
) -> Policy:
    """A deployable policy by planner ``method`` of :data:`mpen.planners.PLANNERS` ("table" or one of its
    grid rules "fixed", "uniform", "sigma", "quantile"; "nfq"; "rcnn"; "mpc"; "lqr") with its ``settings``
    (default: the planner's), from ``data`` (a Dataset, or a path or DataFrame read with the model's column
    mapping). ``seed`` fixes the nfq / rcnn network; ``progress(done, total)`` follows their iterations or
    steps. A model trained on continuous actions is planned on a discrete ``action_set`` (K, A) (default
    {-1, 0, 1}^A; every method but lqr): the policy emits the chosen action's vector. ``observation`` (nfq):
    the Q network sees the current observation beside the recalled state."""
    planners.resolve(method)  # an unknown method fails before the data is read
    data = as_dataset(data, model)
    _check_encoding(model, data)
    return planners.plan(model, data, method, settings, seed, progress, action_set, observation)
