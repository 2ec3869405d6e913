"""The batched online agent in JAX: feature extraction (raw observation or MPEN recall) and the action of
its RL stage's controller (``act`` of :mod:`mpen.stages`), with the exploration and greedy-evaluation loops
of the paper's online protocol.

Everything here is a pure function of one trial's ``agent`` arrays (a dict pytree) and is vmapped over trials
(and over evaluation runs), so all trials of a condition step together as one jitted program.

agent = {"mean", "std": observation normalization (Z,); "mpen": MPEN params or {};
         "edges" (D, B-1), "center" (D,), "rotation" (D, D): the grid; "policy" (S,) int32;
         "pi": policy-network params (only for the "network" controller);
         "q": Q-network params (only for the "q" controller);
         "plans" (C, H) int32, "plan_inputs" (C, H, A), "plan_weights" (H,): the candidate plans of the "mpc"
         controller, their action inputs and the weight of each forecast step;
         "gain" (D,), "forces" (A,), "deadband" (), optionally "bias" (): the "linear" controller}
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from mpen import stages
from mpen.envs import cartpole
from mpen.envs.plant import CartPolePlant
from mpen.models.mpen import clip_inputs, encode
from mpen.models.recall import FilterBuffer, filter_push, filter_reset


@dataclass(frozen=True)
class AgentSpec:
    """The static shape of an agent (hashable: it selects the compiled program)."""

    view: str  # what the plant shows the agent: "full" (4-D state) or "partial" (x, x_dot, angle)
    past: int  # past slots the agent remembers besides the current observation (MPEN lags)
    use_mpen: bool  # features = MPEN state (else the raw observation)
    n_actions: int = cartpole.N_ACTIONS
    controller: str = "table"  # which stage acts (mpen.stages.STAGES' controller names): "table" (a policy
    # table on the grid), "q" (fitted Q networks), "network" (a policy net on the MPEN state), "mpc"
    # (candidate plans scored by the MPEN) or "linear" (a linear regulator)

    distractors: int = 0  # extra observables from mpen.envs.distractors appended to the view (0 = none)
    stack: int = 0  # features = the last ``stack`` observations and actions, projected (the stack baseline)
    stack_valid: bool = False  # the stacked features also hold the slots' valid flags
    with_obs: bool = False  # MPEN features followed by the current raw observation (for the Q network)
    input_clip: float = 0.0  # > 0: the MPEN's normalized inputs clipped at +-input_clip (MPENConfig)
    start_spread: float = 0.0  # > 0: exploration (re)starts spread the cart over +-start_spread (the plant)

    @property
    def plant(self) -> CartPolePlant:
        """The plant this agent explores (:mod:`mpen.envs.plant`; with its start spread)."""
        return CartPolePlant(self.view, self.distractors, self.start_spread)

    @property
    def eval_plant(self) -> CartPolePlant:
        """The plant greedy evaluation starts on: always the task's own starts (no spread)."""
        return CartPolePlant(self.view, self.distractors)

    @property
    def obs_dim(self) -> int:
        return self.plant.obs_dim


def true_state(spec: AgentSpec, plant) -> jax.Array:
    """The cart-pole's own 4-D state inside a plant state."""
    return spec.plant.true_state(plant)


def plant_observation(spec: AgentSpec, plant) -> jax.Array:
    """What the plant shows: the view of the cart-pole, then the distractors."""
    return spec.plant.observe(plant)


def _observe(spec: AgentSpec, agent: dict, state) -> jax.Array:
    return (plant_observation(spec, state) - agent["mean"]) / agent["std"]


def features(spec: AgentSpec, agent: dict, buf: FilterBuffer) -> jax.Array:
    """The continuous state the table is built on."""
    if spec.stack:  # agent["stack_mean"] (K,), agent["stack_proj"] (K, d): a projection fitted on data
        parts = [buf.obs.reshape(-1), buf.prev_action.reshape(-1)]
        if spec.stack_valid:  # also whether each stacked slot holds an observation (False before a start)
            parts.append(buf.valid)
        return (jnp.concatenate(parts) - agent["stack_mean"]) @ agent["stack_proj"]
    obs = buf.obs[-1] * agent["std"] + agent["mean"]
    if spec.use_mpen:
        state = encode(agent["mpen"], clip_inputs(buf.obs, spec.input_clip), buf.prev_action, buf.valid)
        return jnp.concatenate([state, obs]) if spec.with_obs else state
    return obs


def greedy(spec: AgentSpec, agent: dict, x: jax.Array) -> jax.Array:
    """The current policy's action for features x: the ``act`` of the stage whose controller the spec names
    (:mod:`mpen.stages`)."""
    return stages.by_controller(spec.controller).act(agent, x)


def start(
    spec: AgentSpec, agent: dict, key: jax.Array, plant: CartPolePlant | None = None
) -> tuple[jax.Array, FilterBuffer]:
    """A fresh episode: reset the plant (default: the exploring one) and the agent's memory, and take in the
    first observation."""
    state = (plant or spec.plant).reset(key)
    buf = filter_reset(spec.past, spec.obs_dim, spec.n_actions)
    buf = filter_push(buf, _observe(spec, agent, state), jnp.zeros(spec.n_actions))
    return state, buf


def _advance(spec: AgentSpec, agent: dict, state, buf, action, key, due=None):
    """One plant step; on failure (or where ``due``: the episode has run its length and is cut off) a new
    episode starts (a new cart-pole; distractors run on). Returns the new (state, buf), reward, terminal."""
    nxt, reward, term = spec.plant.step(state, action)
    pushed = filter_push(buf, _observe(spec, agent, nxt), jax.nn.one_hot(action, spec.n_actions))
    r_state = spec.plant.restart(nxt, key)
    r_buf = filter_push(
        filter_reset(spec.past, spec.obs_dim, spec.n_actions),
        _observe(spec, agent, r_state),
        jnp.zeros(spec.n_actions),
    )
    new = term if due is None else jnp.logical_or(term, due)
    state = jax.tree.map(lambda a, b: jnp.where(new, a, b), r_state, nxt)
    buf = jax.tree.map(lambda a, b: jnp.where(new, a, b), r_buf, pushed)
    return state, buf, reward, term


# size: jitted with the spec static; the loop state is passed apart so that jit can donate it
@partial(jax.jit, static_argnums=(0, 5, 7))
def explore(spec: AgentSpec, agent: dict, state, buf, key, n_steps: int, epsilon, cap: int = 0, age=None):
    """``n_steps`` epsilon-greedy steps of every trial (leading axis).

    Returns the new carry and the records x, action, reward, terminal, x_next (features after the step;
    meaningless where terminal), obs and the true state. With ``cap`` > 0 an episode that has run ``cap``
    steps without failing is cut off and a new one starts (``age``: per trial the steps the current episode
    has run so far); the records then also hold "truncated", true on the row after which an episode was cut
    off (its x_next, the next episode's first features, is meaningless too: planners leave such rows out).
    """

    def one_trial(agent, state, buf, key, age):
        def body(carry, _):
            state, buf, key, age = carry
            key, k_eps, k_act, k_reset = jax.random.split(key, 4)
            x = features(spec, agent, buf)
            rand = jax.random.randint(k_act, (), 0, spec.n_actions)
            action = jnp.where(jax.random.uniform(k_eps) < epsilon, rand, greedy(spec, agent, x))
            obs = plant_observation(spec, state)
            due = age + 1 >= cap if cap > 0 else None
            new_state, new_buf, reward, term = _advance(spec, agent, state, buf, action, k_reset, due)
            rec = {"x": x, "action": action, "reward": reward, "terminal": term, "obs": obs}
            if cap > 0:
                rec["truncated"] = jnp.logical_and(due, jnp.logical_not(term))
                age = jnp.where(jnp.logical_or(term, due), 0, age + 1)
            rec["state"] = true_state(spec, state)
            return (new_state, new_buf, key, age), rec

        (state, buf, key, age), rec = jax.lax.scan(body, (state, buf, key, age), None, length=n_steps)
        x_last = features(spec, agent, buf)
        rec["x_next"] = jnp.concatenate([rec["x"][1:], x_last[None]])[:n_steps]
        return state, buf, key, rec

    if age is None:
        age = jnp.zeros(key.shape[0], jnp.int32)
    return jax.vmap(one_trial)(agent, state, buf, key, age)


@partial(jax.jit, static_argnums=(0,))
def greedy_batch(spec: AgentSpec, agent: dict, x: jax.Array) -> jax.Array:
    """The policy's actions for features ``x`` (trials, rows, D) of a (trials,) batch of agents."""
    return jax.vmap(lambda a, xs: jax.vmap(lambda v: greedy(spec, a, v))(xs))(agent, x)


@partial(jax.jit, static_argnums=(0,))
def features_batch(spec: AgentSpec, agent: dict, buf: FilterBuffer) -> jax.Array:
    """Features of a (trials,) batch of agents and memories."""
    return jax.vmap(partial(features, spec))(agent, buf)


@partial(jax.jit, static_argnums=(0,))
def start_batch(spec: AgentSpec, agent: dict, keys: jax.Array):
    """Fresh episodes for a (trials,) batch of agents and keys."""
    return jax.vmap(partial(start, spec))(agent, keys)


def _eval_step(spec: AgentSpec):
    """One greedy step of every run of every trial: (agent, state, buf, alive, steps), advanced."""

    def one(agent, state, buf, alive, steps):
        action = greedy(spec, agent, features(spec, agent, buf))
        nxt, _, term = spec.plant.step(state, action)
        pushed = filter_push(buf, _observe(spec, agent, nxt), jax.nn.one_hot(action, spec.n_actions))
        ok = alive & ~term
        return nxt, pushed, ok, steps + ok.astype(steps.dtype)

    return jax.vmap(jax.vmap(one, in_axes=(None, 0, 0, 0, 0)))


@partial(jax.jit, static_argnums=(0,))
def _eval_start(spec: AgentSpec, agent: dict, keys: jax.Array):
    start_eval = partial(start, spec, plant=spec.eval_plant)
    return jax.vmap(jax.vmap(start_eval, in_axes=(None, 0)))(agent, keys)


@partial(jax.jit, static_argnums=(0,))
def _eval_until(spec: AgentSpec, agent: dict, state, buf, alive, steps, i, end):
    """Step the runs together from step ``i`` until step ``end`` or until every run has failed."""
    batched = _eval_step(spec)

    def cond(c):
        return (c[4] < end) & jnp.any(c[2])

    def body(c):
        state, buf, alive, steps, i = c
        return (*batched(agent, state, buf, alive, steps), i + 1)

    return jax.lax.while_loop(cond, body, (state, buf, alive, steps, i))


@partial(jax.jit, static_argnums=(0, 3))
def evaluate_joint(spec: AgentSpec, agent: dict, keys: jax.Array, cap: int) -> jax.Array:
    """:func:`evaluate` as one program: every trial steps until the last run of all has failed or reached
    the cap (the reference that :func:`evaluate` must equal)."""
    state, buf = _eval_start(spec, agent, keys)
    alive = jnp.ones(keys.shape[:2], bool)
    steps = jnp.zeros(keys.shape[:2], jnp.int32)
    return _eval_until(spec, agent, state, buf, alive, steps, jnp.int32(0), jnp.int32(cap))[3]


EVAL_FIRST_SEGMENT = 512  # greedy steps before the first look for finished runs; segments then double
EVAL_MAX_SEGMENT = 16_384


def _pow2(n: int) -> int:
    return 1 << max(0, int(np.ceil(np.log2(n))))


def _survivors(alive: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """Where the unfinished runs go: batch rows (T',) and columns (T', K) into the current (T, R) batch,
    T' and K powers of two (or the current sizes), padded with finished runs; None if that is no smaller."""
    n_rows, n_cols = alive.shape
    busy = np.flatnonzero(alive.any(axis=1))
    k = min(n_cols, _pow2(int(alive.sum(axis=1).max())))
    t = min(n_rows, _pow2(len(busy)))
    if t * k >= n_rows * n_cols:
        return None
    rows = np.concatenate([busy, np.full(t - len(busy), np.flatnonzero(~alive.any(axis=1))[:1])]).astype(int)
    cols = np.empty((t, k), int)
    for j, r in enumerate(rows):
        live, dead = np.flatnonzero(alive[r]), np.flatnonzero(~alive[r])
        cols[j] = np.concatenate([live, dead])[:k] if len(live) < k else live
    return rows, cols


def evaluate(spec: AgentSpec, agent: dict, keys: jax.Array, cap: int) -> np.ndarray:
    """Greedy runs from fresh starts: keys (trials, runs). Returns balanced steps (trials, runs), at most cap.

    The runs step together in segments (512 steps, doubling to 16,384); after each, finished runs leave the
    batch: it shrinks to the trials with a run still going and, per trial, to as many runs as the busiest
    one has (both rounded up to a power of two, padded with finished runs), so a chunk whose one policy
    balances no longer steps every run of every trial to the cap. Within a trial the runs share the agent's
    weights as in :func:`evaluate_joint`, so the steps equal its steps (tested)."""
    state, buf = _eval_start(spec, agent, keys)
    alive = jnp.ones(keys.shape[:2], bool)
    steps = jnp.zeros(keys.shape[:2], jnp.int32)
    trial, run = np.indices(keys.shape[:2])  # where each lane of the batch came from
    out = np.zeros(keys.shape[:2], np.int32)
    i, segment = 0, EVAL_FIRST_SEGMENT
    while True:
        end = min(cap, i + segment)
        state, buf, alive, steps, _ = _eval_until(
            spec, agent, state, buf, alive, steps, jnp.int32(i), jnp.int32(end)
        )
        i, segment = end, min(2 * segment, EVAL_MAX_SEGMENT)
        alive_np = np.asarray(alive)
        out[trial, run] = np.asarray(steps)  # padding repeats finished lanes, which rewrite their own steps
        if i >= cap or not alive_np.any():
            return out
        where = _survivors(alive_np)
        if where is not None:
            rows, cols = where
            trial, run = trial[rows[:, None], cols], run[rows[:, None], cols]
            agent = jax.tree.map(lambda a: a[rows], agent)  # noqa: B023 (applied at once)
            state, buf, alive, steps = jax.tree.map(
                lambda a: a[rows[:, None], cols],  # noqa: B023
                (state, buf, alive, steps),
            )


ANGLE = 2  # the pole angle's place in the plant's observation (both views: x, x_dot, angle, ...)
PD_GAINS = (18.0, 3.0)  # the operator's controller: push by the sign of 18 angle + 3 angular velocity


def pd_action(angle: jax.Array, prev_angle: jax.Array) -> jax.Array:
    """The behaviour controller of ``mpen.initial=behaviour``, on observables only: push right (2) if
    18 angle_t + 3 (angle_t - angle_{t-1}) / tau > 0, else left (0)."""
    u = PD_GAINS[0] * angle + PD_GAINS[1] * (angle - prev_angle) / cartpole.DEFAULT_PARAMS.tau
    return jnp.where(u > 0, 2, 0)


@partial(jax.jit, static_argnums=(0, 2, 3))
def operator_rollouts(
    plant: CartPolePlant, keys: jax.Array, n_steps: int, mode: str, persistence, epsilon
) -> dict:
    """``n_steps`` transitions per key (leading axis = trial) of data an operator could collect:

    "persistent": a uniformly random action held for a geometric number of steps (a new draw with
    probability 1 / ``persistence`` at every step, and at every episode start); "behaviour": the PD
    controller :func:`pd_action` on the observed angle, with a random action instead with probability
    ``epsilon``. Records: obs, action, reward, terminal and the true state (as :func:`explore` gives them).
    """
    if mode not in ("persistent", "behaviour"):
        raise ValueError(f"operator data must be 'persistent' or 'behaviour', got {mode!r}")

    def one(key):
        key, k0 = jax.random.split(key)
        state = plant.reset(k0)
        first_angle = plant.observe(state)[ANGLE]

        def body(carry, _):
            state, key, prev_action, prev_angle, fresh = carry
            key, k_new, k_act, k_reset = jax.random.split(key, 4)
            obs = plant.observe(state)
            rand = jax.random.randint(k_act, (), 0, plant.n_actions)
            angle = obs[ANGLE]
            if mode == "persistent":
                draw = fresh | (jax.random.uniform(k_new) < 1.0 / persistence)
                action = jnp.where(draw, rand, prev_action)
            else:
                ctrl = pd_action(angle, jnp.where(fresh, angle, prev_angle))
                action = jnp.where(jax.random.uniform(k_new) < epsilon, rand, ctrl)
            nxt, reward, term = plant.step(state, action)
            rec = {"action": action, "reward": reward, "terminal": term, "obs": obs}
            rec["state"] = plant.true_state(state)
            state = jax.tree.map(lambda a, b: jnp.where(term, a, b), plant.restart(nxt, k_reset), nxt)
            return (state, key, action, angle, term), rec

        init = (state, key, jnp.int32(0), first_angle, jnp.bool_(True))
        _, rec = jax.lax.scan(body, init, None, length=n_steps)
        return rec

    return jax.vmap(one)(keys)


@partial(jax.jit, static_argnums=(0,))
def replay_features(spec: AgentSpec, agent: dict, obs: jax.Array, action: jax.Array, first: jax.Array):
    """The features a (trials,) batch of agents had computed at every recorded row: the rows' raw
    observations ``obs`` (trials, N, Z), actions (trials, N) and episode starts ``first`` (trials, N) fed
    through each agent's own filter (as it acts). Used to look at old records with an older agent."""

    def one_trial(agent, obs, action, first):
        empty = filter_reset(spec.past, spec.obs_dim, spec.n_actions)

        def body(carry, row):
            buf, prev = carry
            z, a, f = row
            buf = jax.tree.map(lambda e, b: jnp.where(f, e, b), empty, buf)
            prev_a = jnp.where(f, 0.0, jax.nn.one_hot(prev, spec.n_actions))
            buf = filter_push(buf, (z - agent["mean"]) / agent["std"], prev_a)
            return (buf, a), features(spec, agent, buf)

        _, x = jax.lax.scan(body, (empty, jnp.int32(0)), (obs, action, first))
        return x

    return jax.vmap(one_trial)(agent, obs, action, first)
