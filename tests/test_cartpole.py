"""Tests for the cart-pole layer: gymnasium parity, independent equations, JAX/NumPy agreement, wrappers."""

from __future__ import annotations

import contextlib
import math
import warnings

import gymnasium
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import mpen  # noqa: F401  (registers the environments)
from mpen.envs import (
    DEFAULT_PARAMS,
    N_ACTIONS,
    PARTIAL_INDICES,
    STATE_DIM,
    CartPoleEnv,
    is_failure,
    observe,
    reset,
    step,
    step_numpy,
)

P = DEFAULT_PARAMS
THETA_THR = 12 * 2 * math.pi / 360
# Sampling box for "random states": covers the whole non-failed region and a bit beyond.
STATE_HIGH = np.array([2.6, 3.0, 0.25, 3.5])


def random_states(n: int, seed: int) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-STATE_HIGH, STATE_HIGH, size=(n, STATE_DIM))


def x64_context():
    """``jax.experimental.enable_x64()`` where it exists, else ``jax.enable_x64(True)``, else None."""
    exp = getattr(jax.experimental, "enable_x64", None)
    if exp is not None:
        return exp()
    if hasattr(jax, "enable_x64"):
        with contextlib.suppress(TypeError):
            return jax.enable_x64(True)
    return None


# --------------------------------------------------------------------------- gymnasium parity


def _gym_reference() -> gymnasium.Env:
    ref = gymnasium.make("CartPole-v1").unwrapped
    ref.reset(seed=0)
    return ref


@pytest.mark.filterwarnings("error")
def test_step_numpy_and_env_match_gymnasium_cartpole() -> None:
    """Actions 0/2 (left/right) must reproduce gymnasium's actions 0/1 over >= 1000 steps, in float64."""
    rng = np.random.default_rng(1)
    ref = _gym_reference()
    env = CartPoleEnv()
    env.reset(seed=0)
    state = rng.uniform(-0.05, 0.05, size=4)
    n_steps, n_failures = 1500, 0
    for _ in range(n_steps):
        action = int(rng.choice([0, 2]))
        ref.state = state.copy()
        ref.steps_beyond_terminated = None
        env.state = state.copy()
        ref_obs, _, ref_term, _, _ = ref.step(action // 2)
        ours, reward, term = step_numpy(state, action)
        obs, env_reward, env_term, truncated, info = env.step(action)
        np.testing.assert_allclose(ours, ref.state, rtol=0, atol=1e-9)
        np.testing.assert_allclose(info["state"], ref.state, rtol=0, atol=1e-9)
        np.testing.assert_allclose(obs, ref_obs, rtol=0, atol=0)  # float32 cast of the same state
        assert term == ref_term == env_term
        assert reward == env_reward == (-1.0 if term else 0.0)
        assert truncated is False
        if term:
            n_failures += 1
            env.reset()  # clears the env's terminated bookkeeping; the state is overwritten above
            state = rng.uniform(-0.05, 0.05, size=4)
        else:
            state = ours
    assert n_failures > 20  # the comparison covered many failing transitions too


def test_reset_draws_like_gymnasium() -> None:
    ref = _gym_reference()
    env = CartPoleEnv()
    for seed in range(5):
        ref.reset(seed=seed)
        _, info = env.reset(seed=seed)
        np.testing.assert_array_equal(info["state"], ref.state)


# --------------------------------------------------------------------------- independent equations


def _reference_zero_force(s: np.ndarray) -> np.ndarray:
    """Zero-force cart-pole Euler step, written out from the equations of motion."""
    g, m_c, m_p, half_len, tau = 9.8, 1.0, 0.1, 0.5, 0.02
    m = m_c + m_p
    x, xd, th, thd = s
    theta_acc = (g * math.sin(th) - math.cos(th) * (m_p * half_len * thd**2 * math.sin(th)) / m) / (
        half_len * (4.0 / 3.0 - m_p * math.cos(th) ** 2 / m)
    )
    x_acc = (m_p * half_len * thd**2 * math.sin(th) - m_p * half_len * theta_acc * math.cos(th)) / m
    return np.array([x + tau * xd, xd + tau * x_acc, th + tau * thd, thd + tau * theta_acc])


def test_zero_force_matches_independent_equations() -> None:
    for s in random_states(1000, seed=2):
        nxt, _, _ = step_numpy(s, 1)
        np.testing.assert_allclose(nxt, _reference_zero_force(s), rtol=1e-12, atol=1e-12)


def test_zero_force_upright_is_equilibrium() -> None:
    nxt, reward, term = step_numpy(np.zeros(4), 1)
    np.testing.assert_array_equal(nxt, np.zeros(4))
    assert reward == 0.0 and term is False


# --------------------------------------------------------------------------- JAX core


def test_jax_float32_matches_numpy() -> None:
    states = random_states(2000, seed=3).astype(np.float32)
    actions = np.random.default_rng(4).integers(0, N_ACTIONS, size=len(states))
    nxt, rew, term = jax.jit(jax.vmap(step))(jnp.asarray(states), jnp.asarray(actions))
    assert nxt.dtype == jnp.float32 and rew.dtype == jnp.float32 and term.dtype == jnp.bool_
    ref = [step_numpy(s.astype(np.float64), int(a)) for s, a in zip(states, actions, strict=True)]
    ref_next = np.stack([r[0] for r in ref])
    np.testing.assert_allclose(np.asarray(nxt), ref_next, rtol=0, atol=1e-5)
    # Flags must agree except (possibly) within float32 noise of a threshold.
    margin = np.minimum(
        np.abs(np.abs(ref_next[:, 0]) - P.x_threshold), np.abs(np.abs(ref_next[:, 2]) - THETA_THR)
    )
    clear = margin > 1e-5
    assert clear.mean() > 0.99
    ref_term = np.array([r[2] for r in ref])
    np.testing.assert_array_equal(np.asarray(term)[clear], ref_term[clear])
    np.testing.assert_array_equal(np.asarray(rew)[clear], np.array([r[1] for r in ref])[clear])
    assert 0.05 < ref_term.mean() < 0.95  # both outcomes are exercised


def test_jax_float64_matches_numpy() -> None:
    ctx = x64_context()
    if ctx is None:
        pytest.skip("no enable_x64 context manager in this jax version")
    states = random_states(1000, seed=5)
    actions = np.random.default_rng(6).integers(0, N_ACTIONS, size=len(states))
    with ctx:
        nxt, rew, term = jax.jit(jax.vmap(step))(jnp.asarray(states), jnp.asarray(actions))
        assert nxt.dtype == jnp.float64
        nxt, rew, term = np.asarray(nxt), np.asarray(rew), np.asarray(term)
    ref = [step_numpy(s, int(a)) for s, a in zip(states, actions, strict=True)]
    np.testing.assert_allclose(nxt, np.stack([r[0] for r in ref]), rtol=0, atol=1e-12)
    np.testing.assert_array_equal(term, [r[2] for r in ref])
    np.testing.assert_array_equal(rew, [r[1] for r in ref])


def test_jit_vmap_equals_per_element() -> None:
    states = jnp.asarray(random_states(32, seed=7), dtype=jnp.float32)
    actions = jnp.arange(32) % N_ACTIONS
    b_next, b_rew, b_term = jax.jit(jax.vmap(step))(states, actions)
    single = jax.jit(step)
    for i in range(len(states)):
        s_next, s_rew, s_term = single(states[i], actions[i])
        np.testing.assert_allclose(b_next[i], s_next, rtol=1e-6, atol=1e-7)
        assert bool(b_term[i]) == bool(s_term) and float(b_rew[i]) == float(s_rew)
    # Python-int action and eager (unjitted) call give the same result as a traced action.
    e_next, _, _ = step(states[0], int(actions[0]))
    np.testing.assert_allclose(e_next, b_next[0], rtol=1e-6, atol=1e-7)


# --------------------------------------------------------------------------- reward / termination / reset


def test_reward_and_termination_follow_new_state() -> None:
    states = random_states(1000, seed=8)
    actions = np.random.default_rng(9).integers(0, N_ACTIONS, size=len(states))
    for s, a in zip(states, actions, strict=True):
        nxt, reward, term = step_numpy(s, int(a))
        outside = bool(abs(nxt[0]) > 2.4 or abs(nxt[2]) > THETA_THR)
        assert term is outside and reward == (-1.0 if outside else 0.0)
        assert bool(is_failure(nxt)) is outside
    # Old state outside but moving back inside: not a failure (checked on the new state).
    _, reward, term = step_numpy(np.array([2.45, -10.0, 0.0, 0.0]), 1)
    assert term is False and reward == 0.0
    # Old state inside, new state just outside (x and theta, both signs), numpy and JAX.
    for s in ([2.39, 1.0, 0.0, 0.0], [-2.39, -1.0, 0.0, 0.0], [0.0, 0.0, 0.2, 1.0], [0.0, 0.0, -0.2, -1.0]):
        s = np.array(s)
        assert not is_failure(s)
        _, reward, term = step_numpy(s, 1)
        j_next, j_reward, j_term = step(jnp.asarray(s, jnp.float32), 1)
        assert term and reward == -1.0 and bool(j_term) and float(j_reward) == -1.0
        assert bool(is_failure(j_next))


def test_thresholds_are_strict_and_exact() -> None:
    """With zero velocities Euler leaves x and theta unchanged, so the new state sits exactly on the value."""
    for idx, thr in ((0, 2.4), (2, THETA_THR)):
        for sign in (1.0, -1.0):
            for value, dtype, fails in (
                (thr, np.float64, False),
                (np.nextafter(thr, 10.0), np.float64, True),
                (np.float32(thr), np.float32, False),
                (np.nextafter(np.float32(thr), np.float32(10.0)), np.float32, True),
            ):
                s = np.zeros(4, dtype=dtype)
                s[idx] = sign * value
                if dtype == np.float64:
                    nxt, reward, term = step_numpy(s, 1)
                else:
                    nxt, reward, term = (np.asarray(v) for v in step(jnp.asarray(s), 1))
                assert nxt[idx] == s[idx]
                assert bool(term) is fails and float(reward) == (-1.0 if fails else 0.0)


def test_jax_reset_bounds() -> None:
    states = np.asarray(jax.vmap(reset)(jax.random.split(jax.random.key(0), 2000)))
    single = reset(jax.random.key(1))
    assert single.shape == (4,) and single.dtype == jnp.float32
    assert np.all(np.abs(states) <= 0.05)
    assert np.all(states.max(axis=0) > 0.049) and np.all(states.min(axis=0) < -0.049)


def test_gym_reset_bounds_and_obs_dtype() -> None:
    env = CartPoleEnv()
    draws = np.stack([env.reset(seed=i)[1]["state"] for i in range(300)])
    assert np.all(np.abs(draws) <= 0.05) and draws.dtype == np.float64
    assert np.all(draws.max(axis=0) > 0.045) and np.all(draws.min(axis=0) < -0.045)
    obs, _ = env.reset(seed=0)
    assert obs.dtype == np.float32


def test_observe_views() -> None:
    batch = jnp.asarray(random_states(5, seed=10))
    np.testing.assert_array_equal(observe(batch, "full"), batch)
    np.testing.assert_array_equal(observe(batch, "partial"), batch[:, :3])
    assert PARTIAL_INDICES == (0, 1, 2)
    np.testing.assert_array_equal(observe(np.arange(4.0), "partial"), [0.0, 1.0, 2.0])
    with pytest.raises(ValueError):
        observe(batch, "pixels")


# --------------------------------------------------------------------------- gymnasium registration


@pytest.mark.parametrize("env_id", ["mpen/CartPole-v0", "mpen/CartPolePO-v0"])
def test_check_env(env_id: str) -> None:
    env = gymnasium.make(env_id)
    assert env.spec.max_episode_steps is None  # no default time limit
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        # Unbounded velocities are intended (same as gymnasium's CartPole-v1).
        warnings.filterwarnings("ignore", message=".*infinity.*")
        check_env(env.unwrapped)


def test_observation_shapes_and_info_state() -> None:
    full, part = gymnasium.make("mpen/CartPole-v0"), gymnasium.make("mpen/CartPolePO-v0")
    assert full.observation_space.shape == (4,) and part.observation_space.shape == (3,)
    assert full.action_space == part.action_space == gymnasium.spaces.Discrete(3)
    obs_f, info_f = full.reset(seed=3)
    obs_p, info_p = part.reset(seed=3)
    assert obs_f.shape == (4,) and obs_p.shape == (3,)
    np.testing.assert_array_equal(info_f["state"], info_p["state"])
    prev = info_p["state"]
    for action in [0, 2, 2, 1, 0]:
        obs_p, _, _, _, info_p = part.step(action)
        expected, _, _ = step_numpy(prev, action)
        np.testing.assert_array_equal(info_p["state"], expected)
        np.testing.assert_array_equal(obs_p, info_p["state"][:3].astype(np.float32))
        assert obs_p in part.observation_space
        info_p["state"][:] = 99.0  # info holds a copy: mutating it must not touch the env
        prev = expected
    np.testing.assert_array_equal(part.unwrapped.state, prev)


def test_time_limit_truncates_after_5_steps() -> None:
    env = gymnasium.make("mpen/CartPolePO-v0", max_episode_steps=5)
    env.reset(seed=0)
    for t in range(1, 6):
        _, reward, terminated, truncated, _ = env.step(1)
        assert not terminated and reward == 0.0
        assert truncated is (t == 5)


def test_same_seed_same_trajectory() -> None:
    def rollout(seed: int) -> np.ndarray:
        env = gymnasium.make("mpen/CartPole-v0")
        env.action_space.seed(seed)
        obs, _ = env.reset(seed=seed)
        traj = [obs]
        for _ in range(30):
            obs, _, term, _, _ = env.step(env.action_space.sample())
            traj.append(obs)
            if term:
                obs, _ = env.reset()
                traj.append(obs)
        return np.stack(traj)

    np.testing.assert_array_equal(rollout(11), rollout(11))
    assert not np.array_equal(rollout(11), rollout(12))


def test_step_after_termination_warns_not_crashes() -> None:
    env = CartPoleEnv()
    env.reset(seed=0)
    env.state = np.array([2.39, 1.0, 0.0, 0.0])
    _, reward, terminated, _, _ = env.step(2)
    assert terminated and reward == -1.0
    with pytest.warns(UserWarning, match="already returned terminated"):
        env.step(2)
    with pytest.raises(ValueError):
        env.step(3)


def test_invalid_constructor_args() -> None:
    with pytest.raises(ValueError):
        CartPoleEnv(observation="pixels")
    with pytest.raises(ValueError):
        CartPoleEnv(render_mode="human")
