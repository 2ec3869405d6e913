"""Neural fitted Q iteration (NFQ; Riedmiller, ECML 2005) on continuous states, batched over trials.

A Q network maps a continuous state to one value per discrete action (the "all actions out" form of NFQ: one
forward pass gives every Q(s, a); the original fed the action as an input, which is the same function class).
Each fitted-Q iteration freezes the current network, builds targets on all transitions so far

    y = r + gamma * max_a' Q_frozen(s', a')      (y = r after a failure: the failure is absorbing)

and fits the network to them by supervised regression on the taken action's output. Everything is a pure
function of a trial's arrays and is vmapped over trials, so all trials of a condition fit as one program.

The network is an MLP with tanh hidden layers and a linear output; its input is standardized by the mean and
standard deviation of the states it was fitted on (kept in the parameters, so a policy needs nothing else).
``scaling="whiten"`` also rotates and scales the standardized input to identity covariance (PCA whitening):
inputs that carry their information in small differences of large, correlated values (a velocity hidden in
two stacked positions) become separate, unit-variance directions. "fixed" and "whiten" fit the scaling once,
on the first fit's data, and keep it, so that a warm-started network's first layer keeps meaning what it
learned; "refit" and "whiten-refit" recompute it at every fit.

An ensemble (``ensemble=K``) fits K networks side by side from their own initializations and minibatches;
targets and actions use the members' mean Q, or with ``pessimism=k`` a lower confidence bound, mean - k sd:
an action whose value the members disagree on (far from the data) is avoided, and so are the states it
leads to.
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import optax

from mpen.rl.settings import NFQConfig


def init_q(key: jax.Array, in_dim: int, n_actions: int, hidden: tuple[int, ...]) -> dict:
    """A fresh Q network (input scaling: identity)."""
    sizes = (in_dim, *hidden, n_actions)
    layers = {}
    keys = jax.random.split(key, len(sizes) - 1)
    for i, (k, n_in, n_out) in enumerate(zip(keys, sizes[:-1], sizes[1:], strict=True)):
        scale = 1.0 / jnp.sqrt(n_in) if i < len(sizes) - 2 else 0.01 / jnp.sqrt(n_in)
        layers[f"l{i}"] = {"w": jax.random.normal(k, (n_in, n_out)) * scale, "b": jnp.zeros(n_out)}
    return {"mean": jnp.zeros(in_dim), "std": jnp.ones(in_dim), "layers": layers}


def q_values(q: dict, x: jax.Array) -> jax.Array:
    """Q(x, a) for every action: (..., n_actions); for an ensemble (weights with a leading member axis) the
    members' mean, less ``q["pessimism"]`` times their standard deviation where given."""
    if q["layers"]["l0"]["w"].ndim == 3:
        members = jax.vmap(lambda lay: q_values({**q, "layers": lay}, x))(q["layers"])
        if "pessimism" in q:  # act and bootstrap on a lower confidence bound of the members
            return members.mean(0) - q["pessimism"] * members.std(0)
        return members.mean(0)
    h = (x - q["mean"]) / q["std"]
    if "proj" in q:
        h = h @ q["proj"]
    layers = q["layers"]
    n = len(layers)
    for i in range(n):
        h = h @ layers[f"l{i}"]["w"] + layers[f"l{i}"]["b"]
        if i < n - 1:
            h = jnp.tanh(h)
    return h


def as_head(q: dict) -> dict:
    """The network as a deployable controller head (float64 NumPy, :func:`mpen.deploy.policy.head_outputs`):
    the
    whitening folded into the first layer, the fitting flag dropped, "pessimism" kept for an ensemble."""
    q = jax.tree.map(lambda v: np.asarray(v, np.float64), q)
    layers = {k: dict(v) for k, v in q["layers"].items()}
    if "proj" in q:  # ((x - mean) / std) @ proj @ W0 = ((x - mean) / std) @ (proj @ W0)
        layers["l0"]["w"] = np.einsum("ij,...jk->...ik", q["proj"], layers["l0"]["w"])
    head = {"mean": q["mean"], "std": q["std"], "layers": layers}
    if "pessimism" in q and layers["l0"]["w"].ndim == 3:
        head["pessimism"] = np.reshape(q["pessimism"], (1,))
    return head


def greedy_action(q: dict, x: jax.Array) -> jax.Array:
    return jnp.argmax(q_values(q, x), axis=-1)


def _optimizer(cfg: NFQConfig) -> optax.GradientTransformation:
    if cfg.optimizer == "rprop":
        return optax.rprop(learning_rate=1e-3)
    return optax.adam(cfg.learning_rate)


def _fit_one(cfg: NFQConfig, q: dict, data: dict, n: jax.Array, key: jax.Array) -> dict:
    """``cfg.iterations`` fitted-Q iterations for one trial; rows >= n of the (padded) data are ignored."""
    cap = data["x"].shape[0]
    valid = (jnp.arange(cap) < n).astype(jnp.float32)
    x_all = data["x"]
    q = _scaled(cfg, q, x_all, valid, n)
    opt = _optimizer(cfg)
    not_term = 1.0 - data["terminal"].astype(jnp.float32)

    def loss(layers, rows, targets, weights):
        pred = q_values({**q, "layers": layers}, data["x"][rows])
        taken = jnp.take_along_axis(pred, data["action"][rows][:, None], axis=-1)[:, 0]
        return jnp.sum(weights * (taken - targets) ** 2) / jnp.maximum(jnp.sum(weights), 1.0)

    def iteration(carry, _):
        layers, key = carry
        frozen = {**q, "layers": layers}
        q_next = jnp.max(q_values(frozen, data["x_next"]), axis=-1)
        targets = data["reward"] + cfg.gamma * not_term * q_next
        key, k_init = jax.random.split(key)
        start = layers if cfg.warm_start else _init_layers(k_init, x_all.shape[1], _n_out(layers), cfg)
        rate = cfg.average

        def step(c, _):
            lay, avg, st, key = c
            key, k = jax.random.split(key)
            if cfg.optimizer == "rprop":
                rows = jnp.arange(cap)
                w = valid
            else:
                rows = jax.random.randint(k, (cfg.batch_size,), 0, n)
                if cfg.terminal_fraction > 0:
                    n_t = round(cfg.terminal_fraction * cfg.batch_size)
                    term_w = data["terminal"].astype(jnp.float32) * valid
                    has = jnp.sum(term_w) > 0
                    k2 = jax.random.fold_in(k, 1)
                    p_term = (term_w + 1e-12) / jnp.sum(term_w + 1e-12)
                    t_rows = jax.random.choice(k2, cap, (n_t,), p=p_term)
                    rows = rows.at[:n_t].set(jnp.where(has, t_rows, rows[:n_t]))
                w = jnp.ones(cfg.batch_size)
            g = jax.grad(loss)(lay, rows, targets[rows], w)
            upd, st = opt.update(g, st, lay)
            lay = optax.apply_updates(lay, upd)
            if rate > 0:
                avg = jax.tree.map(lambda a, b: (1 - rate) * a + rate * b, avg, lay)
            return (lay, avg, st, key), None

        def fit_member(start, key):
            init = (start, start, opt.init(start), key)
            (fitted, avg, _, key), _ = jax.lax.scan(step, init, None, length=cfg.steps)
            return (avg if rate > 0 else fitted), key

        if cfg.ensemble > 1:
            key, k_fit = jax.random.split(key)
            layers, _ = jax.vmap(fit_member)(start, jax.random.split(k_fit, cfg.ensemble))
        else:
            layers, key = fit_member(start, key)
        return (layers, key), None

    (layers, _), _ = jax.lax.scan(iteration, (q["layers"], key), None, length=cfg.iterations)
    return {**q, "layers": layers}


def _scaled(cfg: NFQConfig, q: dict, x: jax.Array, valid: jax.Array, n: jax.Array) -> dict:
    """``q`` with the input scaling for this fit: refitted on the valid rows of ``x``, or kept once fitted."""
    mean = jnp.sum(x * valid[:, None], 0) / n
    std = jnp.sqrt(jnp.sum(((x - mean) ** 2) * valid[:, None], 0) / n) + 1e-6
    new = {"mean": mean, "std": std}
    if "proj" in q:
        # the principal axes from the SVD of the rows themselves, not the eigenvectors of z.T @ z: forming
        # the covariance squares the condition number, and in float32 two nearly equal inputs (stacked
        # positions) then get a direction whose scale depends on the CPU's rounding (ascending, as eigh)
        z = (x - mean) / std * valid[:, None]
        _, sv, vt = jnp.linalg.svd(z, full_matrices=False)
        evals, evecs = (sv**2 / n)[::-1], vt[::-1].T
        new["proj"] = evecs / jnp.sqrt(jnp.maximum(evals, 1e-6))[None, :]
    if cfg.scaling in ("fixed", "whiten"):  # the first fit's scaling stays (a fresh network has none yet)
        fresh = q["scaled"] == 0
        new = jax.tree.map(lambda a, b: jnp.where(fresh, a, b), new, {k: q[k] for k in new})
        new["scaled"] = jnp.ones_like(q["scaled"])
    return {**q, **new}


def _n_out(layers: dict) -> int:
    return layers[f"l{len(layers) - 1}"]["b"].shape[-1]


def _init_layers(key: jax.Array, in_dim: int, n_actions: int, cfg: NFQConfig) -> dict:
    """Fresh layers: one network, or ``cfg.ensemble`` of them stacked on a leading member axis."""
    if cfg.ensemble > 1:
        keys = jax.random.split(key, cfg.ensemble)
        return jax.vmap(lambda k: init_q(k, in_dim, n_actions, cfg.hidden)["layers"])(keys)
    return init_q(key, in_dim, n_actions, cfg.hidden)["layers"]


@partial(jax.jit, static_argnums=(0,))
def _fit_batch(cfg: NFQConfig, q: dict, data: dict, n: jax.Array, keys: jax.Array) -> dict:
    return jax.vmap(partial(_fit_one, cfg))(q, data, n, keys)


def pad_rows(a: np.ndarray, cap: int) -> np.ndarray:
    """``a`` padded with zero rows to ``cap`` rows (fixed shapes: one compiled program for every re-fit)."""
    out = np.zeros((cap, *a.shape[1:]), a.dtype)
    out[: len(a)] = a
    return out


def fit_q(
    cfg: NFQConfig,
    q: dict,
    data: list[dict],
    keys: jax.Array,
    capacity: int | None = None,
) -> dict:
    """Fitted Q iteration for every trial at once.

    q: stacked Q networks (leading axis = trial), the starting point (warm start) of each trial's fit.
    data: per trial transitions with "x", "action", "reward", "terminal", "x_next" (x_next is ignored where
    terminal). capacity: rows to pad to (default: the longest trial), so repeated fits reuse one program.
    """
    sizes = [len(d["x"]) for d in data]
    if min(sizes) < 1:
        raise ValueError("fitted Q iteration needs at least one transition per trial")
    cap = max(capacity or 0, max(sizes))
    stacked = {
        "x": np.stack([pad_rows(np.asarray(d["x"], np.float32), cap) for d in data]),
        "x_next": np.stack([pad_rows(np.asarray(d["x_next"], np.float32), cap) for d in data]),
        "action": np.stack([pad_rows(np.asarray(d["action"], np.int32), cap) for d in data]),
        "reward": np.stack([pad_rows(np.asarray(d["reward"], np.float32), cap) for d in data]),
        "terminal": np.stack([pad_rows(np.asarray(d["terminal"], bool), cap) for d in data]),
    }
    # The rows beyond a trial's size are zeros; x_next of a padded row is 0 and its target is never used.
    return _fit_batch(cfg, q, stacked, jnp.asarray(sizes, jnp.int32), keys)


def init_batch(keys: jax.Array, in_dim: int, n_actions: int, cfg: NFQConfig) -> dict:
    """Fresh Q networks, one per key (leading axis = trial)."""

    def one(k):
        layers = _init_layers(k, in_dim, n_actions, cfg)
        q = {"mean": jnp.zeros(in_dim), "std": jnp.ones(in_dim), "layers": layers}
        if cfg.scaling.startswith("whiten"):
            q["proj"] = jnp.eye(in_dim)
        if cfg.scaling in ("fixed", "whiten"):
            q["scaled"] = jnp.zeros((), jnp.int32)  # 1 once the first fit has set the scaling
        if cfg.pessimism > 0:
            q["pessimism"] = jnp.asarray(cfg.pessimism, jnp.float32)
        return q

    return jax.vmap(one)(keys)
