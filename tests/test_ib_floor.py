"""Tests for the IB forecast floor: the JAX Monte Carlo against NumPy brute force and an exact variance."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from ib_floor import conditional_reward_variance, forecast_floor, random_action_episodes

from mpen.envs import industrial_benchmark as ib

K = 4000


def brute_force_variance(
    state: np.ndarray, actions: np.ndarray, params: ib.IBParams, seed: int
) -> np.ndarray:
    """Var over K NumPy noise paths of the rewards after each of ``actions`` (H + 1, 3)."""
    rng = np.random.default_rng(seed)
    s = np.repeat(state[None], K, axis=0)
    rewards = []
    for a in actions:
        s, r = ib.step_numpy(s, np.broadcast_to(a, (K, 3)), rng, params)
        rewards.append(r)
    return np.var(np.array(rewards), axis=1, ddof=1)


@pytest.fixture(scope="module")
def cases() -> tuple[np.ndarray, np.ndarray]:
    states, actions = random_action_episodes(50.0, 2, 200, seed=1)
    rows = [(0, 40), (0, 150), (1, 90), (1, 180)]
    return (
        np.stack([states[e, t] for e, t in rows]),
        np.stack([actions[e, t : t + 3] for e, t in rows]),
    )


def test_conditional_variance_matches_numpy_brute_force(cases) -> None:
    starts, futures = cases
    with jax.enable_x64(True):
        args = (jnp.asarray(starts), jnp.asarray(futures), jax.random.key(0), K, ib.DEFAULT_PARAMS)
        var = np.asarray(conditional_reward_variance(*args))  # called as forecast_floor calls it
    assert var.shape == (4, 3)
    brute = np.stack(
        [
            brute_force_variance(s, a, ib.DEFAULT_PARAMS, i)
            for i, (s, a) in enumerate(zip(starts, futures, strict=True))
        ]
    )
    # sample variances of heavy-tailed rewards: a generous but failing-capable tolerance
    np.testing.assert_allclose(var, brute, rtol=0.25)
    assert np.all(var[:, 2] > 0)


def test_horizon_zero_consumption_variance_is_exact(cases) -> None:
    """Without the fatigue term the horizon-0 variance is (1 + 0.005 c_hat)^2, c_hat known given s_t, a_t."""
    starts, futures = cases
    params = ib.IBParams(fatigue_weight=0.0)
    with jax.enable_x64(True):
        var = np.asarray(
            conditional_reward_variance(
                jnp.asarray(starts), jnp.asarray(futures[:, :1]), jax.random.key(1), K, params
            )
        )[:, 0]
    nxt = ib.transition_numpy(starts, futures[:, 0], np.zeros((4, ib.NOISE_DIM)), params)
    exact = (1.0 + 0.005 * ib.hidden_quantities(nxt)["consumption_mean"]) ** 2
    np.testing.assert_allclose(var, exact, rtol=4 * np.sqrt(2.0 / K))


def test_forecast_floor_shapes_and_decomposition() -> None:
    # chunks of the shapes compiled above (4 rows, 3 steps, K paths): no new compilation
    out = forecast_floor(50.0, episodes=2, steps=40, horizon=2, stride=10, continuations=K, seed=2, chunk=4)
    assert out["floor"].shape == out["se"].shape == (3,)
    assert out["rows"].tolist() == [8, 8, 8] and np.all(out["floor"] > 0)
    assert 0 < float(out["consumption_part"]) < out["floor"][0]
    with pytest.raises(ValueError, match="continuations"):
        forecast_floor(50.0, continuations=1)
