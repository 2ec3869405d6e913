"""Tests for the IB's Bayes filter of the hidden fatigue: its noise laws against the simulator's own draws,
its posterior against rejection sampling, its tracking on an episode, and the observation floor."""

from __future__ import annotations

import numpy as np
import pytest
from ib_filter import (
    bad_alpha_pdf,
    eta_cdf,
    eta_pdf,
    fatigue_signal,
    filter_episode,
    observation_floor,
    reward_variance_now,
)

from mpen.data.simulate_ib import ib_episodes
from mpen.envs import industrial_benchmark as ib

N = 100_000


def simulated_etas(v: float, g: float, p: float, seed: int = 0) -> tuple[np.ndarray, ...]:
    """The simulator's own noise of N steps from calm latents (0: the new latent is eta / 3), and the
    fatigue signal a those steps show."""
    rng = np.random.default_rng(seed)
    state = np.repeat(ib.reset_numpy(p, rng)[None], N, axis=0)
    state[:, ib.V], state[:, ib.G], state[:, ib.HIDDEN_V], state[:, ib.HIDDEN_G] = v, g, 0.0, 0.0
    nxt = ib.transition_numpy(state, np.zeros((N, 3)), ib.sample_noise_numpy(rng, (N,)))
    return 3.0 * nxt[:, ib.HIDDEN_V], 3.0 * nxt[:, ib.HIDDEN_G], fatigue_signal(nxt[:, : ib.N_OBS])


@pytest.mark.parametrize(("v", "g", "p"), [(50.0, 50.0, 50.0), (10.0, 90.0, 10.0), (0.0, 100.0, 50.0)])
def test_noise_laws_match_the_simulators_draws(v: float, g: float, p: float) -> None:
    eta_v, eta_g, a = simulated_etas(v, g, p)
    alpha, beta = ib.effective_actions(v, g, p)
    xs = np.linspace(0.0, 0.999, 300)

    def ks(sample: np.ndarray, cdf: np.ndarray) -> float:
        return float(np.abs(np.searchsorted(np.sort(sample), xs, side="right") / N - cdf).max())

    assert ks(eta_v, eta_cdf(xs, alpha)) < 0.008  # Kolmogorov-Smirnov at N = 1e5: ~0.004 by chance
    if beta > 0.05:  # else the gain's latent is reset and does not show its noise
        assert ks(eta_g, eta_cdf(xs, beta)) < 0.008
        assert ks(a, eta_cdf(xs, alpha) * eta_cdf(xs, beta)) < 0.008  # a = max(eta_v, eta_g)
    fine = np.linspace(0.0, 0.9, 20001)
    integral = np.sum(0.5 * (eta_pdf(fine[1:], alpha) + eta_pdf(fine[:-1], alpha)) * np.diff(fine))
    assert integral == pytest.approx(float(eta_cdf(0.9, alpha)), abs=1e-4)  # the density is the CDF's


def test_bad_alpha_density_integrates_to_one() -> None:
    a = np.linspace(1e-6, 1 - 1e-6, 200001)
    assert np.sum(bad_alpha_pdf(a)) * (a[1] - a[0]) == pytest.approx(1.0, abs=1e-4)


def test_first_posterior_matches_rejection_sampling() -> None:
    # Row 0 follows one step from the known start; condition that step on its fatigue signal a = 0.2 by
    # rejection over the simulator's draws, and compare with the filter's posterior of the latents.
    p = 10.0
    rng = np.random.default_rng(3)
    start = np.repeat(ib._initial_state(p, ib.DEFAULT_PARAMS, np, np.float64)[None], 600_000, axis=0)
    nxt = ib.transition_numpy(start, np.zeros((len(start), 3)), ib.sample_noise_numpy(rng, (len(start),)))
    a_obs = 0.2
    keep = np.abs(fatigue_signal(nxt[:, : ib.N_OBS]) - a_obs) < 0.004
    assert keep.sum() > 2000
    abc_v = nxt[keep, ib.HIDDEN_V]
    obs = nxt[np.flatnonzero(keep)[0], : ib.N_OBS].copy()
    obs[ib.F] = ib.fatigue_base(obs[ib.V], obs[ib.G]) * (1.0 + 2.0 * a_obs) / 3.0
    post = filter_episode(obs[None], particles=20000, draws=20000, seed=0)[0]
    v_is_max = np.isclose(post[:, 0], a_obs / 3.0)
    # at p = 10 the velocity's effective action (0.32) spikes more often and higher than the gain's (0.09)
    assert v_is_max.mean() == pytest.approx(np.isclose(abc_v, a_obs / 3.0, atol=0.004 / 3).mean(), abs=0.03)
    assert post[:, 0].mean() == pytest.approx(abc_v.mean(), abs=0.003)


@pytest.fixture(scope="module")
def episode() -> tuple[np.ndarray, np.ndarray]:
    states, actions, _ = ib_episodes(4, 1000, [10.0, 50.0, 90.0], seed=5)
    return states[3], actions[3]  # amplifies three times: calm, rising and bad stretches


def test_filter_tracks_the_hidden_fatigue(episode) -> None:
    states, _ = episode
    post = filter_episode(states[:, : ib.N_OBS], particles=1000, draws=64, seed=1)
    assert post.shape == (1000, 64, 2)
    np.testing.assert_array_equal(post, filter_episode(states[:, : ib.N_OBS], 1000, 64, seed=1))
    latent = np.maximum(states[:, ib.HIDDEN_V], states[:, ib.HIDDEN_G])
    for lo, hi in [(5.0, np.inf), (1.2, 5.0)]:  # bad; rising (unseen in f until it saturates)
        truth = (latent >= lo) & (latent < hi)
        prob = ((post.max(-1) >= lo) & (post.max(-1) < hi)).mean(-1)
        assert 0 < truth.mean() < 0.9
        assert np.mean((prob - truth) ** 2) < 0.2 * truth.var()  # Brier score far below the base rate's
    assert np.corrcoef(post[..., 1].mean(-1), states[:, ib.HIDDEN_G])[0, 1] > 0.9
    # a window that starts later, from the true latents before its first row: the same rows' posterior
    k = 200
    known = np.repeat(states[k - 1, [ib.HIDDEN_V, ib.HIDDEN_G]][None], 1000, axis=0)
    later = filter_episode(states[k:, : ib.N_OBS], particles=1000, draws=64, seed=1, initial=known)
    bad = latent[k:] == 5.0
    assert np.mean(((later.max(-1) == 5.0).mean(-1) - bad) ** 2) < 0.2 * bad.var()
    with pytest.raises(ValueError, match="initial must be"):
        filter_episode(states[:, : ib.N_OBS], particles=10, initial=known)


def test_observation_floor_lies_at_the_full_state_floor_for_a_sharp_filter(episode) -> None:
    states, actions = (x[None, :400] for x in episode)  # calm rows and a bad stretch from row 243 on
    seen = observation_floor(
        states, actions, horizon=0, stride=10, particles=500, draws=256, seed=0, chunk=40
    )
    assert seen["floor"].shape == (1,) and seen["rows"].tolist() == [40]
    assert seen["p_bad"].shape == (1, 400) and seen["per_row_mean"].shape == (1, 40, 1)
    rows = zip(states[0, ::10], actions[0, ::10], strict=True)
    full = np.array([reward_variance_now(s, a, s[[ib.HIDDEN_V, ib.HIDDEN_G]][None]) for s, a in rows])
    # law of total variance: never below the full-state floor (up to Monte Carlo error), and the filter is
    # sharp on these rows, so hardly above it
    assert seen["floor"][0] == pytest.approx(full.mean(), rel=0.1)  # 256 draws a row: ~4 % by chance
    with pytest.raises(ValueError, match="draws"):
        observation_floor(states, actions, draws=1)
