"""What a state estimator learned: read-outs of the true variables from its state, and its reward error.

The read-outs are a linear one (least squares with intercept) and a nonlinear one (k nearest neighbours on
the standardized state). After every (re)training the experiment fits both on one half of the most recent
data and scores them (R^2) on the other half (:func:`readout_r2`). The halves are whole blocks: episodes,
cut into segments of at most ``block`` rows (a policy that balances long makes few, long episodes),
alternately assigned, so that neighbouring rows of one stretch of trajectory never sit on both sides.
"""

from __future__ import annotations

import jax
import numpy as np
from scipy.spatial import cKDTree

from mpen.data.windows import Windows
from mpen.models import mpen as net

STATE_NAMES = ("x", "x_dot", "theta", "theta_dot")


def r2(pred: np.ndarray, y: np.ndarray) -> np.ndarray:
    """R^2 per column of ``y`` (1 - residual / total sum of squares around the column's own mean)."""
    ss_res = ((y - pred) ** 2).sum(0)
    ss_tot = ((y - y.mean(0)) ** 2).sum(0)
    return 1.0 - ss_res / np.where(ss_tot > 0, ss_tot, 1.0)


def linear_r2(x_train: np.ndarray, y_train: np.ndarray, x_test: np.ndarray, y_test: np.ndarray) -> np.ndarray:
    """R^2 on held-out rows of a least-squares linear fit (with intercept) from x to each column of y."""
    a = np.c_[x_train, np.ones(len(x_train))]
    coef, *_ = np.linalg.lstsq(a, y_train, rcond=None)
    return r2(np.c_[x_test, np.ones(len(x_test))] @ coef, y_test)


@jax.jit
def _predict_batch(params, obs, prev_action, valid, future_action):
    return jax.vmap(net.predict, in_axes=(None, 0, 0, 0, 0))(params, obs, prev_action, valid, future_action)


def reward_error_per_horizon(params: dict, windows: Windows, rows: np.ndarray | None = None) -> dict:
    """Masked MSE of the predicted rewards per horizon 0..F, beside predicting zero and the mean."""
    w = windows if rows is None else windows.take(rows)
    preds = []
    for i in range(0, len(w), 8192):
        sl = slice(i, i + 8192)
        preds.append(
            np.asarray(_predict_batch(params, w.obs[sl], w.prev_action[sl], w.valid[sl], w.future_action[sl]))
        )
    pred = np.concatenate(preds)
    m = w.mask
    n = np.maximum(m.sum(0), 1)
    mean_r = (w.reward * m).sum(0) / n
    return {
        "mse": ((pred - w.reward) ** 2 * m).sum(0) / n,
        "mse_zero": (w.reward**2 * m).sum(0) / n,
        "mse_mean": ((w.reward - mean_r) ** 2 * m).sum(0) / n,
        "count": m.sum(0),
    }


def quadratic_features(x: np.ndarray) -> np.ndarray:
    """[x, all products x_i x_j (i <= j), 1] per row."""
    iu = np.triu_indices(x.shape[1])
    return np.c_[x, (x[:, :, None] * x[:, None, :])[:, iu[0], iu[1]], np.ones(len(x))]


def reward_readout_r2(
    states: np.ndarray,
    action: np.ndarray,
    windows: Windows,
    val: np.ndarray,
    n_actions: int,
    alpha: float = 1e-3,
) -> np.ndarray:
    """How much of the future rewards a state holds, for any state estimator (also one not trained on them):
    per horizon h = 0..F the held-out R^2 (against the held-out mean) of a ridge regression of r_{t+h} on the
    quadratic features of the standardized state times the one-hot action a_t (later actions are the
    behaviour's), fitted on the rows with ``val`` false. Rows whose target is masked are left out."""
    train = ~np.asarray(val, bool)
    mu, sd = states[train].mean(0), states[train].std(0) + 1e-8
    phi = quadratic_features((states - mu) / sd)
    feats = (phi[:, :, None] * np.eye(n_actions)[action][:, None, :]).reshape(len(phi), -1)
    out = []
    for h in range(windows.reward.shape[1]):
        tr, te = train & (windows.mask[:, h] > 0), ~train & (windows.mask[:, h] > 0)
        a = feats[tr]
        coef = np.linalg.solve(a.T @ a + alpha * len(a) * np.eye(a.shape[1]), a.T @ windows.reward[tr, h])
        y = windows.reward[te, h]
        out.append(1 - np.mean((feats[te] @ coef - y) ** 2) / max(float(np.var(y)), 1e-12))
    return np.array(out)


def knn_predict(x_train: np.ndarray, y_train: np.ndarray, x_test: np.ndarray, k: int = 20) -> np.ndarray:
    """Mean of the ``k`` nearest training rows' targets (Euclidean distance on standardized inputs)."""
    mu, sd = x_train.mean(0), x_train.std(0) + 1e-12
    tree = cKDTree((x_train - mu) / sd)
    k = min(k, len(x_train))
    _, idx = tree.query((x_test - mu) / sd, k=k)
    idx = np.asarray(idx).reshape(len(x_test), k)
    return y_train[idx].mean(1)


def block_split(first: np.ndarray, block: int = 500) -> np.ndarray:
    """True for held-out rows: blocks (episodes, cut into at most ``block`` rows) alternate fit/held out."""
    first = np.asarray(first, bool)
    n = len(first)
    episode = np.cumsum(first) - 1 if first.any() else np.zeros(n, int)
    if first.size and not first[0]:
        episode = episode + 1
    start = np.r_[0, np.flatnonzero(np.diff(episode)) + 1]
    pos = np.arange(n) - np.repeat(start, np.diff(np.r_[start, n]))
    ids = np.cumsum(np.r_[True, (np.diff(episode) != 0) | (pos[1:] % block == 0)]) - 1
    return ids % 2 == 1


def readout_r2(
    states: np.ndarray,
    truth: np.ndarray,
    first: np.ndarray,
    names: tuple[str, ...] = STATE_NAMES,
    k: int = 20,
    block: int = 500,
) -> dict:
    """{"linear": {name: R^2}, "nonlinear": {name: R^2}, "rows": n} of read-outs of ``truth`` from ``states``
    fitted on alternate blocks and scored on the others (see :func:`block_split`)."""
    states = np.asarray(states, np.float64)
    truth = np.asarray(truth, np.float64)
    held = block_split(first, block)
    if held.all() or not held.any():
        raise ValueError("need at least two blocks of data for a held-out read-out")
    fit, test = ~held, held
    lin = linear_r2(states[fit], truth[fit], states[test], truth[test])
    nonlin = r2(knn_predict(states[fit], truth[fit], states[test], k), truth[test])
    return {
        "rows": len(states),
        "linear": {n: float(v) for n, v in zip(names, lin, strict=True)},
        "nonlinear": {n: float(v) for n, v in zip(names, nonlin, strict=True)},
    }
