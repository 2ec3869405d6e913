"""Fitted Q evaluation (FQE; Le, Voloshin, Yue 2019): the value of a fixed policy from logged transitions.

For a policy pi and logged transitions (x, a, r, terminal, x'), FQE repeats: freeze the current network,
regress the taken action's output on targets ``y = r + gamma * Q_frozen(x', pi(x'))`` (``y = r`` after a
failure, which is absorbing), for a few optimizer steps. The policy enters only through its actions at the
next states, ``pi(x')``, and at the episodes' first states, so any policy (a table on a grid, a Q network,
a policy network) is evaluated the same way. The value is the mean over the log's episodes of
``Q(x_0, pi(x_0))``: the expected discounted return from the log's start distribution.

What makes the estimate accurate (measured in studies/off_policy/README.md):

- **Enough iterations.** Each iteration carries the value one step further back; from Q = 0, K iterations
  count only what happens within K steps, so a policy that fails after 300 steps looks perfect after 100
  iterations. ``iterations = 0`` (the default) runs ``horizons / (1 - gamma)`` of them (500 at gamma 0.99:
  gamma^500 < 0.01), with few optimizer steps each and one Adam state throughout (a target network that is
  refreshed every ``steps`` steps), the step size decaying over the last ``decay`` share of the iterations.
- **Targets on the fly.** Each minibatch's targets come from the frozen network, so an iteration costs
  ``steps`` minibatches, not a pass over the whole log.
- **No clipping near the values.** Clipping noisy targets at the bound of the feasible values (0 for a
  reward that is -1 on failure and 0 else) biases every value near that bound. The targets are clipped only
  to the feasible range widened by ``target_margin`` times its width on each side, a guard against
  divergence far from the data; the estimates (never the targets) are then clipped to the feasible range,
  ``[min(r_min, 0) / (1 - gamma) + min(r_fail_min, 0), max(r_max, 0) / (1 - gamma) + max(r_fail_max, 0)]``
  (r: rewards of rows that did not fail; r_fail: of rows that failed, which happens once at most).
- **A whitened input** (PCA on the policy's rows), as NFQ uses, so that no input direction is too small.

The interval is a percentile bootstrap over whole episodes: each replicate draws the log's episodes with
replacement, samples its minibatches from the rows of the drawn episodes (by their counts) and refits FQE
from its own initialization, so the spread holds both the data's noise and the fit's; the reported value
is the mean of all fits (bagging). All policies and
replicates run as one vmapped program. It measures variance only: a bias (states the policy reaches that
the log never saw, an input that is not Markov) is not in the interval.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import optax

from mpen.rl import nfq
from mpen.rl.returns import value_range
from mpen.rl.settings import FQEConfig


def whitening(x: np.ndarray, weight: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(mean, std, proj) with ``((x - mean) / std) @ proj`` of identity covariance on the rows of ``x``."""
    x = np.asarray(x, np.float64)
    w = np.ones(len(x)) if weight is None else np.asarray(weight, np.float64)
    w = w / w.sum()
    mean = w @ x
    std = np.sqrt(w @ (x - mean) ** 2) + 1e-6
    z = (x - mean) / std
    evals, evecs = np.linalg.eigh((z * w[:, None]).T @ z)
    proj = evecs / np.sqrt(np.maximum(evals, 1e-6))[None, :]
    return mean, std, proj


def _schedule(cfg: FQEConfig) -> optax.Schedule:
    total = cfg.n_iterations * cfg.steps
    flat = round(total * (1.0 - cfg.decay))
    return optax.join_schedules(
        [
            optax.constant_schedule(cfg.learning_rate),
            optax.linear_schedule(cfg.learning_rate, cfg.learning_rate / 10, max(1, total - flat)),
        ],
        [flat],
    )


def _loss_parts(cfg: FQEConfig, q0: dict, data: dict):
    """The pieces of one policy's fit: Q of a taken action, and the loss against frozen targets."""
    not_term = 1.0 - data["terminal"].astype(jnp.float32)
    lo, hi = data["range"][0], data["range"][1]
    margin = cfg.target_margin * (hi - lo)

    def taken(layers, x, a):
        return jnp.take_along_axis(nfq.q_values({**q0, "layers": layers}, x), a[:, None], axis=-1)[:, 0]

    def loss(layers, frozen, rows):
        q_next = taken(frozen, data["x_next"][rows], data["next_action"][rows])
        y = data["reward"][rows] + cfg.gamma * not_term[rows] * q_next
        y = jax.lax.stop_gradient(jnp.clip(y, lo - margin, hi + margin))
        return jnp.mean((taken(layers, data["x"][rows], data["action"][rows]) - y) ** 2)

    return taken, loss


def _chunk(
    cfg: FQEConfig, length: int, q0: dict, data: dict, counts: jax.Array, carry: tuple, first: jax.Array
):
    """``length`` FQE iterations of one policy on one bootstrap draw, from iteration ``first`` on (those at
    or past ``cfg.n_iterations`` change nothing). carry: (layers, Adam state, key).

    counts: (E,) how often each episode is drawn; the minibatch rows are sampled in proportion to their
    episode's count (rows beyond the policy's own, the padding, have count 0)."""
    opt = optax.adam(_schedule(cfg))
    _, loss = _loss_parts(cfg, q0, data)
    row_counts = counts[data["episode"]] * (jnp.arange(data["episode"].shape[0]) < data["n"])
    cum = jnp.cumsum(row_counts)

    def step(c, _):
        layers, frozen, st, key = c
        key, k = jax.random.split(key)
        u = jax.random.randint(k, (cfg.batch_size,), 0, jnp.maximum(cum[-1], 1))
        rows = jnp.searchsorted(cum, u, side="right")
        g = jax.grad(loss)(layers, frozen, rows)
        upd, st = opt.update(g, st, layers)
        return (optax.apply_updates(layers, upd), frozen, st, key), None

    def iteration(c, i):
        layers, st, key = c
        (new, _, new_st, key), _ = jax.lax.scan(step, (layers, layers, st, key), None, length=cfg.steps)
        active = first + i < cfg.n_iterations
        keep = partial(jax.tree.map, lambda a, b: jnp.where(active, a, b))
        return (keep(new, layers), keep(new_st, st), key), None

    carry, _ = jax.lax.scan(iteration, carry, jnp.arange(length))
    return carry


#: a fitted value further than this share of the feasible range's width beyond it counts as outside
OUTSIDE_TOL = 0.1


def _outside(cfg: FQEConfig, q0: dict, data: dict, counts: jax.Array, layers: dict) -> jax.Array:
    """The share of the rows (weighted by the draw's episode counts) whose fitted Q of the logged action lies
    outside the feasible range by more than ``OUTSIDE_TOL`` of its width. Every true value lies inside, so
    a fit with a large share has not found values the rewards allow: it diverged and is held only by the
    target clip (0 where the range has no width)."""
    taken, _ = _loss_parts(cfg, q0, data)
    q = taken(layers, data["x"], data["action"])
    lo, hi = data["range"][0], data["range"][1]
    tol = OUTSIDE_TOL * (hi - lo)
    w = counts[data["episode"]] * (jnp.arange(q.shape[0]) < data["n"])
    out = ((q < lo - tol) | (q > hi + tol)) & (hi > lo)
    return jnp.sum(out * w) / jnp.maximum(jnp.sum(w), 1)


def _start_value(cfg: FQEConfig, q0: dict, data: dict, counts: jax.Array, layers: dict) -> jax.Array:
    """The count-weighted mean of Q(x_0, pi(x_0)) over the episodes (before the feasible-range clip)."""
    taken, _ = _loss_parts(cfg, q0, data)
    v = taken(layers, data["x_start"], data["start_action"])
    w = counts * data["start_valid"]
    return jnp.sum(v * w) / jnp.maximum(jnp.sum(w), 1e-12)


def _both(f, per_draw_axes):
    """``f`` vmapped over bootstrap draws (inner) and policies (outer); data is shared by a policy's draws."""
    return jax.vmap(jax.vmap(f, in_axes=per_draw_axes))


@partial(jax.jit, static_argnums=(0, 1))
def _run_chunk(cfg: FQEConfig, length: int, q0: dict, data: dict, counts, carry, first):
    f = _both(lambda q, d, c, s: _chunk(cfg, length, q, d, c, s, first), (0, None, 0, 0))
    return f(q0, data, counts, carry)


@partial(jax.jit, static_argnums=(0,))
def _start_values(cfg: FQEConfig, q0: dict, data: dict, counts, layers):
    return _both(partial(_start_value, cfg), (0, None, 0, 0))(q0, data, counts, layers)


@partial(jax.jit, static_argnums=(0,))
def _outsides(cfg: FQEConfig, q0: dict, data: dict, counts, layers):
    # replicates one at a time (lax.map): a forward pass over every row of every replicate at once is large
    def per_policy(q, d, c, lay):
        return jax.lax.map(lambda a: _outside(cfg, a[0], d, a[1], a[2]), (q, c, lay))

    return jax.vmap(per_policy)(q0, data, counts, layers)


@partial(jax.jit, static_argnums=(0,))
def _init_carry(cfg: FQEConfig, q0: dict, keys: jax.Array):
    opt = optax.adam(_schedule(cfg))
    return jax.vmap(jax.vmap(lambda q, k: (q["layers"], opt.init(q["layers"]), k)))(q0, keys)


def episode_counts(n_episodes: int, replicates: int, rng: np.random.Generator) -> np.ndarray:
    """(replicates + 1, E) draws of the episodes: row 0 all ones, then multinomial resamples of E."""
    counts = rng.multinomial(n_episodes, np.full(n_episodes, 1.0 / n_episodes), size=replicates)
    return np.r_[np.ones((1, n_episodes), np.int64), counts].astype(np.int32)


def episode_weights(first: np.ndarray, replicates: int, rng: np.random.Generator) -> np.ndarray:
    """Row weights (replicates + 1, N) of :func:`episode_counts` for rows with episode starts ``first``."""
    episode = np.cumsum(np.asarray(first, bool)) - 1
    return episode_counts(int(episode.max()) + 1, replicates, rng)[:, episode].astype(np.float32)


def with_starts(item: dict) -> dict:
    """A log in the form with ``first`` (true at episode starts, every episode's first row present) turned
    into the form :func:`evaluate` takes: ``episode`` per row, ``x_start`` and ``start_action`` per episode
    (from ``x`` and ``action_pi``, the policy's actions at ``x``)."""
    first = np.asarray(item["first"], bool)
    if len(first) and not first[0]:
        raise ValueError("the first row of a log must start an episode")
    out = {k: v for k, v in item.items() if k not in ("first", "action_pi")}
    out["episode"] = np.cumsum(first) - 1
    out["x_start"] = np.asarray(item["x"])[first]
    out["start_action"] = np.asarray(item["action_pi"])[first]
    return out


FIELDS = {
    "x": np.float32,
    "x_next": np.float32,
    "action": np.int32,
    "next_action": np.int32,
    "reward": np.float32,
    "terminal": bool,
    "episode": np.int32,
}
START_FIELDS = {"x_start": np.float32, "start_action": np.int32}


def _fit_all(
    cfg: FQEConfig,
    transitions: list[dict],
    n_actions: int,
    seed: int,
    capacity: int | None,
    progress: Callable[[int, int], None] | None,
    chunks: int,
) -> tuple:
    """The fits of :func:`evaluate` (its arguments): (initial networks, stacked data, episode counts, final
    carry, feasible ranges)."""
    for d in transitions:
        if len(d["x"]) < 1 or len(d["x_start"]) < 1:
            raise ValueError("fitted Q evaluation needs at least one transition and one episode per policy")
        ep = np.asarray(d["episode"])
        if ep.min() < 0 or ep.max() >= len(d["x_start"]):
            raise ValueError("every row's episode must index an episode start")
    sizes = [len(d["x"]) for d in transitions]
    n_eps = [len(d["x_start"]) for d in transitions]
    cap = max(capacity or 0, max(sizes))
    cap_e = max(n_eps)
    dim = np.asarray(transitions[0]["x"]).shape[1]
    reps = cfg.bootstrap + 1
    stacked = {
        k: np.stack([nfq.pad_rows(np.asarray(d[k], t), cap) for d in transitions]) for k, t in FIELDS.items()
    }
    stacked |= {
        k: np.stack([nfq.pad_rows(np.asarray(d[k], t), cap_e) for d in transitions])
        for k, t in START_FIELDS.items()
    }
    stacked["start_valid"] = np.stack([np.arange(cap_e) < e for e in n_eps]).astype(np.float32)
    stacked["n"] = np.asarray(sizes, np.int32)
    ranges = [value_range(d["reward"], d["terminal"], cfg.gamma) for d in transitions]
    stacked["range"] = np.asarray(ranges, np.float32)
    counts = np.zeros((len(transitions), reps, cap_e), np.int32)
    q0 = []
    root = jax.random.PRNGKey(seed)
    init_keys = jax.random.split(jax.random.fold_in(root, 1), reps)
    for i, d in enumerate(transitions):
        counts[i, :, : n_eps[i]] = episode_counts(n_eps[i], cfg.bootstrap, np.random.default_rng(seed))
        mean, std, proj = whitening(d["x"])
        layers = jax.vmap(lambda k: nfq.init_q(k, dim, n_actions, cfg.hidden)["layers"])(init_keys)
        scaling = {"mean": mean, "std": std, "proj": proj}
        q0.append({k: np.broadcast_to(v, (reps, *v.shape)) for k, v in scaling.items()} | {"layers": layers})
    q0_stacked = jax.tree.map(lambda *xs: jnp.stack([jnp.asarray(x, jnp.float32) for x in xs]), *q0)
    keys = jnp.broadcast_to(jax.random.split(root, reps), (len(transitions), reps, 2))
    counts_j = jnp.asarray(counts)
    carry = _init_carry(cfg, q0_stacked, keys)
    total = cfg.n_iterations
    length = math.ceil(total / min(chunks, total))
    for first in range(0, total, length):
        carry = _run_chunk(cfg, length, q0_stacked, stacked, counts_j, carry, jnp.asarray(first, jnp.int32))
        if progress is not None:
            jax.block_until_ready(carry)
            progress(min(first + length, total), total)
    return q0_stacked, stacked, counts_j, carry, ranges


def fitted_networks(
    cfg: FQEConfig, d: dict, n_actions: int, seed: int = 0
) -> tuple[np.ndarray, np.ndarray, list]:
    """One policy's fits as :func:`evaluate` makes them (the same random numbers), for diagnosis: every fit's
    start value before the feasible-range clip (R,), its share of rows outside the range (R,), and its Q
    network (the input scaling of :func:`whitening` and the fitted layers; fit 0 on all episodes, then the
    bootstrap refits)."""
    q0, data, counts, carry, _ = _fit_all(cfg, [d], n_actions, seed, None, None, 10)
    values = np.asarray(_start_values(cfg, q0, data, counts, carry[0]))[0]
    outside = np.asarray(_outsides(cfg, q0, data, counts, carry[0]))[0]
    mean, std, proj = whitening(d["x"])
    scaling = {"mean": mean, "std": std, "proj": proj}
    nets = [
        scaling | {"layers": jax.tree.map(lambda a, r=r: a[0, r], carry[0])} for r in range(cfg.bootstrap + 1)
    ]
    return values, outside, nets


def evaluate(
    cfg: FQEConfig,
    transitions: list[dict],
    n_actions: int,
    seed: int = 0,
    capacity: int | None = None,
    progress: Callable[[int, int], None] | None = None,
    chunks: int = 10,
) -> list[dict]:
    """FQE of several policies at once, each on its own logged transitions.

    transitions: per policy a dict of "x" (N, D), "action", "reward", "terminal", "x_next", the policy's
    actions at the next states "next_action" = pi(x_next), "episode" (N,) the episode index in [0, E) of each
    row, and per episode its first state "x_start" (E, D) and the policy's action there, "start_action" (see
    :func:`with_starts`). Rows are padded to ``capacity`` (default the longest) so that repeated calls reuse
    one compiled program. Every policy gets the same random numbers (initializations, minibatch draws; the
    same episode resamples where the logs have as many episodes): two policies on one log are compared
    pairwise, and the same policy twice gets the same estimate. The iterations run in up to ``chunks`` calls,
    each followed by ``progress(done, total)``. Returns per policy {"value", "fit_value", "ci_low", "ci_high",
    "replicates", "outside", "low", "high"}: ``fit_value`` the fit on all episodes, ``value`` the mean of
    that fit and the ``cfg.bootstrap`` refits on episode resamples (bagging: one fit's own noise, from its
    initialization and minibatches, was as large as the data's, so a single fit often fell outside the
    interval of the others), [ci_low, ci_high] the percentile interval of the refits (the fit itself when
    ``bootstrap`` is 0), all clipped to the feasible range [low, high] of :func:`value_range`, and
    ``outside`` the mean over all fits of the share of the policy's rows whose fitted Q lies outside that
    range (:func:`_outside`): near 0 for fits that converged to values the rewards allow; a large share says
    the fits diverged, were held only by the target clip, and their values (often exactly at a bound) are
    not estimates.
    """
    if not transitions:
        return []
    q0_stacked, stacked, counts_j, carry, ranges = _fit_all(
        cfg, transitions, n_actions, seed, capacity, progress, chunks
    )
    values = np.asarray(_start_values(cfg, q0_stacked, stacked, counts_j, carry[0]), np.float64)
    outside = np.asarray(_outsides(cfg, q0_stacked, stacked, counts_j, carry[0]), np.float64)
    if not np.all(np.isfinite(values)):
        raise ValueError("fitted Q evaluation diverged (non-finite values); use a smaller learning rate")
    out = []
    for v, o, (lo, hi) in zip(values, outside, ranges, strict=True):
        bagged = bagged_estimate(np.clip(v, lo, hi), cfg.level)
        out.append(bagged | {"outside": float(o.mean()), "low": lo, "high": hi})
    return out


def bagged_estimate(values: np.ndarray, level: float) -> dict:
    """{"value", "fit_value", "ci_low", "ci_high", "replicates"} of one policy's fits (R,): fit 0 on all
    episodes, then one per episode resample. ``value`` is the mean of all (bagging), the interval the
    percentile interval of central mass ``level`` of the resampled fits (fit 0 alone without any)."""
    boot = values[1:]
    alpha = (1.0 - level) / 2
    low, high = np.quantile(boot, [alpha, 1 - alpha]) if len(boot) else (values[0], values[0])
    return {
        "value": float(values.mean()),
        "fit_value": float(values[0]),
        "ci_low": float(low),
        "ci_high": float(high),
        "replicates": len(boot),
    }
