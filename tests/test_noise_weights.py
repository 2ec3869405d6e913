"""Tests for the noise weights of the reward targets (mpen.models.noise_weights, ``--noise-window``):
the local variance against a brute-force loop, the weights' bounds, the targets they weigh, and that they
find the noisy rows and make a weighted regression closer to the truth than the unweighted one."""

from __future__ import annotations

import numpy as np
import pytest
from test_windows import make_transitions

from mpen.data.transitions import Transitions
from mpen.data.windows import Normalizer, make_windows
from mpen.models.mpen import MPENConfig
from mpen.models.noise_weights import (
    FLOOR_SHARE,
    check_noise_window,
    inverse_variance_weights,
    local_noise_variance,
    weigh_targets,
)
from mpen.models.training import TrainConfig
from mpen.pipeline import noise_weighted


def brute_local_variance(v: np.ndarray, episode: np.ndarray, window: int) -> np.ndarray:
    out = np.empty(len(v))
    for i in range(len(v)):
        near = [j for j in range(i - window // 2, i + window // 2 + 1) if 0 <= j < len(v) and j != i]
        near = [j for j in near if episode[j] == episode[i]]
        out[i] = np.mean(v[near]) if near else np.mean(v)
    return out


@pytest.mark.parametrize("window", [2, 3, 6, 25])
def test_local_variance_is_the_mean_of_the_neighbours_in_the_episode(window):
    rng = np.random.default_rng(window)
    lengths = [9, 1, 4, 30, 2]
    episode = np.repeat(np.arange(len(lengths)), lengths)
    v = rng.exponential(size=len(episode))
    starts = np.r_[0, np.cumsum(lengths)[:-1]]
    got = local_noise_variance(v, starts, window)
    np.testing.assert_allclose(got, brute_local_variance(v, episode, window), rtol=1e-12)


def test_weights_have_mean_one_fall_with_the_variance_and_are_floored():
    v = np.r_[np.full(50, 1.0), np.full(40, 100.0), [1e-9, 0.0]]
    w = inverse_variance_weights(v)
    assert w.mean() == pytest.approx(1.0)
    assert w[:50].min() > w[50:90].max() and w[0] / w[50] == pytest.approx(100.0)
    assert np.isfinite(w).all() and w.max() / w[0] == pytest.approx(1.0 / FLOOR_SHARE)


def test_weigh_targets_scales_each_target_by_its_rows_weight():
    data = make_transitions([9, 6, 1, 3], [True, False, False, True], continuous=1)
    w = make_windows(data, 2, 3, Normalizer.fit(data.obs), None)
    row_w = np.linspace(0.5, 2.0, data.n)
    got = weigh_targets(w, row_w)
    for t in range(data.n):
        for j in range(4):
            want = w.mask[t, j] * (row_w[t + j] if w.mask[t, j] else 0.0)
            assert got.mask[t, j] == pytest.approx(want, rel=1e-6)
    np.testing.assert_array_equal(got.reward, w.reward)
    with pytest.raises(ValueError, match="one weight per row"):
        weigh_targets(w, row_w[:-1])


@pytest.mark.parametrize("bad", [-1, 1, 2.5, True, 10_001])
def test_bad_noise_windows_are_refused(bad):
    with pytest.raises(ValueError, match="noise_window"):
        TrainConfig(noise_window=bad)
    check_noise_window(0)
    check_noise_window(25)


def heteroscedastic(seed: int, episodes: int = 12, length: int = 200) -> tuple[Transitions, np.ndarray]:
    """r = x . beta + noise whose sd is 0.2 in the first half of every episode and 5 in the second."""
    rng = np.random.default_rng(seed)
    n = episodes * length
    obs = rng.normal(size=(n, 2))
    action = rng.uniform(-1, 1, (n, 1))
    sd = np.tile(np.r_[np.full(length // 2, 0.2), np.full(length - length // 2, 5.0)], episodes)
    reward = obs @ [1.0, -2.0] + 0.5 * action[:, 0] + sd * rng.normal(size=n)
    episode = np.repeat(np.arange(episodes), length)
    return Transitions(obs, action, reward, np.zeros(n, bool), episode), sd


def test_the_weights_find_the_noisy_rows_and_a_weighted_fit_is_closer_to_the_truth():
    """The ridge's local residual variance tracks the true noise, so the noisy half of every episode weighs
    about (0.2 / 5)^2 of the quiet half (up to the floor and the window's edges); and weighted least
    squares with these weights estimates the coefficients several times better than unweighted least
    squares (the float64 reference a network's loss follows), over many seeds."""
    cfg = MPENConfig(obs_dim=2, action_dim=1, past=1, future=2)
    errors = []
    for seed in range(20):
        data, sd = heteroscedastic(seed)
        w = make_windows(data, 1, 2, Normalizer.fit(data.obs), None)
        weighted, info = noise_weighted(w, data.episode_starts, cfg, 11)
        row_w = weighted.mask[:, 0]
        quiet, noisy = np.median(row_w[sd < 1]), np.median(row_w[sd > 1])
        assert noisy / quiet < 0.05 and info["ridge_lags"] == 2
        x = np.c_[np.ones(data.n), data.obs, data.action]
        beta = np.array([0.0, 1.0, -2.0, 0.5])
        ols = np.linalg.lstsq(x, data.reward, rcond=None)[0]
        sw = np.sqrt(row_w)
        wls = np.linalg.lstsq(x * sw[:, None], data.reward * sw, rcond=None)[0]
        errors.append((np.sum((ols - beta) ** 2), np.sum((wls - beta) ** 2)))
    ols_err, wls_err = np.mean(errors, axis=0)
    assert wls_err < ols_err / 5


def test_noise_weights_need_reward_targets():
    data, _ = heteroscedastic(0, episodes=2, length=20)
    cfg = MPENConfig(obs_dim=2, action_dim=1, past=1, future=2, target="observation")
    w = make_windows(data, 1, 2, Normalizer.fit(data.obs), None, target="observation")
    with pytest.raises(ValueError, match="target 'reward'"):
        noise_weighted(w, data.episode_starts, cfg, 11)


def test_training_memory_counts_the_noise_weights_ridge():
    """With noise weights the estimate adds the ridge's inputs, as float32 and two float64 copies (20 bytes
    each): as many per row as the features the noise weights' ridge is fitted on."""
    from mpen.pipeline import _ridge_features, noise_ridge_lags, training_memory

    rng = np.random.default_rng(0)
    data = Transitions(rng.normal(size=(80, 4)), rng.uniform(-1, 1, (80, 1)), rng.normal(size=80),
                       np.zeros(80, bool), np.repeat([0, 1], 40))  # fmt: skip
    plain, weighted = TrainConfig(), TrainConfig(noise_window=25)
    for past in (3, 1_000):  # at 1,000 the ridge's lags are capped
        cfg = MPENConfig(obs_dim=4, action_dim=1, past=past, future=2)
        w = make_windows(data, past, 2, Normalizer.fit(data.obs), None)
        inputs = _ridge_features(w, noise_ridge_lags(cfg), 0).shape[1]
        extra = training_memory(cfg, weighted, 1_000) - training_memory(cfg, plain, 1_000)
        assert extra == 20 * 1_000 * inputs
    assert noise_ridge_lags(cfg) < 1_000
