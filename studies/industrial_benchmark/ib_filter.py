"""What the Industrial Benchmark's log tells about its hidden fatigue: the exact Bayes filter (a particle
filter with the plant's own likelihood), and the floor of reward forecasting from the observations alone.

Of the hidden state (:data:`~mpen.envs.industrial_benchmark.STATE_NAMES`) only the two fatigue latents
h_v, h_g are random given the log: the goldstone state and the cost history are functions of the observed
v, g, h, p from the known start. Each step draws a noise eta per latent (an exponential base noise and a
Bernoulli spike, whose law depends only on the effective actions alpha, beta, known from the observation)
and shows a = max(eta_v, eta_g) in the fatigue, f = f_b (1 + 2 a) / 3; unless a latent has amplified to its
maximum ("bad"), when a = sigmoid(N(2.4, 0.4)) instead. So the observation weighs a particle only by
whether it is bad, and given a (not bad) the two etas follow their joint law conditioned on their maximum.
:func:`filter_episode` does exactly that: exact likelihoods (:func:`eta_pdf`, :func:`eta_cdf` in closed
form up to one tabulated integral), exact conditional proposals, resampling when the weights degenerate.

:func:`observation_floor` is E[Var(r_{t+h} | o_0..o_t, a_0..a_{t+h})], the best MSE of any forecaster of
the log's reward that sees only its observations and actions (however long its memory): the variance of
the reward over noise paths started from posterior draws of the latents. It lies above the full-state floor
of :mod:`ib_floor` by the variance the hidden fatigue adds.
"""

from __future__ import annotations

from functools import lru_cache

import jax
import jax.numpy as jnp
import numpy as np
from ib_floor import _rewards, row_averages, row_plan

from mpen.envs import industrial_benchmark as ib

_GRID = np.linspace(0.0, 1.0, 8193)
_TINY = 1e-12


def _base_pdf(x: np.ndarray) -> np.ndarray:
    """Density of the base noise tanh(E / 20), E ~ Exp(1) (= 2 (sigmoid(0.1 E) - 1/2)), on [0, 1)."""
    return 20.0 * (1.0 - x) ** 9 / (1.0 + x) ** 11


def _base_cdf(x: np.ndarray) -> np.ndarray:
    return 1.0 - ((1.0 - x) / (1.0 + x)) ** 10


def _cumulative(y: np.ndarray) -> np.ndarray:
    """Trapezoidal integral of ``y`` over :data:`_GRID` from 0."""
    return np.concatenate([[0.0], np.cumsum(0.5 * (y[1:] + y[:-1]) * np.diff(_GRID))])


# g(y) = base_pdf(y) / (1 - y), the density of a spike started at y per unit of its length, and y g(y)
_SPIKE_DENSITY = 20.0 * (1.0 - _GRID) ** 8 / (1.0 + _GRID) ** 11
_G = _cumulative(_SPIKE_DENSITY)
_YG = _cumulative(_GRID * _SPIKE_DENSITY)


def _spike(effective: float) -> tuple[float, float]:
    """(probability, scale) of the spike for an effective action: eta = e0 + (1 - e0) u scale."""
    probability = float(np.clip(effective, 0.001, 0.999))
    scale = float(effective)
    return (probability, scale) if scale > 1e-9 else (0.0, 0.0)


def _spike_start(x: np.ndarray, e: float) -> np.ndarray:
    """The lowest base noise from which a spike of scale ``e`` reaches ``x``: max(0, (x - e) / (1 - e))."""
    return np.maximum(0.0, (x - e) / max(1.0 - e, _TINY))


def eta_pdf(x: np.ndarray, effective: float) -> np.ndarray:
    """Density at ``x`` in [0, 1) of a fatigue latent's noise eta under the effective action."""
    x = np.asarray(x, np.float64)
    p, e = _spike(effective)
    if p == 0.0:
        return _base_pdf(x)
    lo = _spike_start(x, e)
    spike = (np.interp(x, _GRID, _G) - np.interp(lo, _GRID, _G)) / e
    return (1.0 - p) * _base_pdf(x) + p * spike


def eta_cdf(x: np.ndarray, effective: float) -> np.ndarray:
    """P(eta <= x) of a fatigue latent's noise under the effective action."""
    x = np.asarray(x, np.float64)
    p, e = _spike(effective)
    if p == 0.0:
        return _base_cdf(x)
    lo = _spike_start(x, e)
    g = np.interp(x, _GRID, _G) - np.interp(lo, _GRID, _G)
    yg = np.interp(x, _GRID, _YG) - np.interp(lo, _GRID, _YG)
    return (1.0 - p) * _base_cdf(x) + p * (_base_cdf(lo) + (x * g - yg) / e)


def bad_alpha_pdf(a: np.ndarray, params: ib.IBParams = ib.DEFAULT_PARAMS) -> np.ndarray:
    """Density of a = sigmoid(N(mean, sd)), the fatigue's noise once a latent is at its maximum."""
    a = np.clip(np.asarray(a, np.float64), _TINY, 1.0 - _TINY)
    z = (np.log(a / (1.0 - a)) - params.bad_alpha_mean) / params.bad_alpha_sd
    return np.exp(-0.5 * z * z) / (np.sqrt(2.0 * np.pi) * params.bad_alpha_sd * a * (1.0 - a))


def fatigue_signal(observation: np.ndarray, params: ib.IBParams = ib.DEFAULT_PARAMS) -> np.ndarray:
    """The noise a = (3 f / f_b - 1) / 2 that an observation [p, v, g, h, f, c] (..., 6) shows in its
    fatigue; NaN where the fatigue base f_b is 0 (then f = 0 whatever the noise)."""
    o = np.asarray(observation, np.float64)
    base = ib.fatigue_base(o[..., ib.V], o[..., ib.G], params)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(base > 1e-9, (3.0 * o[..., ib.F] / base - 1.0) / 2.0, np.nan)


def _prior_eta(rng: np.random.Generator, effective: float, n: int) -> np.ndarray:
    """``n`` draws of eta from its law (the benchmark's own transformation of its noise)."""
    p, e = _spike(effective)
    base = np.tanh(rng.standard_exponential(n) / 20.0)
    spike = rng.random(n) < p
    return base + (1.0 - base) * rng.random(n) * e * spike


def _below(rng: np.random.Generator, effective: float, bound: float, n: int) -> np.ndarray:
    """``n`` draws of eta conditioned on eta <= ``bound`` (inverse CDF on the grid)."""
    cdf = eta_cdf(_GRID, effective)
    top = float(np.interp(bound, _GRID, cdf))
    return np.minimum(np.interp(rng.random(n) * top, cdf, _GRID), bound)


def _next_latent(hidden: np.ndarray, effective: float, eta: np.ndarray, params: ib.IBParams) -> np.ndarray:
    if effective <= params.action_tolerance:
        return np.full_like(hidden, effective)
    amplified = np.minimum(params.amplification_max, params.amplification * hidden)
    return np.where(hidden >= params.amplification_start, amplified, params.latent_decay * hidden + eta / 3.0)


def _is_bad(hv: np.ndarray, hg: np.ndarray, alpha: float, beta: float, params: ib.IBParams) -> np.ndarray:
    """Whether the step makes a particle bad: decided before its noise (only amplification reaches 5)."""
    zero = np.zeros_like(hv)
    nv, ng = _next_latent(hv, alpha, zero, params), _next_latent(hg, beta, zero, params)
    return np.maximum(nv, ng) == params.amplification_max


@lru_cache(maxsize=8)
def _bad_moments(params: ib.IBParams) -> tuple[float, float]:
    """Mean and variance of sigmoid(N(mean, sd)) (the bad state's noise) by quadrature."""
    z = np.linspace(-8.0, 8.0, 4001)
    w = np.exp(-0.5 * z * z)
    w /= w.sum()
    a = 1.0 / (1.0 + np.exp(-(params.bad_alpha_mean + params.bad_alpha_sd * z)))
    mean = float(np.sum(w * a))
    return mean, float(np.sum(w * a * a) - mean**2)


def _max_moments(alpha: float, beta: float) -> tuple[float, float]:
    """Mean and variance of max(eta_v, eta_g) under the effective actions."""
    tail = 1.0 - eta_cdf(_GRID, alpha) * eta_cdf(_GRID, beta)
    mean = float(np.trapezoid(tail, _GRID))
    return mean, float(np.trapezoid(2.0 * _GRID * tail, _GRID) - mean**2)


def reward_variance_now(
    state: np.ndarray, action: np.ndarray, latents: np.ndarray, params: ib.IBParams = ib.DEFAULT_PARAMS
) -> float:
    """Var(r_t | s_t, a_t) in closed form when the latents of ``state`` are known only as draws ``latents``
    (K, 2) (one draw: the full-state variance): w_f^2 (2 f_b / 3)^2 Var(a) + (w_c (1 + 0.005 c_hat))^2 of
    the next state, Var(a) that of the mixture of the bad state's sigmoid (the draws' share that the step
    makes bad) and max(eta_v, eta_g)."""
    nxt = ib.transition_numpy(state, action, np.zeros(ib.NOISE_DIM), params)
    alpha, beta = (float(x) for x in ib.effective_actions(nxt[ib.V], nxt[ib.G], nxt[ib.P]))
    p_bad = float(_is_bad(latents[:, 0], latents[:, 1], alpha, beta, params).mean())
    m_n, v_n = _max_moments(alpha, beta)
    m_b, v_b = _bad_moments(params)
    var_a = p_bad * v_b + (1.0 - p_bad) * v_n + p_bad * (1.0 - p_bad) * (m_b - m_n) ** 2
    scale = 2.0 * float(ib.fatigue_base(nxt[ib.V], nxt[ib.G], params)) / 3.0
    c_hat = float(ib.hidden_quantities(nxt, params)["consumption_mean"])
    c_sd = params.consumption_weight * (1.0 + params.consumption_noise * c_hat)
    return params.fatigue_weight**2 * scale**2 * var_a + c_sd**2


def filter_episode(
    observations: np.ndarray,
    particles: int = 2000,
    draws: int = 64,
    seed: int = 0,
    params: ib.IBParams = ib.DEFAULT_PARAMS,
    initial: np.ndarray | None = None,
) -> np.ndarray:
    """Posterior draws of the latents (h_v, h_g) at each row of one episode, (T, ``draws``, 2), given its
    observations (T, 6) up to and including that row, from the known start (latents 0 before the reset's
    step, whose outcome is row 0) or from ``initial`` (particles, 2): draws of the latents before the first
    row's step (a later stretch of an episode, seen through a window). ``particles`` weighted particles; the
    draws are resampled from them."""
    obs = np.asarray(observations, np.float64)
    if obs.ndim != 2 or obs.shape[1] < ib.N_OBS or min(particles, draws) < 1:
        raise ValueError("observations must be (T, 6); particles and draws >= 1")
    rng = np.random.default_rng(seed)
    if initial is None:
        hv, hg = np.zeros(particles), np.zeros(particles)
    else:
        start = np.asarray(initial, np.float64)
        if start.shape != (particles, 2):
            raise ValueError(f"initial must be ({particles}, 2), got {start.shape}")
        hv, hg = start[:, 0].copy(), start[:, 1].copy()
    logw = np.zeros(particles)
    signal = fatigue_signal(obs, params)
    alphas, betas = ib.effective_actions(obs[:, ib.V], obs[:, ib.G], obs[:, ib.P])
    out = np.empty((len(obs), draws, 2))
    for t in range(len(obs)):
        alpha, beta, a = float(alphas[t]), float(betas[t]), float(signal[t])
        bad = _is_bad(hv, hg, alpha, beta, params)
        eta_v, eta_g = _prior_eta(rng, alpha, particles), _prior_eta(rng, beta, particles)
        if np.isfinite(a):
            a = min(max(a, 0.0), 1.0 - 1e-9)
            fv, fg = float(eta_pdf(a, alpha)), float(eta_pdf(a, beta))
            cv, cg = float(eta_cdf(a, alpha)), float(eta_cdf(a, beta))
            p_max = fv * cg + fg * cv
            good = ~bad
            n_good = int(good.sum())
            if n_good and p_max > 0.0:
                v_is_max = rng.random(n_good) < fv * cg / p_max
                eta_v[good] = np.where(v_is_max, a, _below(rng, alpha, a, n_good))
                eta_g[good] = np.where(v_is_max, _below(rng, beta, a, n_good), a)
            with np.errstate(divide="ignore"):
                logw = logw + np.where(bad, np.log(bad_alpha_pdf(a, params)), np.log(max(p_max, 0.0)))
        hv, hg = _next_latent(hv, alpha, eta_v, params), _next_latent(hg, beta, eta_g, params)
        if not np.isfinite(logw.max()):
            logw = np.zeros(particles)  # no particle explains the row: start the weights afresh
        w = np.exp(logw - logw.max())
        w /= w.sum()
        pick = rng.choice(particles, size=draws, p=w)
        out[t, :, 0], out[t, :, 1] = hv[pick], hg[pick]
        if 1.0 / np.sum(w * w) < particles / 2:  # systematic resampling
            idx = np.searchsorted(np.cumsum(w), (rng.random() + np.arange(particles)) / particles)
            idx = np.minimum(idx, particles - 1)
            hv, hg, logw = hv[idx], hg[idx], np.zeros(particles)
    return out


def _predictive_moments(
    states: jax.Array, actions: jax.Array, key: jax.Array, params: ib.IBParams
) -> tuple[jax.Array, jax.Array]:
    """Mean and variance over the K posterior states of each row (N, K, STATE_DIM) of one noise path's
    rewards under the row's actions (N, H + 1, 3): two (N, H + 1) arrays."""
    n, k = states.shape[:2]
    keys = jax.random.split(key, n * k).reshape(n, k)

    def per_row(row_states: jax.Array, acts: jax.Array, ks: jax.Array) -> tuple[jax.Array, jax.Array]:
        paths = jax.vmap(lambda s, kk: _rewards(s, acts.astype(s.dtype), kk, params))(row_states, ks)
        return jnp.mean(paths, axis=0), jnp.var(paths, axis=0, ddof=1)

    return jax.vmap(per_row)(states, actions, keys)


_predictive_moments_jit = jax.jit(_predictive_moments, static_argnames=("params",))


def observation_floor(
    states: np.ndarray,
    actions: np.ndarray,
    horizon: int = 25,
    stride: int = 1,
    particles: int = 2000,
    draws: int = 64,
    seed: int = 0,
    chunk: int = 256,
    params: ib.IBParams = ib.DEFAULT_PARAMS,
    rewards: np.ndarray | None = None,
) -> dict[str, np.ndarray]:
    """The best reward MSE per horizon 0..``horizon`` for a forecaster of the observations, on episodes
    given by their full ``states`` (E, T, STATE_DIM) and ``actions`` (E, T, 3), as
    :func:`ib_floor.floor_for_episodes` counts rows (t = 0, stride, ...; t + h < T).

    Row t's posterior draws of the latents replace the true ones in s_t (the rest of s_t is a function of
    the observed history); one noise path per draw. Returns ``floor``, ``se`` over episodes, ``rows``,
    ``per_episode``, ``per_row`` (E, rows, H + 1; 0 where t + h >= T), ``per_row_mean`` (the best forecast
    E[r_{t+h} | o_0..o_t, a_0..a_{t+h}], the same shape), ``p_bad`` (E, T: the posterior
    probability that the row's state is bad) and, given the episodes' ``rewards`` (E, T), ``mse``: the
    error of the forecaster that attains the floor (the mean of the draws' paths) against them.
    """
    if min(stride, draws - 1, chunk) < 1 or horizon < 0:
        raise ValueError("stride, chunk >= 1, horizon >= 0 and draws >= 2")
    episodes, steps = actions.shape[:2]
    rows_t, futures, valid = row_plan(actions, horizon, stride)
    key = jax.random.key(seed)
    var = np.zeros((episodes, len(rows_t), horizon + 1))
    mean = np.zeros_like(var)
    p_bad = np.zeros((episodes, steps))
    for e in range(episodes):
        post = filter_episode(states[e, :, : ib.N_OBS], particles, draws, seed + e, params)
        p_bad[e] = (post.max(-1) == params.amplification_max).mean(-1)
        start = np.repeat(states[e, rows_t][:, None], draws, axis=1)
        start[..., ib.HIDDEN_V], start[..., ib.HIDDEN_G] = post[rows_t, :, 0], post[rows_t, :, 1]
        with jax.enable_x64(True):
            for i in range(0, len(rows_t), chunk):
                key, sub = jax.random.split(key)
                part = (jnp.asarray(start[i : i + chunk]), jnp.asarray(futures[e, i : i + chunk]))
                m, v = _predictive_moments_jit(*part, sub, params)
                mean[e, i : i + chunk], var[e, i : i + chunk] = np.asarray(m), np.asarray(v)
    out = row_averages(var, valid) | {"per_row_mean": np.where(valid, mean, 0.0), "p_bad": p_bad}
    if rewards is not None:
        index = np.minimum(rows_t[:, None] + np.arange(horizon + 1)[None, :], steps - 1)
        sq_err = np.where(valid, (out["per_row_mean"] - rewards[:, index]) ** 2, 0.0)
        out["mse"] = (sq_err.sum(1) / np.maximum(valid.sum(0), 1)).mean(0)
    return out
