"""Weights of the reward targets by their noise: rows where the reward is noisy count less in the loss.

A plant's reward noise can vary by orders of magnitude from row to row (the Industrial Benchmark's amplified
fatigue: on a random-action log the horizon-0 noise variance is about 40 on the median row and 1,400 on the
95th percentile). An unweighted squared loss then spends the network on the noise of the few noisy rows.
Weighted least squares with weights 1 / (the target's noise variance) is the efficient estimate of the mean;
here the noise variance of each row is estimated from the data alone:

1. the squared residuals of a horizon-0 ridge regression on the training rows (computed by the caller,
   :func:`mpen.pipeline.noise_weighted`);
2. their mean over the rows around each row in its episode, the row itself left out
   (:func:`local_noise_variance`; so a row's weight does not depend on its own noise);
3. weights 1 / max(variance, ``FLOOR_SHARE`` x the median variance), scaled to mean 1
   (:func:`inverse_variance_weights`);
4. each window's target r_{t+j} is weighed by row t+j's weight (:func:`weigh_targets`).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from mpen.data.windows import Windows

FLOOR_SHARE = 0.05  # no row weighs more than 1 / FLOOR_SHARE times a row of median noise
MAX_NOISE_WINDOW = 10_000


def check_noise_window(window: object) -> None:
    """ValueError unless ``window`` is 0 (off) or an integer in 2..MAX_NOISE_WINDOW."""
    ok = isinstance(window, int) and not isinstance(window, bool)
    if not ok or not (window == 0 or 2 <= window <= MAX_NOISE_WINDOW):
        raise ValueError(
            f"noise_window must be 0 (off) or an integer in 2..{MAX_NOISE_WINDOW:,}, got {window!r}"
        )


def local_noise_variance(sq_residual: np.ndarray, episode_starts: np.ndarray, window: int) -> np.ndarray:
    """Per row the mean of ``sq_residual`` over the rows at most ``window // 2`` away in its episode, the
    row itself left out; a row alone in its episode gets the mean over all rows."""
    v = np.asarray(sq_residual, dtype=np.float64)
    n, half = len(v), int(window) // 2
    starts = np.asarray(episode_starts, dtype=np.int64)
    length = np.diff(np.r_[starts, n])
    start = np.repeat(starts, length)
    end = np.repeat(np.r_[starts[1:], n], length)
    i = np.arange(n)
    lo, hi = np.maximum(start, i - half), np.minimum(end, i + half + 1)
    cs = np.r_[0.0, np.cumsum(v)]
    count = hi - lo - 1
    total = cs[hi] - cs[lo] - v
    return np.where(count > 0, total / np.maximum(count, 1), v.mean())


def inverse_variance_weights(variance: np.ndarray) -> np.ndarray:
    """1 / variance, the variance floored at ``FLOOR_SHARE`` times its median (and above 0), mean 1."""
    v = np.asarray(variance, dtype=np.float64)
    floor = max(FLOOR_SHARE * float(np.median(v)), np.finfo(np.float64).tiny)
    w = 1.0 / np.maximum(v, floor)
    return w / w.mean()


def weigh_targets(windows: Windows, row_weight: np.ndarray) -> Windows:
    """``windows`` (one per row, as :func:`mpen.data.windows.make_windows` builds them) with each target
    r_{t+j} weighed by ``row_weight[t + j]`` in its mask (masked steps stay 0)."""
    n, horizons = windows.mask.shape
    if len(row_weight) != n:
        raise ValueError(f"one weight per row: {len(row_weight):,} weights for {n:,} windows")
    rows = np.clip(np.arange(n)[:, None] + np.arange(horizons)[None, :], 0, n - 1)
    mask = (windows.mask * np.asarray(row_weight, dtype=np.float64)[rows]).astype(np.float32)
    return dataclasses.replace(windows, mask=mask)
