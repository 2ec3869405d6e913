"""Training MPENs: Adam on the masked reward loss, minibatches, a validation split by episode, early stopping.

Many networks (one per trial or seed) train as one jitted, vmapped program: each has its own data, split,
initialization and early-stopping state, so a network's result does not depend on which others share the
batch.
"""

from __future__ import annotations

import functools
import threading
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax

from mpen.data.windows import Windows
from mpen.models import mpen as net
from mpen.models.settings import LR_SCHEDULES, TrainConfig

BATCH_FIELDS = ("obs", "prev_action", "valid", "future_action", "reward", "mask")
NOISE_STREAM = 0x7FFFFFFF  # fold_in data of the input noise's key (row keys use the row index)
TRAINING_VERSION = 2  # bump when a change to training alters the networks it produces (cache keys use it)


@dataclass
class TrainResult:
    """One trained network: the best-validation weights and the loss history."""

    params: dict
    train_loss: list[float]
    val_loss: list[float]
    best_epoch: int
    # the windows' episode values held out for early stopping (empty: early-stopped on the training loss)
    held_out: tuple[int, ...] = ()


def split_by_episode(episode: np.ndarray, val_fraction: float, seed: int, fold: int = 0) -> np.ndarray:
    """Boolean mask of validation rows: whole episodes, drawn at random until ``val_fraction`` of the rows.

    ``fold`` k holds out the k-th block of as many episodes in the same random order (wrapping around), so
    folds 0, 1, .. of one seed hold out different episodes; fold 0 is the plain split."""
    ids, counts = np.unique(episode, return_counts=True)
    if len(ids) < 2 or val_fraction <= 0:
        return np.zeros(len(episode), dtype=bool)
    order = np.random.default_rng(seed).permutation(len(ids))
    cum = np.cumsum(counts[order])
    n_val = max(1, int(np.searchsorted(cum, val_fraction * len(episode))) + 1)
    n_val = min(n_val, len(ids) - 1)
    held = order[(int(fold) * n_val + np.arange(n_val)) % len(ids)]
    return np.isin(episode, ids[held])


def steps_per_epoch(tcfg: TrainConfig, n_train_max: int) -> int:
    """Minibatch updates per epoch of the network with the most training rows."""
    return max(1, -(-n_train_max // tcfg.batch_size))


def schedule(tcfg: TrainConfig, steps: int) -> float | optax.Schedule:
    """The step size, or its schedule over ``steps`` updates per epoch (see ``TrainConfig.lr_schedule``)."""
    if tcfg.lr_schedule == "constant":
        return tcfg.learning_rate
    if tcfg.lr_schedule == "cosine":
        total = max(1, tcfg.max_epochs * steps)
        return optax.cosine_decay_schedule(tcfg.learning_rate, total, alpha=tcfg.final_lr)
    raise ValueError(f"unknown lr_schedule {tcfg.lr_schedule!r}: use {' or '.join(LR_SCHEDULES)}")


def horizon_weights(tcfg: TrainConfig, n_horizons: int) -> jax.Array | None:
    """The loss weight of each horizon 0..F (``TrainConfig.horizon_decay``); None when all are 1."""
    if tcfg.horizon_decay == 1.0:
        return None
    return jnp.asarray(tcfg.horizon_decay, jnp.float32) ** jnp.arange(n_horizons, dtype=jnp.float32)


def _optimizer(tcfg: TrainConfig, steps: int = 1) -> optax.GradientTransformation:
    lr = schedule(tcfg, steps)
    if tcfg.optimizer == "adam":
        opt = optax.adam(lr) if tcfg.weight_decay == 0 else optax.adamw(lr, weight_decay=tcfg.weight_decay)
    elif tcfg.optimizer == "sgd":
        opt = optax.sgd(lr, momentum=0.9)
        if tcfg.weight_decay:
            opt = optax.chain(optax.add_decayed_weights(tcfg.weight_decay), opt)
    else:
        raise ValueError(f"unknown optimizer {tcfg.optimizer!r}: use 'adam' or 'sgd'")
    return optax.chain(optax.clip_by_global_norm(tcfg.grad_clip), opt)


def init_train_state(tcfg: TrainConfig, params: dict, steps: int = 1) -> Any:
    """The optimizer state of one network; with ``weight_average`` also the average of the weights and the
    number of updates it has seen: ``(optimizer state, average, count)``."""
    state = _optimizer(tcfg, steps).init(params)
    return (state, params, jnp.zeros((), jnp.float32)) if tcfg.weight_average else state


def evaluated_weights(tcfg: TrainConfig, params: dict, state: Any) -> dict:
    """The weights that are validated and kept: the average with ``weight_average``, else ``params``."""
    return state[1] if tcfg.weight_average else params


def _stack(datasets: list[Windows], capacity: int = 0) -> tuple[dict, int]:
    """Stack equal-shaped window sets along a leading trial axis, padding shorter ones (and all of them to
    ``capacity`` rows) with zero weight."""
    m = max(capacity, max(len(w) for w in datasets))
    out = {}
    aux = all(w.observation is not None for w in datasets)
    for f in BATCH_FIELDS + (("observation",) if aux else ()):
        arrs = []
        for w in datasets:
            a = getattr(w, f)
            pad = np.zeros((m - len(a), *a.shape[1:]), dtype=a.dtype)
            arrs.append(np.concatenate([a, pad]))
        out[f] = jnp.asarray(np.stack(arrs))
    return out, m


@functools.lru_cache(maxsize=32)
def make_epoch_fn(
    tcfg: TrainConfig,
    n_rows: int,
    n_train_max: int,
    input_clip: float = 0.0,
    observation_weight: float = 0.0,
    observation_columns: tuple[int, ...] = (),
) -> Callable:
    """A jitted, trial-vmapped function: one epoch of minibatch updates plus the validation loss.

    ``fn(params, opt_state, data, train_w, val_idx, val_wt, key)`` returns the new weights and optimizer
    state, the epoch's training loss (over its minibatches, each taken before its update) and the
    validation loss over the rows ``val_idx`` (any equal count per trial) weighted by ``val_wt`` (0 on
    padding): only those rows are recalled, not the whole data set.
    Cached, so trainings of equal shape (repeated fits, retraining rounds, tests) compile once. With
    ``tcfg.input_noise`` every minibatch's valid past observations get fresh Gaussian noise (then the
    network's ``input_clip``, as at recall). With ``observation_weight`` the loss (training and
    validation) includes the auxiliary head's observation error (:func:`mpen.models.mpen.masked_sq_error`).
    With ``tcfg.weight_average`` the optimizer state is that of :func:`init_train_state` and the validation
    loss is the weight average's."""
    n_steps = steps_per_epoch(tcfg, n_train_max)
    opt = _optimizer(tcfg, n_steps)
    bs = tcfg.batch_size
    noise = float(tcfg.input_noise)
    fields = BATCH_FIELDS + (("observation",) if observation_weight else ())

    def loss_fn(params, batch, weight, hw):
        se, w = net.masked_sq_error(params, batch, weight, hw, observation_weight, observation_columns)
        return se / jnp.maximum(w, 1.0), (se, w)

    decay = float(tcfg.weight_average)

    def one_trial(params, opt_state, data, train_w, val_idx, val_wt, key):
        hw = horizon_weights(tcfg, data["mask"].shape[-1])
        opt_state, avg, count = opt_state if decay else (opt_state, None, None)
        # Train rows first in random order, then the others (weight 0 in the train loss). Each row's sort key
        # depends only on its own index, and steps past this trial's own number of minibatches leave the
        # weights and the optimizer untouched, so a network's result does not depend on its batch partners.
        row_keys = jax.vmap(lambda i: jax.random.uniform(jax.random.fold_in(key, i)))(jnp.arange(n_rows))
        perm = jnp.argsort(row_keys + 2.0 * (train_w <= 0))
        idx = (
            perm[: n_steps * bs].reshape(n_steps, bs)
            if n_rows >= n_steps * bs
            else jnp.resize(perm, (n_steps, bs))
        )
        own_steps = jnp.ceil(jnp.sum(train_w > 0) / bs)
        noise_key = jax.random.fold_in(key, NOISE_STREAM)  # apart from the row keys (index < n_rows)

        def step(carry, inputs):
            p, s, a, c = carry
            i, rows = inputs
            batch = {f: data[f][rows] for f in fields}
            if noise:
                eps = jax.random.normal(jax.random.fold_in(noise_key, i), batch["obs"].shape)
                noisy = batch["obs"] + noise * eps * batch["valid"][..., None]
                batch["obs"] = net.clip_inputs(noisy, input_clip)
            (_, sums), grads = jax.value_and_grad(loss_fn, has_aux=True)(p, batch, train_w[rows], hw)
            updates, s_new = opt.update(grads, s, p)
            p_new = optax.apply_updates(p, updates)
            if decay:  # the average's decay grows from 0.1 towards ``decay`` over the first updates
                d = jnp.minimum(decay, (1.0 + c) / (10.0 + c))
                a_new, c_new = jax.tree.map(lambda x, y: d * x + (1.0 - d) * y, a, p_new), c + 1.0
            else:
                a_new, c_new = a, c
            keep = i < own_steps
            p, s, a, c = jax.tree.map(
                lambda x, y: jnp.where(keep, x, y), (p_new, s_new, a_new, c_new), (p, s, a, c)
            )
            return (p, s, a, c), jnp.where(keep, jnp.stack(sums), 0.0)

        carry = (params, opt_state, avg, count)
        (params, opt_state, avg, count), sums = jax.lax.scan(step, carry, (jnp.arange(n_steps), idx))
        se, w = sums.sum(0)  # over the network's own minibatches: each training row once
        val = {f: data[f][val_idx] for f in fields}
        state = (opt_state, avg, count) if decay else opt_state
        evaluated = evaluated_weights(tcfg, params, state)
        return params, state, se / jnp.maximum(w, 1.0), loss_fn(evaluated, val, val_wt, hw)[0]

    return jax.jit(jax.vmap(one_trial))


def _val_rows(val_w: np.ndarray, pad_to: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Per trial the indices of its validation rows and their weights, (T, n) each, padded with row 0 at
    weight 0 to the largest count (or to ``pad_to``, so that trainings on growing data share one shape)."""
    counts = (val_w > 0).sum(1)
    n = max(1, int(counts.max())) if pad_to is None else pad_to
    idx = np.zeros((len(val_w), n), np.int32)
    wt = np.zeros((len(val_w), n), np.float32)
    for i, row in enumerate(val_w):
        rows = np.flatnonzero(row > 0)
        idx[i, : len(rows)], wt[i, : len(rows)] = rows, row[rows]
    return idx, wt


def _keep_best(best, params, improved):
    return jax.tree.map(
        lambda b, p: jnp.where(improved.reshape((-1,) + (1,) * (p.ndim - 1)), p, b), best, params
    )


# size: the training's public entry: data, settings and optional callbacks, all keyword-defaulted
def train_mpens(
    datasets: list[Windows],
    cfg: net.MPENConfig,
    tcfg: TrainConfig,
    seeds: list[int],
    progress: Callable[[int, np.ndarray, np.ndarray], None] | None = None,
    init: list[dict] | None = None,
    workers: int = 1,
    history: Callable[[int, np.ndarray, np.ndarray], None] | None = None,
    capacity: int = 0,
    split_seeds: list[int] | None = None,
    split_folds: list[int] | None = None,
) -> list[TrainResult]:
    """Train one MPEN per (dataset, seed) pair as a single vmapped program; returns best-validation weights.

    ``progress(epoch, best_val, active)`` is called after every epoch, and ``history(epoch, train_loss,
    val_loss)`` (one batch only) with that epoch's losses of every network (NaN for finished ones).
    ``init``: per network the weights to start from (warm start, e.g. retraining on more data); default a
    fresh initialization from the seed.
    ``workers > 1`` splits the networks into that many vmapped batches trained in parallel threads (XLA runs
    each on its own core); the results are the same as with one batch.
    ``capacity``: pad every dataset to at least this many rows and plan the epoch for that many training
    rows, so that trainings on growing data (retraining rounds) share one compiled program; padded rows and
    steps past a network's own minibatches change nothing (only the epoch losses' rounding may differ).
    ``split_seeds``: per network the seed of its validation split (default its own seed), so that networks
    of different seeds can hold out the same episodes (restarts, compared by their validation losses).
    ``split_folds``: per network which fold of its split it holds out (default 0; see ``split_by_episode``).
    """
    split_seeds = list(seeds) if split_seeds is None else list(split_seeds)
    split_folds = [0] * len(seeds) if split_folds is None else list(split_folds)
    if len(datasets) != len(seeds):
        raise ValueError("one seed per dataset")
    if len(split_seeds) != len(seeds) or len(split_folds) != len(seeds):
        raise ValueError("one split seed and fold per seed")
    if workers > 1 and len(seeds) > 1:
        if history is not None:
            raise ValueError("history is given for one batch of networks (workers=1) only")
        return _train_in_threads(
            datasets, cfg, tcfg, seeds, progress, init, workers, capacity, split_seeds, split_folds
        )
    return _train_batch(
        datasets, cfg, tcfg, seeds, progress, init, history, capacity, split_seeds, split_folds
    )


# size: train_mpens's arguments passed through to each thread's batch
def _train_in_threads(
    datasets, cfg, tcfg, seeds, progress, init, workers, capacity, split_seeds, split_folds
) -> list[TrainResult]:
    chunks = [c for c in np.array_split(np.arange(len(seeds)), min(workers, len(seeds))) if len(c)]
    best_val = np.full(len(seeds), np.inf)
    active = np.ones(len(seeds), dtype=bool)
    lock = threading.Lock()

    def run(chunk: np.ndarray) -> list[TrainResult]:
        def report(epoch, bv, act):
            with lock:
                best_val[chunk], active[chunk] = bv, act
                if progress is not None:
                    progress(epoch, best_val.copy(), active.copy())

        return _train_batch(
            [datasets[i] for i in chunk],
            cfg,
            tcfg,
            [seeds[i] for i in chunk],
            report,
            None if init is None else [init[i] for i in chunk],
            None,
            capacity,
            [split_seeds[i] for i in chunk],
            [split_folds[i] for i in chunk],
        )

    with ThreadPoolExecutor(len(chunks)) as pool:
        parts = list(pool.map(run, chunks))
    out: list[TrainResult | None] = [None] * len(seeds)
    for chunk, part in zip(chunks, parts, strict=True):
        for i, r in zip(chunk, part, strict=True):
            out[i] = r
    return out  # type: ignore[return-value]


# size: train_mpens's arguments, and the one jitted epoch loop with its early stopping, kept in one place
def _train_batch(
    datasets, cfg, tcfg, seeds, progress, init, history, capacity, split_seeds, split_folds
) -> list[TrainResult]:
    """One vmapped batch of networks (see :func:`train_mpens`, which fills in every argument)."""
    data, m = _stack(datasets, capacity)
    val_masks = [
        split_by_episode(w.episode, tcfg.val_fraction, s, k)
        for w, s, k in zip(datasets, split_seeds, split_folds, strict=True)
    ]
    train_w = np.zeros((len(seeds), m), np.float32)
    val_w = np.zeros((len(seeds), m), np.float32)
    for i, (w, vm) in enumerate(zip(datasets, val_masks, strict=True)):
        train_w[i, : len(w)] = ~vm
        val_w[i, : len(w)] = vm
    if np.any(val_w.sum(1) == 0):  # no held-out episode: early-stop on the training loss
        val_w = np.where(val_w.sum(1, keepdims=True) == 0, train_w, val_w)
    val_idx, val_wt = _val_rows(val_w, m if capacity else None)
    n_train_max = max(int(train_w.sum(1).max()), capacity)

    keys = jnp.stack([jax.random.PRNGKey(s) for s in seeds])
    init_keys, loop_keys = jax.vmap(jax.random.split, out_axes=1)(keys)
    if init is None:
        params = jax.vmap(net.init_params, in_axes=(0, None))(init_keys, cfg)
    else:
        params = jax.tree.map(lambda *xs: jnp.stack([jnp.asarray(x) for x in xs]), *init)
    opt_state = jax.vmap(lambda p: init_train_state(tcfg, p, steps_per_epoch(tcfg, n_train_max)))(params)
    if cfg.observation_weight and "observation" not in data:
        raise ValueError("observation_weight > 0 needs windows with observation targets (windows_for)")
    head = (float(cfg.observation_weight), tuple(cfg.observation_columns))
    epoch_fn = make_epoch_fn(tcfg, m, n_train_max, float(cfg.input_clip), *head)
    keep = jax.jit(_keep_best)

    t = len(seeds)
    rows = np.arange(t)  # which networks are still in the batch (finished ones are dropped to save time)
    best = params
    best_val = np.full(t, np.inf)
    best_epoch = np.zeros(t, dtype=int)
    active = np.ones(t, dtype=bool)
    hist_t: list[list[float]] = [[] for _ in range(t)]
    hist_v: list[list[float]] = [[] for _ in range(t)]
    final: dict[int, dict] = {}
    train_w_j, val_idx_j, val_wt_j = jnp.asarray(train_w), jnp.asarray(val_idx), jnp.asarray(val_wt)
    for epoch in range(tcfg.max_epochs):
        loop_keys, ek = jax.vmap(jax.random.split, out_axes=1)(loop_keys)
        params, opt_state, lt, lv = epoch_fn(params, opt_state, data, train_w_j, val_idx_j, val_wt_j, ek)
        lt, lv = np.asarray(lt), np.asarray(lv)
        for j, i in enumerate(rows):
            if active[i]:
                hist_t[i].append(float(lt[j]))
                hist_v[i].append(float(lv[j]))
        if history is not None:
            full_t, full_v = np.full(t, np.nan), np.full(t, np.nan)
            full_t[rows[active[rows]]] = lt[active[rows]]
            full_v[rows[active[rows]]] = lv[active[rows]]
            history(epoch, full_t, full_v)
        improved = active[rows] & (lv < best_val[rows])
        best_val[rows] = np.where(improved, lv, best_val[rows])
        best_epoch[rows] = np.where(improved, epoch, best_epoch[rows])
        best = keep(best, evaluated_weights(tcfg, params, opt_state), jnp.asarray(improved))
        active[rows] &= epoch - best_epoch[rows] < tcfg.patience
        if progress is not None:
            progress(epoch, best_val.copy(), active.copy())
        if not active.any():
            break
        if active[rows].sum() <= len(rows) // 2:  # compact: finished networks leave the batch
            for j, i in enumerate(rows):
                if not active[i]:
                    final[i] = jax.tree.map(lambda x, j=j: np.asarray(x[j]), best)
            keep_j = jnp.asarray(np.flatnonzero(active[rows]))
            params, opt_state, best, data, loop_keys = jax.tree.map(
                lambda x, k=keep_j: x[k], (params, opt_state, best, data, loop_keys)
            )
            train_w_j, val_idx_j, val_wt_j = train_w_j[keep_j], val_idx_j[keep_j], val_wt_j[keep_j]
            rows = rows[active[rows]]
    for j, i in enumerate(rows):
        final[i] = jax.tree.map(lambda x, j=j: np.asarray(x[j]), best)
    return [
        TrainResult(
            params=final[i],
            train_loss=hist_t[i],
            val_loss=hist_v[i],
            best_epoch=int(best_epoch[i]),
            held_out=tuple(int(e) for e in np.unique(datasets[i].episode[val_masks[i]])),
        )
        for i in range(t)
    ]
