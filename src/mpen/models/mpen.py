"""The Markov Decision Process Extraction Network (Duell, Hans, Udluft, ESANN 2010; eq. 4-6, Fig. 1).

Parameters are a plain pytree (nested dicts of arrays) so that many networks train as one vmapped program
and save to safetensors without pickle.

    past     h_k   = f_past(h_{k-1}, z_k, a_{k-1}, valid_k)   k = -P..0, h_{-P-1} = 0, shared weights
    bridge   s_0   = tanh(W h_0 + b)                           the state (bottleneck) of size state_dim
    expand   u_0   = tanh(W s_0 + b)                           into the future network's width
    present  u_1   = f_present(u_0, a_0)
    future   u_k+1 = f_future(u_k, a_k)                        k = 1..F-1, shared weights
    reward   r_k   = g(u_k, a_k)                               k = 0..F, shared weights

``s_0`` is the Markovian state used for recall. With ``hidden_dim = 0`` (the default) the past and future
networks have the state's width and, as the paper allows when the dimensions agree, the clusters are merged:
s_0 = h_0 and u_0 = s_0 (no bridge, no expand). With ``hidden_dim = H`` both networks are H wide and s_0 is a
narrow bottleneck between them. A connector is a weight matrix with tanh ("linear", the
default) or a one-hidden-layer tanh MLP ("mlp"). The reward output g is a one-hidden-layer MLP with a linear
output, because failure (|angle| > 12 deg) is not a linearly separable function of the state.

``linear_skip=True`` adds a linear path beside every nonlinear one: each connector and the reward output add a
bias-free linear map of their own input (``tanh(W x + b) + L x``; ``g(x) + l x``). With the tanh weights at
zero the network is a linear state-space model, so linear structure (rewards in the hundreds, effects that
add up over delays, values far out in the tails where tanh saturates) need not be squeezed through tanh.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from mpen.data.transitions import Transitions
from mpen.data.windows import Normalizer, Windows, make_windows
from mpen.models.settings import MPENConfig

Params = dict


def windows_for(
    cfg: MPENConfig,
    data: Transitions,
    normalizer: Normalizer,
    n_actions: int | None,
    *,
    future: int | None = None,
    target: str | None = None,
    reward_scale: tuple[float, float] = (0.0, 1.0),
) -> Windows:
    """The windows network ``cfg`` trains on or recalls from: its past lags, its future lags (``future=0``:
    recall only) and its target (``target`` overrides it), one window per row of ``data``, with the
    auxiliary head's observation targets when ``cfg.observation_weight > 0``. With ``cfg.input_clip`` the
    past observations are clipped at +-input_clip (the targets are not)."""
    w = make_windows(
        data,
        cfg.past,
        cfg.future if future is None else future,
        normalizer,
        n_actions,
        reward_scale=reward_scale,
        target=cfg.target if target is None else target,
        with_observation=bool(cfg.observation_weight),  # make_windows: only beside reward targets
    )
    if cfg.input_clip:
        w = dataclasses.replace(w, obs=clip_inputs(w.obs, cfg.input_clip))
    return w


def clip_inputs(obs, clip: float):
    """Normalized past observations clipped at +-``clip`` (NumPy or JAX arrays; ``clip`` 0: unchanged)."""
    if not clip:
        return obs
    if isinstance(obs, np.ndarray):
        return np.clip(obs, -clip, clip).astype(obs.dtype)
    return jnp.clip(obs, -clip, clip)


def _dense(key: jax.Array, n_in: int, n_out: int) -> Params:
    return {"w": jax.random.normal(key, (n_in, n_out)) / jnp.sqrt(n_in), "b": jnp.zeros(n_out)}


def _connector_init(key: jax.Array, n_in: int, n_out: int, cfg: MPENConfig) -> Params:
    if cfg.connector == "linear":
        out = {"out": _dense(key, n_in, n_out)}
    elif cfg.connector == "mlp":
        k1, k2 = jax.random.split(key)
        out = {"hid": _dense(k1, n_in, cfg.mlp_hidden), "out": _dense(k2, cfg.mlp_hidden, n_out)}
    else:
        raise ValueError(f"unknown connector {cfg.connector!r}: use 'linear' or 'mlp'")
    if cfg.linear_skip:  # starts at zero: at initialization the network is the one without the path
        out["lin"] = {"w": jnp.zeros((n_in, n_out))}
    return out


def _connector(p: Params, x: jax.Array) -> jax.Array:
    y = x
    if "hid" in p:
        y = jnp.tanh(y @ p["hid"]["w"] + p["hid"]["b"])
    y = jnp.tanh(y @ p["out"]["w"] + p["out"]["b"])
    return y + x @ p["lin"]["w"] if "lin" in p else y


def init_params(key: jax.Array, cfg: MPENConfig) -> Params:
    """Fresh weights: normal / sqrt(fan_in), zero biases."""
    ks = jax.random.split(key, 7)
    h, s, z, a = cfg.width, cfg.state_dim, cfg.obs_dim, cfg.action_dim
    head = "reward" if cfg.target == "reward" else "observation"
    n_out = 1 if head == "reward" else z
    params: Params = {
        "past": _connector_init(ks[0], h + z + a + 1, h, cfg),
        "present": _connector_init(ks[1], h + a, h, cfg),
        "future": _connector_init(ks[2], h + a, h, cfg),
        head: {
            "hid": _dense(ks[3], h + a, cfg.reward_hidden),
            "out": _dense(ks[4], cfg.reward_hidden, n_out),
        },
    }
    if cfg.linear_skip:
        params[head]["lin"] = {"w": jnp.zeros((h + a, n_out))}
    if cfg.observation_weight:  # the auxiliary head, from its own key (the other weights stay as without it)
        k_hid, k_out = jax.random.split(jax.random.fold_in(key, 7))
        params["observation"] = {
            "hid": _dense(k_hid, h + a, cfg.reward_hidden),
            "out": _dense(k_out, cfg.reward_hidden, z),
        }
        if cfg.linear_skip:
            params["observation"]["lin"] = {"w": jnp.zeros((h + a, z))}
    if h != s:
        params["bridge"] = _connector_init(ks[5], h, s, cfg)
        params["expand"] = _connector_init(ks[6], s, h, cfg)
    return params


def encode(params: Params, obs: jax.Array, prev_action: jax.Array, valid: jax.Array) -> jax.Array:
    """The state s_0 from one window of past inputs: obs (P+1, Z), prev_action (P+1, A), valid (P+1,)."""
    width = params["past"]["out"]["b"].shape[0]

    def step(h, inputs):
        z, a, v = inputs
        h = _connector(params["past"], jnp.concatenate([h, z, a, v[None]]))
        return h, None

    h0, _ = jax.lax.scan(step, jnp.zeros(width, obs.dtype), (obs, prev_action, valid))
    return _connector(params["bridge"], h0) if "bridge" in params else h0


def _output(p: Params, s: jax.Array, a: jax.Array) -> jax.Array:
    """An output head g(s, a): one tanh layer, then linear (plus the linear skip path if it has one)."""
    x = jnp.concatenate([s, a], axis=-1)
    out = jnp.tanh(x @ p["hid"]["w"] + p["hid"]["b"]) @ p["out"]["w"] + p["out"]["b"]
    if "lin" in p:
        out = out + x @ p["lin"]["w"]
    return out


def reward_head(params: Params, s: jax.Array, a: jax.Array) -> jax.Array:
    """g(s_t, a_t): the predicted reward of one transition (the predicted observation z_t, shape (Z,), for
    a network with ``target="observation"``, whose head is stored as ``params["observation"]``)."""
    if "reward" in params:
        return _output(params["reward"], s, a)[..., 0]
    return _output(params["observation"], s, a)


def observation_head(params: Params, s: jax.Array, a: jax.Array) -> jax.Array:
    """The auxiliary head of a network with ``observation_weight > 0``: the predicted z_t, shape (Z,)."""
    return _output(params["observation"], s, a)


def transition(params: Params, s: jax.Array, a: jax.Array, present: bool) -> jax.Array:
    """s_{t+1} from s_t and a_t: f_present at t = 0, f_future afterwards."""
    return _connector(params["present" if present else "future"], jnp.concatenate([s, a], axis=-1))


def expand(params: Params, s0: jax.Array) -> jax.Array:
    """u_0: the state in the future network's width (identity when the clusters are merged)."""
    return _connector(params["expand"], s0) if "expand" in params else s0


def rollout_rewards(params: Params, s0: jax.Array, future_action: jax.Array) -> jax.Array:
    """Predicted rewards r_0..r_F for a given action sequence a_0..a_F (F+1, A)."""
    u0 = expand(params, s0)
    r0 = reward_head(params, u0, future_action[0])
    s1 = transition(params, u0, future_action[0], present=True)

    def step(s, a):
        return transition(params, s, a, present=False), reward_head(params, s, a)

    _, rs = jax.lax.scan(step, s1, future_action[1:])
    return jnp.concatenate([r0[None], rs])


def rollout_both(params: Params, s0: jax.Array, future_action: jax.Array) -> tuple[jax.Array, jax.Array]:
    """:func:`rollout_rewards` and, from the same states, the auxiliary head's observations (F+1, Z)."""
    u0 = expand(params, s0)
    s1 = transition(params, u0, future_action[0], present=True)

    def step(s, a):
        return transition(params, s, a, present=False), (
            reward_head(params, s, a),
            observation_head(params, s, a),
        )

    _, (rs, zs) = jax.lax.scan(step, s1, future_action[1:])
    r0, z0 = reward_head(params, u0, future_action[0]), observation_head(params, u0, future_action[0])
    return jnp.concatenate([r0[None], rs]), jnp.concatenate([z0[None], zs])


def predict(params: Params, obs, prev_action, valid, future_action) -> jax.Array:
    """Predicted rewards for one window (the network of Fig. 1 end to end)."""
    return rollout_rewards(params, encode(params, obs, prev_action, valid), future_action)


def masked_sq_error(
    params: Params,
    batch: dict,
    weight: jax.Array,
    horizon_weight: jax.Array | None = None,
    observation_weight: float = 0.0,
    observation_columns: tuple[int, ...] = (),
) -> tuple[jax.Array, jax.Array]:
    """Sum of weighted, masked squared reward errors (eq. 6) over a batch, and the sum of the weights.

    ``weight`` (B,) weighs the windows, ``horizon_weight`` (F+1,) the horizons 0..F (default all 1).
    For an observation-predicting network ``batch["reward"]`` holds the targets z (B, F+1, Z) and the error
    of a step is the mean over the Z observables (eq. 3). With ``observation_weight > 0`` (a network with
    the auxiliary head and ``batch["observation"]`` (B, F+1, Z)) a step's error is the reward's squared
    error plus ``observation_weight`` times the mean squared error of the observations (of those in
    ``observation_columns`` only, when given)."""
    w = batch["mask"] * weight[:, None]
    if horizon_weight is not None:
        w = w * horizon_weight[None, :]
    if observation_weight:
        s0 = jax.vmap(encode, in_axes=(None, 0, 0, 0))(
            params, batch["obs"], batch["prev_action"], batch["valid"]
        )
        pred, pred_z = jax.vmap(rollout_both, in_axes=(None, 0, 0))(params, s0, batch["future_action"])
        miss = (pred_z - batch["observation"]) ** 2
        if observation_columns:
            miss = miss[..., jnp.asarray(observation_columns)]
        err = (pred - batch["reward"]) ** 2 + observation_weight * miss.mean(-1)
        return jnp.sum(w * err), jnp.sum(w)
    pred = jax.vmap(predict, in_axes=(None, 0, 0, 0, 0))(
        params, batch["obs"], batch["prev_action"], batch["valid"], batch["future_action"]
    )
    err = (pred - batch["reward"]) ** 2
    if err.ndim == 3:
        err = err.mean(-1)
    return jnp.sum(w * err), jnp.sum(w)
