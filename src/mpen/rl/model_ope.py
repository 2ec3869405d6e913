"""Model-based off-policy evaluation: the value of a policy from rollouts through a one-step model of the log.

Fitted Q evaluation (:mod:`mpen.rl.fqe`) learns the policy's value function, which must extrapolate wherever
the policy leaves the log; a value is a sharp, policy-specific function (it jumps where a failure becomes
unavoidable), and a Q network's fitted iteration diverges there. This module learns the plant instead,
once for every policy: a network maps the last ``lags + 1`` observations and actions of a row to the next
observation (as a change), the reward and the probability that the transition fails. The policy is then
run in closed loop through the model from the observations of the log's first rows, choosing its actions
from its own recall of the simulated history (every kind of controller,
:meth:`mpen.deploy.policy.Policy.choose`),
and its value is the expected discounted return of those rollouts, each step's reward weighted by the
probability of not having failed before it. Plant dynamics are smooth where a value function is not, which
is why a model may extrapolate further than a Q function; where neither the model nor the log knows what
happens, the estimate is still a guess.

Pessimism where the log is silent (``halt``, after MOReL's unknown-state halt; Kidambi et al. 2020): a
rollout whose current standardized observation, with the action it takes, lies further from every logged row
of that action than ``halt`` support radii halts there and is counted at the lowest value the rewards allow
from then on (for a failure reward of -1 and 0 else: a failure at that step). The support radius of an
action is the 99th percentile of the distances between its logged rows and their nearest neighbour among
them, so a policy that stays where the log has been is not touched, and one that leaves it gets no credit
for what the model guesses there.

The interval: ``bootstrap`` models, each trained on a resample of the log's episodes (with replacement),
each rolling the policy out from the starts of its own resample; the reported value is the mean of those
and of the model on all episodes (bagging, as in FQE), the interval their percentile interval.
Deterministic: the rollouts follow the models' mean predictions.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import asdict, dataclass
from functools import partial
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax

from mpen.rl.fqe import bagged_estimate, episode_counts


@dataclass(frozen=True)
class ModelEvalConfig:
    """The one-step model, its training, and the rollouts of the policies through it."""

    gamma: float = 0.99  # discount of the value that is estimated
    lags: int = 1  # earlier observations and actions the model sees beside the current ones
    hidden: tuple[int, ...] = (64, 64)  # tanh hidden layers (a linear path beside them)
    steps: int = 60000  # Adam steps of the model's training (a cosine step size over them)
    batch_size: int = 256
    learning_rate: float = 1e-3
    horizon: int = 0  # rollout steps; 0 = horizons / (1 - gamma)
    horizons: float = 5.0
    bootstrap: int = 10  # models on episode resamples for the interval (0 = the model on all episodes only)
    level: float = 0.9  # central mass of the percentile interval
    # a rollout this many support radii from the log halts at the lowest value (0: never); chosen on
    # development logs by a rule written down first (studies/offline_peer/README.md)
    halt: float = 6.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "hidden", tuple(int(h) for h in self.hidden))
        if not 0.0 <= self.gamma < 1.0:
            raise ValueError(f"model.gamma must be in [0, 1), got {self.gamma}")
        for name in ("steps", "batch_size"):
            if getattr(self, name) < 1:
                raise ValueError(f"model.{name} must be at least 1, got {getattr(self, name)}")
        for name in ("lags", "horizon", "bootstrap"):
            if getattr(self, name) < 0:
                raise ValueError(f"model.{name} must be at least 0, got {getattr(self, name)}")
        if not 0 < self.horizons < 1e3:
            raise ValueError(f"model.horizons must be in (0, 1000), got {self.horizons}")
        if not 0.0 < self.level < 1.0:
            raise ValueError(f"model.level must be in (0, 1), got {self.level}")
        if not 0 < self.learning_rate < math.inf:
            raise ValueError(f"model.learning_rate must be positive, got {self.learning_rate}")
        if not 0.0 <= self.halt < math.inf:
            raise ValueError(f"model.halt must be a finite number >= 0 (0: never halt), got {self.halt}")
        if not self.hidden or min(self.hidden) < 1:
            raise ValueError(f"model.hidden must be positive layer widths, got {self.hidden}")

    @property
    def n_steps(self) -> int:
        """The rollout length: ``horizon``, or ``horizons / (1 - gamma)`` (at least 1)."""
        return self.horizon or max(1, math.ceil(self.horizons / (1.0 - self.gamma)))

    def to_dict(self) -> dict:
        return asdict(self) | {"n_steps": self.n_steps}


@dataclass(frozen=True)
class Log:
    """The transitions a model is fitted on: observations (N, Z), action indices (N,) of ``n_actions``,
    rewards, failure flags and episode starts (N,), and which rows have a logged successor."""

    obs: np.ndarray
    action: np.ndarray
    reward: np.ndarray
    terminal: np.ndarray
    first: np.ndarray
    n_actions: int

    @property
    def episode(self) -> np.ndarray:
        return np.cumsum(self.first) - 1

    @property
    def has_next(self) -> np.ndarray:
        """Rows whose next row is their successor (same episode, no failure)."""
        nxt = np.r_[self.first[1:], True]
        return ~nxt & ~self.terminal

    @property
    def scored(self) -> np.ndarray:
        """Rows whose reward and outcome are known: a successor, or a failure (a truncated last row has
        neither)."""
        return self.has_next | self.terminal


def features(z: np.ndarray, actions: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """The model's input from windows of the last L + 1 rows (L = ``lags``), oldest first: standardized
    observations (N, L+1, Z), one-hot actions applied at those rows (N, L+1, A) and their valid flags
    (N, L+1); rows before an episode's start are zeros with flag 0 (the current row is always valid)."""
    n = len(z)
    parts = [z.reshape(n, -1) * np.repeat(valid, z.shape[2], axis=1), actions.reshape(n, -1)]
    parts.append(valid[:, :-1])
    return np.concatenate(parts, axis=1).astype(np.float32)


def log_windows(log: Log, z: np.ndarray, lags: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per row the windows of :func:`features`: standardized observations, one-hot actions, valid flags."""
    n, ep = len(z), log.episode
    onehot = np.eye(log.n_actions, dtype=np.float32)[log.action]
    zs, acts, valid = [], [], []
    for k in range(lags, -1, -1):
        idx = np.arange(n) - k
        ok = (idx >= 0) & (ep[np.maximum(idx, 0)] == ep)
        idx = np.maximum(idx, 0)
        zs.append(np.where(ok[:, None], z[idx], 0.0))
        acts.append(np.where(ok[:, None], onehot[idx], 0.0))
        valid.append(ok.astype(np.float32))
    return np.stack(zs, 1), np.stack(acts, 1), np.stack(valid, 1)


def _init(key: jax.Array, n_in: int, n_out: int, hidden: tuple[int, ...]) -> dict:
    sizes = (n_in, *hidden)
    keys = jax.random.split(key, len(hidden) + 2)
    layers = [
        {"w": jax.random.normal(k, (a, b)) * jnp.sqrt(1.0 / a), "b": jnp.zeros(b)}
        for k, a, b in zip(keys, sizes[:-1], sizes[1:], strict=False)
    ]
    out = {
        "w": jax.random.normal(keys[-2], (sizes[-1], n_out)) * jnp.sqrt(0.1 / sizes[-1]),
        "b": jnp.zeros(n_out),
    }
    skip = {"w": jnp.zeros((n_in, n_out))}
    return {"layers": layers, "out": out, "skip": skip}


def _apply(net: dict, x: jax.Array) -> jax.Array:
    h = x
    for layer in net["layers"]:
        h = jnp.tanh(h @ layer["w"] + layer["b"])
    return h @ net["out"]["w"] + net["out"]["b"] + x @ net["skip"]["w"]


def _loss(net: dict, x, target_delta, target_reward, terminal, has_next):
    """Squared error of the standardized change of the observation (on rows with a successor) and of the
    reward, and the cross-entropy of failing (on every row): the mean over a minibatch, whose rows are drawn
    in proportion to their episode's count in the model's resample."""
    out = _apply(net, x)
    delta, reward, logit = out[:, :-2], out[:, -2], out[:, -1]
    per_row = jnp.mean((delta - target_delta) ** 2, axis=1)
    l_delta = jnp.sum(has_next * per_row) / jnp.maximum(jnp.sum(has_next), 1)
    l_reward = jnp.sum((reward - target_reward) ** 2) / reward.shape[0]
    l_term = jnp.sum(optax.sigmoid_binary_cross_entropy(logit, terminal)) / reward.shape[0]
    return l_delta + l_reward + l_term


def _optimizer(cfg: ModelEvalConfig) -> optax.GradientTransformation:
    """Adam with a cosine step size from ``learning_rate`` to a hundredth of it over all steps."""
    return optax.adam(optax.cosine_decay_schedule(cfg.learning_rate, cfg.steps, alpha=0.01))


@partial(jax.jit, static_argnums=(0, 1))
def _train(cfg: ModelEvalConfig, steps: int, nets: dict, opt_state, data: dict, weights, keys):
    """``steps`` Adam steps of every model (vmapped over the leading axis of nets, weights, keys)."""
    opt = _optimizer(cfg)

    def one(net, st, w, key):
        cum = jnp.cumsum(w)

        def step(c, _):
            net, st, key = c
            key, k = jax.random.split(key)
            rows = jnp.searchsorted(cum, jax.random.uniform(k, (cfg.batch_size,)) * cum[-1], side="right")
            rows = jnp.minimum(rows, w.shape[0] - 1)
            args = [data[f][rows] for f in ("x", "delta", "reward", "terminal", "has_next")]
            g = jax.grad(_loss)(net, *args)
            upd, st = opt.update(g, st, net)
            return (optax.apply_updates(net, upd), st, key), None

        (net, st, key), _ = jax.lax.scan(step, (net, st, key), None, length=steps)
        return net, st, key

    return jax.vmap(one)(nets, opt_state, weights, keys)


@jax.jit
def _predict(nets: dict, x: jax.Array) -> jax.Array:
    """Every model's outputs on its own rows: nets stacked (M, ...), x (M, N, D) -> (M, N, Z + 2)."""
    return jax.vmap(_apply)(nets, x)


@dataclass
class Fitted:
    """Models fitted on a log (member 0 on all episodes, then one per resample), with their scalings."""

    cfg: ModelEvalConfig
    nets: dict
    counts: np.ndarray  # (M, E) how often each episode is drawn
    obs_mean: np.ndarray
    obs_std: np.ndarray
    delta_std: np.ndarray
    reward_mean: float
    reward_std: float
    n_actions: int
    n_obs: int

    @property
    def members(self) -> int:
        return len(self.counts)


def fit(
    cfg: ModelEvalConfig,
    log: Log,
    seed: int = 0,
    progress: Callable[[int, int], None] | None = None,
    chunks: int = 10,
) -> Fitted:
    """The one-step models of ``log``: member 0 on all episodes, then ``cfg.bootstrap`` on resamples of the
    episodes (:func:`mpen.rl.fqe.episode_counts`, so FQE and the models draw the same resamples for the
    same seed). Progress is reported after each of up to ``chunks`` calls."""
    obs = np.asarray(log.obs, np.float64)
    if obs.ndim != 2 or len(obs) < 2:
        raise ValueError("a model needs a log of at least two rows of observations")
    scored, has_next = log.scored, log.has_next
    if not has_next.any():
        raise ValueError("a model needs at least one transition with a logged successor")
    mean, std = obs.mean(0), obs.std(0) + 1e-6
    z = (obs - mean) / std
    delta = np.r_[z[1:] - z[:-1], np.zeros((1, z.shape[1]))]
    delta_std = delta[has_next].std(0) + 1e-6
    r = np.asarray(log.reward, np.float64)
    r_mean, r_std = float(r[scored].mean()), float(r[scored].std() + 1e-6)
    x = features(*log_windows(log, z, cfg.lags))
    keep = np.flatnonzero(scored)
    data = {
        "x": jnp.asarray(x[keep]),
        "delta": jnp.asarray(np.where(has_next[:, None], delta / delta_std, 0.0)[keep], jnp.float32),
        "reward": jnp.asarray(((r - r_mean) / r_std)[keep], jnp.float32),
        "terminal": jnp.asarray(np.asarray(log.terminal, np.float32)[keep]),
        "has_next": jnp.asarray(has_next[keep].astype(np.float32)),
    }
    ep = log.episode
    counts = episode_counts(int(ep.max()) + 1, cfg.bootstrap, np.random.default_rng(seed))
    weights = jnp.asarray(counts[:, ep[keep]], jnp.float32)
    m = len(counts)
    root = jax.random.PRNGKey(seed)
    init_keys = jax.random.split(jax.random.fold_in(root, 1), m)
    n_out = z.shape[1] + 2
    nets = jax.vmap(lambda k: _init(k, x.shape[1], n_out, cfg.hidden))(init_keys)
    opt_state = jax.vmap(_optimizer(cfg).init)(nets)
    keys = jax.random.split(root, m)
    length = math.ceil(cfg.steps / min(chunks, cfg.steps))
    done = 0
    while done < cfg.steps:
        n = min(length, cfg.steps - done)
        nets, opt_state, keys = _train(cfg, n, nets, opt_state, data, weights, keys)
        done += n
        if progress is not None:
            jax.block_until_ready(nets)
            progress(done, cfg.steps)
    return Fitted(cfg, nets, counts, mean, std, delta_std, r_mean, r_std, log.n_actions, z.shape[1])


#: the quantile of a logged row's distance to its nearest neighbour (same action) that is one support radius
SUPPORT_QUANTILE = 0.99


@dataclass
class Support:
    """Where the log has been: per model action a k-d tree of the standardized observations of the logged
    rows that take it (None where no row does), the support radius of each, and the value a halted rollout
    is counted at from its halting step on."""

    trees: list
    radius: np.ndarray  # (A,)
    halt: float  # rollouts further than halt * radius halt
    low: float  # the value from a halting step on


def support(fitted: Fitted, log: Log, low: float) -> Support:
    """The log's :class:`Support` for ``fitted``'s standardization and halt (``low``: the lowest value the
    rewards allow, :func:`mpen.rl.returns.value_range`)."""
    from scipy.spatial import cKDTree

    z = (np.asarray(log.obs, np.float64) - fitted.obs_mean) / fitted.obs_std
    trees, radius = [], np.full(log.n_actions, np.inf)
    for a in range(log.n_actions):
        rows = z[log.action == a]
        tree = cKDTree(rows) if len(rows) else None
        if len(rows) >= 2:
            nearest = tree.query(rows, k=2)[0][:, 1]
            radius[a] = max(float(np.quantile(nearest, SUPPORT_QUANTILE)), 1e-9)
        trees.append(tree)
    return Support(trees, radius, fitted.cfg.halt, low)


def outside_support(sup: Support, z: np.ndarray, action: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """(len(rows),) whether each of ``rows`` of the standardized observations z (B, Z), taking the model
    actions ``action`` (B,), lies further than ``sup.halt`` support radii from every logged row of its
    action (an action the log takes once or never is always outside)."""
    dist, radius = _support_distances(sup, z, action, rows)
    return _outside(dist, radius, sup.halt)


def _outside(dist: np.ndarray, radius: np.ndarray, halt: float) -> np.ndarray:
    return ~np.isfinite(dist) | (dist > halt * radius)


def _support_distances(
    sup: Support, z: np.ndarray, action: np.ndarray, rows: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """(len(rows),) twice: each row's distance to the nearest logged row of its action, and that action's
    support radius; infinite distance where the action has no tree or no finite radius."""
    dist = np.full(len(rows), np.inf)
    radius = sup.radius[action[rows]]
    for a in np.unique(action[rows]):
        pick = action[rows] == a
        tree = sup.trees[a]
        if tree is None or not np.isfinite(sup.radius[a]):
            continue
        dist[pick] = tree.query(z[rows[pick]], k=1)[0]
    return dist, radius


def _push(window: np.ndarray, row: np.ndarray) -> np.ndarray:
    """Windows (B, W, ...) shifted by one row: the oldest out, ``row`` (B, ...) in as the newest."""
    return np.concatenate([window[:, 1:], row[:, None]], axis=1)


def rollout_values(
    fitted: Fitted,
    start_obs: np.ndarray,
    policy: Any,
    to_model_action: np.ndarray,
    sup: Support | None = None,
) -> np.ndarray:
    """(M, E) expected discounted returns of ``policy`` from E start observations (raw units) through each
    of the M models, every step's reward weighted by the probability of no failure before it.

    ``policy``: a deployable policy (:class:`mpen.deploy.policy.Policy`: ``net`` with ``past``,
    ``action_dim`` and
    ``normalize``, and ``choose``), stepped side by side on all M x E rollouts with its own recall windows,
    as :func:`mpen.data.simulate.run_lengths` steps it on the plant. ``to_model_action`` (A,) maps the
    policy's action indices to the log's (the model's). With ``sup`` (:func:`support`), a rollout that leaves
    the log's support halts there at ``sup.low`` (the module's docstring)."""
    halt = sup.halt if sup is not None else 0.0
    return rollout_values_by_halt(fitted, start_obs, policy, to_model_action, [halt], sup)[0]


def rollout_values_by_halt(
    fitted: Fitted,
    start_obs: np.ndarray,
    policy: Any,
    to_model_action: np.ndarray,
    halts: list[float],
    sup: Support | None = None,
    progress: Callable[[int], None] | None = None,
) -> np.ndarray:
    """(H, M, E): :func:`rollout_values` at each of the H ``halts`` (0: never; any other needs ``sup``,
    whose own halt is ignored), from one pass of rollouts. A halt changes only what a rollout is counted at,
    never where it goes, so the policy and the models are stepped once for all halts; each halt's values are
    those of a rollout with that halt alone. ``progress(t)``: after each step t of the ``cfg.n_steps``, and
    with ``cfg.n_steps`` where the rollouts end early."""
    halts = [float(h) for h in halts]
    if any(h > 0 for h in halts) and sup is None:
        raise ValueError("a halt above 0 needs the log's support")
    cfg, net = fitted.cfg, policy.net
    m, e, zdim = fitted.members, len(start_obs), fitted.n_obs
    b, n_h = m * e, len(halts)
    raw = np.broadcast_to(np.asarray(start_obs, np.float64), (m, e, zdim)).reshape(b, zdim).copy()
    width = net.past + 1
    p_obs = np.zeros((b, width, zdim))  # the policy's window: normalized observations,
    p_prev = np.zeros((b, width, net.action_dim))  # the action before each row,
    p_valid = np.zeros((b, width))  # valid flags
    lags = cfg.lags
    m_z = np.zeros((b, lags + 1, zdim))  # the model's window: standardized observations,
    m_act = np.zeros((b, lags + 1, fitted.n_actions))  # the (model's) action applied at each row,
    m_valid = np.zeros((b, lags + 1))  # valid flags
    last = np.zeros((b, net.action_dim))
    eye_pi, eye_model = np.eye(net.action_dim), np.eye(fitted.n_actions)
    alive, value = np.ones((n_h, b)), np.zeros((n_h, b))
    running = np.ones(n_h, bool)  # a halt whose rollouts can no longer add 1e-9 is done
    stopped_early = False
    ones = np.ones(b)
    for t in range(cfg.n_steps):
        p_obs, p_prev, p_valid = _push(p_obs, net.normalize(raw)), _push(p_prev, last), _push(p_valid, ones)
        a_pi = np.asarray(policy.choose(p_obs, p_prev, p_valid, raw), np.int64)
        last = eye_pi[a_pi]
        z = (raw - fitted.obs_mean) / fitted.obs_std
        m_z, m_valid = _push(m_z, z), _push(m_valid, ones)
        a_model = to_model_action[a_pi]
        m_act = _push(m_act, eye_model[a_model])
        checked = [i for i, h in enumerate(halts) if h > 0 and running[i]]
        if checked:
            query = np.flatnonzero((alive[checked] > 0.0).any(axis=0))
            dist, radius = _support_distances(sup, z, a_model, query)
            for i in checked:
                keep = alive[i, query] > 0.0
                off = query[keep][_outside(dist[keep], radius[keep], halts[i])]
                value[i, off] += cfg.gamma**t * alive[i, off] * sup.low
                alive[i, off] = 0.0
        x = features(m_z, m_act, m_valid).reshape(m, e, -1)
        out = np.asarray(_predict(fitted.nets, jnp.asarray(x)), np.float64).reshape(b, -1)
        reward = out[:, -2] * fitted.reward_std + fitted.reward_mean
        survive = np.exp(-np.logaddexp(0.0, out[:, -1]))  # P(no failure) = 1 - sigmoid
        for i in np.flatnonzero(running):
            value[i] += cfg.gamma**t * alive[i] * reward
            alive[i] = alive[i] * survive
            if cfg.gamma ** (t + 1) * alive[i].max(initial=0.0) < 1e-9:
                running[i] = False
        if not running.any():
            stopped_early = True
            break
        raw = (z + out[:, :zdim] * fitted.delta_std) * fitted.obs_std + fitted.obs_mean
        if progress is not None:
            progress(t + 1)
    if progress is not None and stopped_early:
        progress(cfg.n_steps)
    return value.reshape(n_h, m, e)


def resample_means(values: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """(M,) each model's mean of per-start values (M, E) over the starts of its own resample (``counts``:
    how often each is drawn; model 0: all)."""
    return np.sum(values * counts, axis=1) / np.maximum(counts.sum(axis=1), 1)


def summarize(
    cfg: ModelEvalConfig, values: np.ndarray, counts: np.ndarray, bounds: tuple[float, float]
) -> dict:
    """{"value", "fit_value", "ci_low", "ci_high", "replicates"} of per-model, per-start values (M, E):
    each model's value (:func:`resample_means`) clipped to ``bounds``, then bagged as FQE's fits are
    (:func:`mpen.rl.fqe.bagged_estimate`)."""
    lo, hi = bounds
    return bagged_estimate(np.clip(resample_means(values, counts), lo, hi), cfg.level)
