"""The floor of reward forecasting on the Industrial Benchmark: the best achievable MSE per horizon.

A forecaster of the log's reward r_{t+h} (row t + h: -(3 f + c) of the observation at t + h + 1) that knew
the full hidden state s_t and the actions a_t .. a_{t+h} would still face the benchmark's noise; its best
MSE is E[Var(r_{t+h} | s_t, a_t .. a_{t+h})]. No forecaster from observations can do better. Estimated by
Monte Carlo: ``continuations`` independent noise paths from each of many (s_t, a_t ..) of random-action
episodes, the unbiased variance over the paths, averaged over the rows t whose target lies in the episode
(as ``mpen evaluate`` counts them).
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from mpen.envs import industrial_benchmark as ib


def _rewards(state: jax.Array, actions: jax.Array, key: jax.Array, params: ib.IBParams) -> jax.Array:
    """Rewards (H + 1,) of one noise path under ``actions`` (H + 1, 3) from ``state``."""
    noise = ib.sample_noise(key, (actions.shape[0],), state.dtype)

    def one(s: jax.Array, an: tuple[jax.Array, jax.Array]) -> tuple[jax.Array, jax.Array]:
        nxt = ib.transition(s, an[0], an[1], params)
        return nxt, ib.reward(nxt, params)

    return jax.lax.scan(one, state, (actions, noise))[1]


@partial(jax.jit, static_argnames=("continuations", "params"))
def conditional_reward_variance(
    states: jax.Array,
    actions: jax.Array,
    key: jax.Array,
    continuations: int = 64,
    params: ib.IBParams = ib.DEFAULT_PARAMS,
) -> jax.Array:
    """Var(r_{t+h} | s_t, a_t .. a_{t+h}) for h = 0..H, (N, H + 1), from ``states`` (N, STATE_DIM) and
    ``actions`` (N, H + 1, 3): the unbiased variance over ``continuations`` noise paths each."""
    n = states.shape[0]
    keys = jax.random.split(key, n * continuations).reshape(n, continuations)

    def per_state(state: jax.Array, acts: jax.Array, ks: jax.Array) -> jax.Array:
        rewards = jax.vmap(lambda k: _rewards(state, acts.astype(state.dtype), k, params))(ks)
        return jnp.var(rewards, axis=0, ddof=1)

    return jax.vmap(per_state)(states, actions, keys)


def random_action_episodes(
    setpoint: float, episodes: int, steps: int, seed: int = 0, params: ib.IBParams = ib.DEFAULT_PARAMS
) -> tuple[np.ndarray, np.ndarray]:
    """States (E, steps, STATE_DIM) at each row and the row's uniformly random action (E, steps, 3)."""
    rng = np.random.default_rng(seed)
    state = ib.reset_numpy(np.full(episodes, ib.check_setpoint(setpoint)), rng, params)
    actions = rng.uniform(-1.0, 1.0, (episodes, steps, ib.ACTION_DIM))
    states = np.empty((episodes, steps, ib.STATE_DIM))
    for t in range(steps):
        states[:, t] = state
        state, _ = ib.step_numpy(state, actions[:, t], rng, params)
    return states, actions


def forecast_floor(
    setpoint: float,
    episodes: int = 20,
    steps: int = 1000,
    horizon: int = 25,
    stride: int = 5,
    continuations: int = 64,
    seed: int = 0,
    chunk: int = 1024,
    params: ib.IBParams = ib.DEFAULT_PARAMS,
) -> dict[str, np.ndarray]:
    """The best achievable reward MSE per horizon 0..``horizon`` on fresh random-action episodes at
    ``setpoint`` (:func:`random_action_episodes`); see :func:`floor_for_episodes`."""
    if min(episodes, steps) < 1:
        raise ValueError("episodes and steps must be >= 1")
    states, actions = random_action_episodes(setpoint, episodes, steps, seed, params)
    return floor_for_episodes(states, actions, horizon, stride, continuations, seed, chunk, params)


def row_plan(actions: np.ndarray, horizon: int, stride: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The rows a floor averages: their times t = 0, stride, ... (rows,), each row's actions a_t ..
    a_{t+H} (E, rows, H + 1, 3; zeros past the episode's end) and ``valid`` (rows, H + 1): t + h < T."""
    episodes, steps = actions.shape[:2]
    rows_t = np.arange(0, steps, stride)
    padded = np.concatenate([actions, np.zeros((episodes, horizon, ib.ACTION_DIM))], axis=1)
    futures = np.stack([padded[:, t : t + horizon + 1] for t in rows_t], axis=1)
    valid = rows_t[:, None] + np.arange(horizon + 1)[None, :] < steps
    return rows_t, futures, valid


def row_averages(var: np.ndarray, valid: np.ndarray) -> dict[str, np.ndarray]:
    """A floor from each row's variance ``var`` (E, rows, H + 1): ``floor`` (H + 1,), its standard error
    ``se`` over episodes, ``rows`` per horizon, ``per_episode`` (E, H + 1) and ``per_row`` (0 where
    t + h >= T)."""
    episodes = var.shape[0]
    per_row = np.where(valid, var, 0.0)
    per_episode = per_row.sum(1) / np.maximum(valid.sum(0), 1)
    se = per_episode.std(0, ddof=1) / np.sqrt(episodes) if episodes > 1 else np.full(var.shape[2], np.nan)
    return {
        "floor": per_episode.mean(0),
        "se": se,
        "rows": valid.sum(0) * episodes,
        "per_episode": per_episode,
        "per_row": per_row,
    }


def floor_for_episodes(
    states: np.ndarray,
    actions: np.ndarray,
    horizon: int = 25,
    stride: int = 1,
    continuations: int = 64,
    seed: int = 0,
    chunk: int = 1024,
    params: ib.IBParams = ib.DEFAULT_PARAMS,
) -> dict[str, np.ndarray]:
    """The best achievable reward MSE per horizon 0..``horizon`` on given episodes: full ``states`` at each
    row (E, T, STATE_DIM) and the rows' ``actions`` (E, T, 3), e.g. the test episodes of a log.

    Rows t = 0, stride, 2 stride, ...; horizon h averages the rows with t + h < T. Returns ``floor``
    (H + 1,), its standard error ``se`` over episodes, ``rows`` per horizon, ``per_episode`` (E, H + 1),
    ``per_row`` (E, rows, H + 1; 0 where t + h >= T) and at horizon 0 ``consumption_part``: the exact
    Var(c) = (1 + 0.005 c_hat)^2 averaged over the same rows (the rest of the floor is 9 Var(f)).
    """
    if min(stride, continuations - 1, chunk) < 1 or horizon < 0:
        raise ValueError("stride, chunk >= 1, horizon >= 0 and continuations >= 2")
    episodes = actions.shape[0]
    rows_t, futures, valid = row_plan(actions, horizon, stride)
    starts = states[:, rows_t].reshape(-1, ib.STATE_DIM)
    futures = futures.reshape(-1, horizon + 1, 3)
    key = jax.random.key(seed)
    parts = []
    with jax.enable_x64(True):
        for i in range(0, len(starts), chunk):
            key, sub = jax.random.split(key)
            part = (jnp.asarray(starts[i : i + chunk]), jnp.asarray(futures[i : i + chunk]))
            var = conditional_reward_variance(*part, sub, continuations, params)
            parts.append(np.asarray(var))
    var = np.concatenate(parts).reshape(episodes, len(rows_t), horizon + 1)
    # exact consumption variance at horizon 0: c_hat of the next state is deterministic given s_t, a_t
    nxt = ib.transition_numpy(starts, futures[:, 0], np.zeros((len(starts), ib.NOISE_DIM)), params)
    c_hat = ib.hidden_quantities(nxt, params)["consumption_mean"]
    c_var = (params.consumption_weight * (1.0 + params.consumption_noise * c_hat)) ** 2
    return row_averages(var, valid) | {"consumption_part": np.array(c_var.mean())}
