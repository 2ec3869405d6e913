"""State diagnostics: read-out R^2 against hand computations, block splits."""

from __future__ import annotations

import numpy as np

from mpen.experiments import analysis as dg


def test_block_split_alternates_episodes_and_cuts_long_ones():
    first = np.zeros(12, bool)
    first[[0, 3, 5]] = True  # episodes of 3, 2 and 7 rows; block 3 cuts the last into 3 + 3 + 1
    held = dg.block_split(first, block=3)
    np.testing.assert_array_equal(held.astype(int), [0, 0, 0, 1, 1, 0, 0, 0, 1, 1, 1, 0])


def test_readout_is_perfect_for_an_invertible_state_and_zero_for_noise():
    rng = np.random.default_rng(0)
    truth = rng.uniform(-1, 1, size=(8000, 4))
    first = np.zeros(8000, bool)
    first[::50] = True
    rotation, _ = np.linalg.qr(rng.normal(size=(4, 4)))
    out = dg.readout_r2(truth @ rotation * [1.0, 2.0, 0.5, 3.0], truth, first)
    assert min(out["linear"].values()) > 0.999
    assert min(out["nonlinear"].values()) > 0.85  # kNN in 4-D: coarse, but clearly informative
    noise = dg.readout_r2(rng.normal(size=(8000, 4)), truth, first)
    assert max(noise["linear"].values()) < 0.01
    assert max(noise["nonlinear"].values()) < 0.1


def test_nonlinear_readout_sees_what_linear_misses():
    rng = np.random.default_rng(1)
    s = rng.uniform(-2, 2, size=(6000, 2))
    truth = np.c_[s[:, 0] ** 2, np.sin(2 * s[:, 1]), s[:, 0], s[:, 1]]
    first = np.zeros(6000, bool)
    first[::100] = True
    out = dg.readout_r2(s, truth, first)
    assert out["linear"]["x"] < 0.05 < 0.95 < out["nonlinear"]["x"]


def test_r2_and_knn_by_hand():
    y = np.array([[1.0], [2.0], [3.0], [4.0]])
    pred = np.array([[1.0], [2.0], [3.0], [5.0]])
    assert dg.r2(pred, y)[0] == 1 - 1 / 5
    x_train = np.array([[0.0], [1.0], [10.0]])
    y_train = np.array([[0.0], [2.0], [9.0]])
    np.testing.assert_allclose(
        dg.knn_predict(x_train, y_train, np.array([[0.2], [9.0]]), k=2), [[1.0], [5.5]]
    )
