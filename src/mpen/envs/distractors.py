"""Distractor observables: dynamical subsystems that neither depend on the actions nor affect the reward.

The partially observable cart-pole with ``D`` distractors shows (x, x_dot, angle) followed by the ``D``
observables of this module. They test the MPEN's central claim (a network trained on rewards leaves
irrelevant dynamics out of its state, a network trained to predict all observables cannot). Four kinds:

- ``cp``: the full 4-D state (x, x_dot, angle, angular velocity) of a second, uncontrolled cart-pole with the
  same physics, pushed by uniformly random forces (even-numbered ones) or by no force (odd-numbered ones);
  it restarts from the usual reset distribution when it falls. Its dynamics are exactly as rich as the
  relevant ones, and its observables look like the relevant ones.
- ``osc``: a sine with a random period (8-100 steps, log-uniform), a random phase at reset, phase noise
  (sd 0.05 rad per step) and a small additive noise (5 % of the amplitude).
- ``ar``: a slowly mixing AR(1) process y' = a y + sd sqrt(1 - a^2) e, a uniform in [0.9, 0.99]
  (10-100 steps to mix), started from its stationary distribution.
- ``ou``: a random walk pulled back when it leaves a band: y' = y + (b/10) e - 0.1 (y - clip(y, -b, b)),
  started uniform in [-b, b] (about uniform there, mixing over hundreds of steps).

Allocation: ``D // 8`` cart-poles (4 observables each), the remaining observables cycle osc, ar, ou;
order of the observables: cart-poles, then all osc, all ar, all ou (see :func:`column_names`). Each osc,
ar and ou observable has a standard deviation drawn log-uniformly in [0.1, 0.5], the range of the relevant
observables under random actions (x 0.13, angle 0.09, x_dot 0.46). The subsystems' constants (periods,
coefficients, scales) are fixed per plant by :func:`make_params` (``seed``, default 0); their random
stream comes from the key (JAX) or generator (NumPy) the caller passes, so the same key gives the same
stream and the stream never sees an action.

:func:`reset` / :func:`step` / :func:`observe` are pure JAX (jit/vmap-able, float32); :func:`reset_numpy` /
:func:`step_numpy` are the float64 NumPy twin for files and for running a policy (same dynamics, NumPy's
random numbers).
"""

from __future__ import annotations

import math
from types import ModuleType
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mpen.envs.cartpole import DEFAULT_PARAMS, N_ACTIONS, STATE_NAMES, _euler_step, _failed

KINDS = ("cp", "osc", "ar", "ou")
PHASE_NOISE = 0.05  # rad per step
OSC_OBS_NOISE = 0.05  # additive noise, relative to the amplitude
OU_PULL = 0.1  # pull-back rate outside the band
OU_STEP = 0.1  # random-walk step sd, relative to the band half-width
SD_RANGE = (0.1, 0.5)  # standard deviations of the osc, ar and ou observables (log-uniform)


class DistractorParams(NamedTuple):
    """Fixed constants of the distractor subsystems of one plant (NumPy arrays; sizes give the counts)."""

    osc_omega: np.ndarray  # (n_osc,) angular frequency in rad per step
    osc_amp: np.ndarray  # (n_osc,) amplitude (sd * sqrt 2)
    ar_a: np.ndarray  # (n_ar,) AR(1) coefficient
    ar_sd: np.ndarray  # (n_ar,) stationary standard deviation
    ou_band: np.ndarray  # (n_ou,) half-width b of the free band
    cart_force: np.ndarray  # (n_cart,) 1.0: uniformly random force, 0.0: no force

    @property
    def dim(self) -> int:
        return 4 * len(self.cart_force) + len(self.osc_omega) + len(self.ar_a) + len(self.ou_band)


def counts(d: int) -> dict[str, int]:
    """How many subsystems of each kind ``d`` observables hold (cart-poles count 4 observables each)."""
    if isinstance(d, bool) or not isinstance(d, int | np.integer) or d < 0:
        raise ValueError(f"distractors must be a non-negative integer, got {d!r}")
    n_cart = int(d) // 8
    rest = int(d) - 4 * n_cart
    return {"cp": n_cart, "osc": (rest + 2) // 3, "ar": (rest + 1) // 3, "ou": rest // 3}


def make_params(d: int, seed: int = 0) -> DistractorParams:
    """The constants of ``d`` distractor observables (module docstring); same d and seed, same plant."""
    n = counts(d)
    rng = np.random.default_rng([int(seed), int(d), 7919])

    def sd(k: int) -> np.ndarray:
        return np.exp(rng.uniform(math.log(SD_RANGE[0]), math.log(SD_RANGE[1]), k))

    period = np.exp(rng.uniform(math.log(8.0), math.log(100.0), n["osc"]))
    osc_amp = sd(n["osc"]) * math.sqrt(2.0)
    ar_a = rng.uniform(0.9, 0.99, n["ar"])
    ar_sd = sd(n["ar"])
    ou_band = sd(n["ou"]) * math.sqrt(3.0)  # a uniform on [-b, b] has sd b / sqrt 3
    cart_force = (np.arange(n["cp"]) % 2 == 0).astype(np.float64)
    return DistractorParams(2 * math.pi / period, osc_amp, ar_a, ar_sd, ou_band, cart_force)


def column_names(params: DistractorParams, prefix: str = "d_") -> list[str]:
    """Names of the observables in observation order, e.g. ``d_cp0_x, ..., d_osc0, d_ar0, d_ou0``."""
    names = [f"{prefix}cp{i}_{v}" for i in range(len(params.cart_force)) for v in STATE_NAMES]
    for kind, arr in (("osc", params.osc_omega), ("ar", params.ar_a), ("ou", params.ou_band)):
        names += [f"{prefix}{kind}{i}" for i in range(len(arr))]
    return names


def column_kinds(params: DistractorParams) -> list[str]:
    """The kind (cp, osc, ar, ou) of every observable, in observation order."""
    return [n.split("_")[1].rstrip("0123456789") for n in column_names(params)]


# ------------------------------------------------------------------------------------------------------
# dynamics shared by the JAX core and the NumPy twin; noise is drawn by the caller


def _osc_value(phase, noise, params: DistractorParams, xp: ModuleType):
    amp = xp.asarray(params.osc_amp, dtype=phase.dtype)
    return amp * xp.sin(phase) + OSC_OBS_NOISE * amp * noise


def _initial(noise: dict, params: DistractorParams, xp: ModuleType) -> dict:
    """A fresh state from noise: u_phase, n_osc (standard normal), n_ar, u_ou, u_cart (uniform [0, 1))."""
    dt = noise["n_ar"].dtype
    band = xp.asarray(params.ou_band, dtype=dt)
    b = DEFAULT_PARAMS.reset_bound
    phase = 2 * math.pi * noise["u_phase"]
    return {
        "phase": phase,
        "osc": _osc_value(phase, noise["n_osc"], params, xp),
        "ar": xp.asarray(params.ar_sd, dtype=dt) * noise["n_ar"],
        "ou": band * (2 * noise["u_ou"] - 1),
        "cart": b * (2 * noise["u_cart"] - 1),
    }


def _advance(state: dict, noise: dict, params: DistractorParams, xp: ModuleType) -> dict:
    """One step from noise: n_phase, n_osc, n_ar, n_ou (normal), a_cart (ints < 3), u_cart (uniform)."""
    dt = state["ar"].dtype
    phase = state["phase"] + xp.asarray(params.osc_omega, dtype=dt) + PHASE_NOISE * noise["n_phase"]
    phase = xp.mod(phase, 2 * math.pi)
    a = xp.asarray(params.ar_a, dtype=dt)
    ar = a * state["ar"] + xp.asarray(params.ar_sd, dtype=dt) * xp.sqrt(1 - a * a) * noise["n_ar"]
    band = xp.asarray(params.ou_band, dtype=dt)
    y = state["ou"]
    ou = y + OU_STEP * band * noise["n_ou"] - OU_PULL * (y - xp.clip(y, -band, band))
    c = state["cart"]
    force = (noise["a_cart"].astype(dt) - 1) * DEFAULT_PARAMS.force_mag * xp.asarray(params.cart_force, dt)
    nxt = xp.stack(_euler_step(c[:, 0], c[:, 1], c[:, 2], c[:, 3], force, DEFAULT_PARAMS, xp), axis=-1)
    fell = _failed(nxt[:, 0], nxt[:, 2], DEFAULT_PARAMS)
    restart = DEFAULT_PARAMS.reset_bound * (2 * noise["u_cart"] - 1)
    cart = xp.where(fell[:, None], restart, nxt)
    return {
        "phase": phase,
        "osc": _osc_value(phase, noise["n_osc"], params, xp),
        "ar": ar,
        "ou": ou,
        "cart": cart,
    }


def _sizes(params: DistractorParams) -> dict[str, int]:
    return {
        "osc": len(params.osc_omega),
        "ar": len(params.ar_a),
        "ou": len(params.ou_band),
        "cart": len(params.cart_force),
    }


# ------------------------------------------------------------------------------------------------------
# JAX core


def reset(key: jax.Array, params: DistractorParams) -> dict:
    """A fresh distractor state (float32 arrays) drawn from ``key``."""
    n = _sizes(params)
    k = jax.random.split(key, 5)
    noise = {
        "u_phase": jax.random.uniform(k[0], (n["osc"],)),
        "n_osc": jax.random.normal(k[1], (n["osc"],)),
        "n_ar": jax.random.normal(k[2], (n["ar"],)),
        "u_ou": jax.random.uniform(k[3], (n["ou"],)),
        "u_cart": jax.random.uniform(k[4], (n["cart"], 4)),
    }
    return _initial(noise, params, jnp)


def step(state: dict, key: jax.Array, params: DistractorParams) -> dict:
    """The next distractor state; its randomness comes from ``key`` only (no action enters)."""
    n = _sizes(params)
    k = jax.random.split(key, 6)
    noise = {
        "n_phase": jax.random.normal(k[0], (n["osc"],)),
        "n_osc": jax.random.normal(k[1], (n["osc"],)),
        "n_ar": jax.random.normal(k[2], (n["ar"],)),
        "n_ou": jax.random.normal(k[3], (n["ou"],)),
        "a_cart": jax.random.randint(k[4], (n["cart"],), 0, N_ACTIONS),
        "u_cart": jax.random.uniform(k[5], (n["cart"], 4)),
    }
    return _advance(state, noise, params, jnp)


def observe(state: dict) -> Any:
    """The D observables: cart-poles (4 each), then osc, ar, ou (works on JAX and NumPy states)."""
    xp = jnp if isinstance(state["ar"], jax.Array) else np
    return xp.concatenate([state["cart"].reshape(-1), state["osc"], state["ar"], state["ou"]])


# ------------------------------------------------------------------------------------------------------
# float64 NumPy twin


def reset_numpy(rng: np.random.Generator, params: DistractorParams) -> dict:
    n = _sizes(params)
    noise = {
        "u_phase": rng.random(n["osc"]),
        "n_osc": rng.standard_normal(n["osc"]),
        "n_ar": rng.standard_normal(n["ar"]),
        "u_ou": rng.random(n["ou"]),
        "u_cart": rng.random((n["cart"], 4)),
    }
    return _initial(noise, params, np)


def step_numpy(state: dict, rng: np.random.Generator, params: DistractorParams) -> dict:
    n = _sizes(params)
    noise = {
        "n_phase": rng.standard_normal(n["osc"]),
        "n_osc": rng.standard_normal(n["osc"]),
        "n_ar": rng.standard_normal(n["ar"]),
        "n_ou": rng.standard_normal(n["ou"]),
        "a_cart": rng.integers(0, N_ACTIONS, n["cart"]),
        "u_cart": rng.random((n["cart"], 4)),
    }
    return _advance(state, noise, params, np)


def simulate_numpy(n_steps: int, params: DistractorParams, seed: int = 0) -> np.ndarray:
    """A stream of ``n_steps`` observations (n_steps, D), float64, from one continuous run."""
    rng = np.random.default_rng([int(seed), 104729])
    state = reset_numpy(rng, params)
    out = np.zeros((n_steps, params.dim))
    for t in range(n_steps):
        out[t] = observe(state)
        state = step_numpy(state, rng, params)
    return out


def stream_jax(key: jax.Array, n_steps: int, params: DistractorParams) -> jax.Array:
    """A stream of ``n_steps`` observations (n_steps, D) from the JAX core (one continuous run)."""
    k0, k1 = jax.random.split(key)

    def body(state, k):
        return step(state, k, params), observe(state)

    _, obs = jax.lax.scan(body, reset(k0, params), jax.random.split(k1, n_steps))
    return obs
