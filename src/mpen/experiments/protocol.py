"""The paper's online protocol (section 4), run for many trials of one condition at once.

Per trial: ``random_steps`` transitions with random actions, then a policy from policy iteration on all
transitions so far, then epsilon-greedy exploration with the current policy and a new policy every
``replan_every`` transitions until ``budget``. After each new policy, ``eval_runs`` greedy runs from fresh
starts, each capped at ``eval_cap`` steps, give one curve point.

Which policy a curve point evaluates is the *deployed* one (``deploy``): with "latest" (the paper) every new
policy is deployed at once; with "trial" a new policy explores first (its epsilon-greedy block of
``replan_every`` transitions, counted like every other) and replaces the deployed one only if that block
failed no more often than the deployed policy's own block did (``deploy_ties``: whether an equal count goes
to the newer policy, the default, or keeps the deployed one); with "fqe" the new policy replaces the
deployed one only if fitted Q evaluation (:mod:`mpen.rl.fqe`) on all data so far rates it at least as high.
Exploration always follows the newest policy, so learning is the same under every rule. With ``vote`` k > 1
the table conditions' newest policy is itself the per-cell majority of the last k plans on the same grid
(ties to the newest plan; so k = 2 is k = 1), and it explores and is deployed as above; with
``q_snapshots`` k > 1 the Q conditions act on the ensemble members of their last k fits together. With
``explore_cap`` N > 0 an exploration episode is cut off after N steps without a failure (more starts per
block); the cut-off rows are left out of planning (:func:`planning_rows`).
"""

from __future__ import annotations

import dataclasses
import hashlib
from collections.abc import Callable
from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
import numpy as np

from mpen.data.transitions import Transitions
from mpen.envs.cartpole import TASK_RANGES
from mpen.experiments import agent as ag
from mpen.experiments.settings import InitialData, ProtocolConfig
from mpen.rl import fqe as fqe_
from mpen.rl import nfq as nfq_
from mpen.rl.discretize import Discretizer
from mpen.rl.table import grid_arrays
from mpen.stages.online import Builder, Setup, joined_rows, planning_rows


@dataclass
class TrialResult:
    seed: int
    curve: list[dict] = field(default_factory=list)
    solved_at: int | None = None
    extra: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return {"seed": self.seed, "curve": self.curve, "solved_at": self.solved_at, **self.extra}


def raw_agents(z: int, t: int) -> list[dict]:
    """``t`` agents that see the plant's ``z`` observables as they are (no normalization, no network)."""
    return [{"mean": np.zeros(z), "std": np.ones(z), "mpen": {}} for _ in range(t)]


def seed_records(d: Transitions, states: np.ndarray) -> dict:
    """A trial's random data as online-protocol records (``prior_data`` of :func:`run_online`), with
    features ``states``; the true state is not kept (zeros)."""
    return {
        "x": states,
        "action": d.action,
        "reward": d.reward,
        "terminal": d.terminal,
        "x_next": next_states(states),
        "obs": d.obs,
        "state": np.zeros((d.n, 4)),
        "first": d.position == 0,
    }


def episode_ages(age: np.ndarray, ends: np.ndarray) -> np.ndarray:
    """Per trial the steps the current episode has run after a block whose rows ``ends`` (trials, n) mark
    where an episode ended, given the steps ``age`` it had run before the block."""
    n = ends.shape[1]
    last = np.where(ends.any(axis=1), n - 1 - np.argmax(ends[:, ::-1], axis=1), -1)
    return np.where(last < 0, age + n, n - 1 - last).astype(np.int32)


def next_states(states: np.ndarray) -> np.ndarray:
    """x_next for every row: the next row's state. On an episode's last row it is meaningless (terminal rows
    never use it; the very last row is fixed by the protocol; a truncated random-data episode's last row is
    the one transition per dataset that gets the next episode's first state)."""
    return np.r_[states[1:], states[-1:]]


def stack_agents(agents: list[dict]) -> dict:
    return jax.tree.map(lambda *xs: jnp.asarray(np.stack(xs), dtype=jnp.asarray(xs[0]).dtype), *agents)


def summarize(steps: np.ndarray, cap: int, transitions: int) -> dict:
    return {
        "transitions": int(transitions),
        "balanced_mean": float(steps.mean()),
        "balanced_min": int(steps.min()),
        "balanced_median": float(np.median(steps)),
        "solved_runs": float(np.mean(steps >= cap)),
    }


def point_summary(steps: np.ndarray, cap: int) -> dict:
    """What a progress report says of one curve point of all trials: steps (trials, runs) -> the median over
    trials of the runs' median balanced steps, and how many trials have every run at ``cap``."""
    steps = np.asarray(steps)
    return {
        "balanced_median": float(np.median(np.median(steps, axis=1))),
        "solved": int(np.sum(steps.min(axis=1) >= cap)),
    }


def trial_keys(seed: int) -> dict:
    base = jax.random.PRNGKey(seed)
    names = ["explore", "eval", "mpen_data", "nfq"]
    return {name: jax.random.fold_in(base, i) for i, name in enumerate(names)}


@dataclass(frozen=True)
class Inputs:
    """What a condition hands the online loop beside its agents and stage.

    fixed_grids: per trial a grid that stays fixed (the MPEN condition fits it on the network's training
    states); else a table stage fits its own. prior_data: per trial transitions (same record keys plus
    "first", true at episode starts) that seed the planner before the online data. fqe: the off-policy
    evaluation of ``protocol.deploy == "fqe"`` (default: FQEConfig at the stage's discount). offline: plant
    transitions spent before the protocol (a network's training data): every curve point carries
    ``transitions_total`` = ``transitions`` + offline, and + the transitions any refresh reports. rounds: the
    schedule of the rounds conditions (``mpen-rcnn``, ``mpen-mpc``) instead of the protocol's: this many
    blocks of ``protocol.replan_every`` transitions after the first point, each from fresh episodes, and
    every point counts all plant transitions (``offline`` included) and says its round."""

    fixed_grids: list[Discretizer] | None = None
    prior_data: list[dict] | None = None
    fqe: fqe_.FQEConfig | None = None
    offline: int = 0
    rounds: int | None = None


@dataclass(frozen=True)
class Hooks:
    """The callbacks of the online loop.

    progress: the runner's, after every curve point. refresh(done, data) -> (base_agents, grids, data):
    called before planning when ``done`` (transitions so far) is in ``refresh_at``, with every trial's
    records so far (prior first; "first" marks episode starts); it may retrain the feature extractor and
    must return the records with "x" and "x_next" recomputed. finish(done, data): called once at the end
    with every trial's records."""

    progress: Callable[..., None] | None = None
    refresh: Callable[[int, list[dict]], tuple[list[dict], list[Discretizer], list[dict]]] | None = None
    refresh_at: tuple[int, ...] = ()
    finish: Callable[[int, list[dict]], None] | None = None


def run_online(
    spec: ag.AgentSpec,
    base_agents: list[dict],
    seeds: list[int],
    protocol: ProtocolConfig,
    stage: Builder,
    inputs: Inputs = Inputs(),
    hooks: Hooks = Hooks(),
) -> list[TrialResult]:
    """Run the online protocol for all trials of one condition in lockstep.

    base_agents: per trial the feature arrays ("mean", "std", "mpen"). stage: the condition's RL stage with
    its settings (``online(...)`` of a :mod:`mpen.stages` module, e.g. ``stages.table.online(cfg.table)``),
    built with the trials' :class:`mpen.stages.online.Setup`; it re-plans the controller that
    ``spec.controller`` acts by. inputs: the condition's prior data, grids, schedule and evaluation; hooks:
    its callbacks. The deployed policy keeps its own feature arrays across a refresh (a policy stays what it
    was); ``protocol.deploy=fqe`` rates it on its own features of the records."""
    fixed_grids, prior_data, fqe, rounds = inputs.fixed_grids, inputs.prior_data, inputs.fqe, inputs.rounds
    if not protocol.random_steps and prior_data is None and rounds is None:
        raise ValueError(
            "protocol.random_steps=0 needs a condition that plans on prior data first (mpen-lqr)"
        )
    if protocol.start_spread != spec.start_spread:
        spec = dataclasses.replace(spec, start_spread=protocol.start_spread)
    t = len(seeds)
    keys = [trial_keys(s) for s in seeds]
    capacity = protocol.budget + (len(prior_data[0]["x"]) if prior_data is not None else 0)
    stage = stage(_setup(spec, base_agents, keys, fixed_grids, capacity))
    if stage.controller != spec.controller:
        raise ValueError(
            f"the stage re-plans a {stage.controller!r} controller; the agent acts by {spec.controller!r}"
        )
    budget = protocol.budget if rounds is None else rounds * protocol.replan_every

    def agents_now() -> dict:
        stacked = stack_agents([{**base_agents[i], **stage.arrays(i)} for i in range(t)])
        return stacked | stage.batched()

    agents = agents_now()
    plant = (_Exploration if rounds is None else _FreshEpisodes)(spec, protocol, keys, agents, prior_data)
    results = [TrialResult(seed=s) for s in seeds]
    if fqe is None:
        fqe = fqe_.FQEConfig() if stage.gamma is None else fqe_.FQEConfig(gamma=stage.gamma)
    deployer = Deployment(protocol, spec, fqe, capacity)
    curve = Curve(spec, protocol, results, inputs.offline, hooks.progress, counted_in_all=rounds is not None)
    try:
        if protocol.random_steps:
            plant.collect(agents, protocol.random_steps, 1.0)
        done = protocol.random_steps
        point = 0
        while True:
            if hooks.refresh is not None and done in hooks.refresh_at:
                base_agents, grids, joined = hooks.refresh(done, [joined_rows(d) for d in plant.data])
                stage.refreshed(done, grids)
                agents = agents_now()
                plant.refreshed(agents, joined)
                deployer.refreshed()
            stage.replan(done, point, plant.data)
            agents = agents_now()
            deployed, notes = deployer.choose(agents, plant.data, point)
            eval_keys = jnp.stack(
                [jax.random.split(jax.random.fold_in(k["eval"], point), protocol.eval_runs) for k in keys]
            )
            curve.add(deployed, eval_keys, done, notes)
            point += 1
            if done >= budget:
                break
            n = min(protocol.replan_every, budget - done)
            failures = plant.collect(agents, n, protocol.epsilon)
            curve.explored(failures)  # how the newest policy did on the plant while it explored
            deployer.explored(agents, failures)
            done += n
            curve.report()
        curve.finish()
    finally:
        curve.close()
    if hooks.finish is not None:
        hooks.finish(done, [joined_rows(d) for d in plant.data])
    return results


def _setup(
    spec: ag.AgentSpec, base_agents: list[dict], keys: list[dict], fixed_grids, capacity: int
) -> Setup:
    """What the stage is told of the trials: their features' width, their keys, the task's ranges."""
    raw = not (spec.use_mpen or spec.stack)
    return Setup(
        trials=len(keys),
        dims=feature_dim(spec, base_agents[0]),
        n_actions=spec.n_actions,
        keys=jnp.stack([k["nfq"] for k in keys]),
        capacity=capacity,
        fixed_grids=fixed_grids,
        ranges=None if spec.use_mpen else TASK_RANGES[spec.view],
        default_bins=16 if spec.obs_dim == 3 and raw else 8,
    )


class _Exploration:
    """The trials' plant episodes under the acting policy and every transition recorded: per trial the
    records (the prior data first, then one block per call of ``collect``; "first" marks episode starts,
    "truncated" the rows where ``protocol.explore_cap`` cut an exploration episode off)."""

    continues = True  # the next block goes on from the plant's current episodes

    def __init__(self, spec, protocol: ProtocolConfig, keys: list[dict], agents: dict, prior_data):
        t = len(keys)
        self.spec, self.cap = spec, protocol.explore_cap
        explore_keys = jnp.stack([k["explore"] for k in keys])
        self.keys, start_keys = jax.vmap(jax.random.split, out_axes=1)(explore_keys)
        self.state, self.buf = ag.start_batch(spec, agents, start_keys)
        self.data: list[dict[str, list]] = [{} for _ in range(t)]
        if prior_data is not None:
            for i in range(t):
                self.data[i] = {k: [np.asarray(v)] for k, v in prior_data[i].items()}
                if self.cap:  # the prior rows were never cut off
                    self.data[i]["truncated"] = [np.zeros(len(prior_data[i]["x"]), bool)]
        self.fresh = np.ones(t, dtype=bool)  # the next recorded row starts an episode
        self.age = np.zeros(t, np.int32)  # steps the current exploration episode has run (explore_cap)

    def collect(self, agents: dict, n_steps: int, epsilon: float) -> np.ndarray:
        """``n_steps`` epsilon-greedy steps of every trial, recorded; per trial the block's failures."""
        cap = self.cap
        age = jnp.asarray(self.age) if cap else None
        self.state, self.buf, self.keys, rec = ag.explore(
            self.spec, agents, self.state, self.buf, self.keys, n_steps, epsilon, cap, age
        )
        rec = jax.tree.map(np.asarray, rec)
        ends = rec["terminal"] | rec["truncated"] if cap else rec["terminal"]
        for i, d in enumerate(self.data):
            for k, v in rec.items():
                d.setdefault(k, []).append(v[i])
            d.setdefault("first", []).append(np.r_[self.fresh[i], ends[i][:-1]])
            self.fresh[i] = ends[i][-1]
        self.age = episode_ages(self.age, ends)
        return np.array([int(np.sum(d["terminal"][-1])) for d in self.data])

    def refreshed(self, agents: dict, joined: list[dict]) -> None:
        """The records with the retrained features (``joined``, one array per key); where the next block
        goes on, the last row's next state is the new features' of the plant's current history."""
        last = np.asarray(ag.features_batch(self.spec, agents, self.buf)) if self.continues else None
        for i, d in enumerate(joined):
            if last is not None:
                d["x_next"][-1] = last[i]
            self.data[i] = {k: [v] for k, v in d.items()}


class _FreshEpisodes(_Exploration):
    """The rounds conditions' plant: every block of ``collect`` starts fresh episodes (keys of the stream
    ``explore`` + 1), and a block's last row is never continued."""

    continues = False  # no row continues: the next block starts fresh episodes

    def __init__(self, spec, protocol: ProtocolConfig, keys: list[dict], agents: dict, prior_data):
        t = len(keys)
        self.spec, self.cap = spec, 0
        self.keys = jnp.stack([jax.random.fold_in(k["explore"], 1) for k in keys])
        self.data = [{} for _ in range(t)]
        self.fresh = np.ones(t, dtype=bool)
        self.age = np.zeros(t, np.int32)

    def collect(self, agents: dict, n_steps: int, epsilon: float) -> np.ndarray:
        self.keys, start_keys = jax.vmap(jax.random.split, out_axes=1)(self.keys)
        self.state, self.buf = ag.start_batch(self.spec, agents, start_keys)
        self.fresh[:] = True
        return super().collect(agents, n_steps, epsilon)


OVERLAP_EVALUATION = True  # False: every evaluation runs at its point, in the calling thread (profiling)


class Curve:
    """The curve points of :func:`run_online`: each deployed policy's greedy evaluation, run in a thread of
    its own beside the learning that follows it (nothing in learning reads an evaluation, so a free core
    shortens the run and the results are those of evaluating at once), and the points' records in
    ``results``, written in order once their evaluations are done.

    ``add`` starts a point's evaluation; ``explored(failures)`` records how that point's policy did while it
    explored; ``report`` records the points whose evaluations are done (and calls ``progress(done,
    point_summary)`` for each); ``finish`` waits for the rest. A point's record is its summary, then
    ``transitions_total`` and the deployment notes, then ``explore_failures`` (all points but the last)."""

    def __init__(
        self,
        spec,
        protocol: ProtocolConfig,
        results: list[TrialResult],
        offline: int,
        progress,
        counted_in_all: bool = False,
    ):
        from concurrent.futures import ThreadPoolExecutor

        self.spec, self.protocol, self.results = spec, protocol, results
        self.offline, self.progress = offline, progress
        # the rounds' points: "transitions" counts every plant transition, the point says its round, and
        # exploration failures are not recorded
        self.counted_in_all = counted_in_all
        self.pool = ThreadPoolExecutor(1, thread_name_prefix="mpen-eval") if OVERLAP_EVALUATION else None
        self.points: list[dict] = []  # in order: done, notes, the evaluation's future, failures
        self.recorded = 0

    def add(self, agents: dict, keys: jax.Array, done: int, notes: list[dict]) -> None:
        from concurrent.futures import Future

        if self.pool is not None:
            future = self.pool.submit(ag.evaluate, self.spec, agents, keys, self.protocol.eval_cap)
        else:
            future = Future()
            future.set_result(ag.evaluate(self.spec, agents, keys, self.protocol.eval_cap))
        self.points.append({"done": done, "notes": notes, "future": future, "failures": None})

    def explored(self, failures: np.ndarray) -> None:
        self.points[-1]["failures"] = failures

    def report(self, wait: bool = False) -> None:
        cap = self.protocol.eval_cap
        while self.recorded < len(self.points):
            point = self.points[self.recorded]
            if not (wait or point["future"].done()) or (point["failures"] is None and not wait):
                return
            steps = np.asarray(point["future"].result())
            done, total = point["done"], {"transitions_total": point["done"] + self.offline}
            if self.counted_in_all:
                done = total["transitions_total"]
            for i, res in enumerate(self.results):
                entry = summarize(steps[i], cap, done) | total | point["notes"][i]
                if self.counted_in_all:
                    entry["round"] = self.recorded
                elif point["failures"] is not None:
                    entry["explore_failures"] = int(point["failures"][i])
                res.curve.append(entry)
                if res.solved_at is None and steps[i].min() >= cap:
                    res.solved_at = done
            if self.progress is not None:
                self.progress(done, point_summary(steps, cap))
            point["future"] = None  # the agents it held are no longer needed
            self.recorded += 1

    def finish(self) -> None:
        self.report(wait=True)

    def close(self) -> None:
        """Stop the evaluations (those not started are dropped; after ``finish`` there are none)."""
        if self.pool is not None:
            self.pool.shutdown(wait=True, cancel_futures=True)


def _pick(mask: np.ndarray, a: dict, b: dict) -> dict:
    """Per trial (leading axis) the arrays of ``a`` where ``mask``, else of ``b``."""
    m = jnp.asarray(mask)
    return jax.tree.map(lambda x, y: jnp.where(m.reshape((-1,) + (1,) * (x.ndim - 1)), x, y), a, b)


class Deployment:
    """Which policy each trial deploys (``protocol.deploy``); the agents are stacked (trials,) arrays.

    ``choose(candidates, data, point)`` is called after every re-plan and returns the deployed agents and per
    trial the notes for the curve point; ``explored(agents, failures)`` after every exploration block with the
    policy that explored and its number of failures; ``refreshed()`` after the features were retrained (the
    records' "x" are then the new features). A deployed policy holds its own feature arrays, so it stays
    valid across a refresh; "fqe" then rates it on the features it computes itself (replayed records).
    """

    def __init__(self, protocol: ProtocolConfig, spec: ag.AgentSpec, fqe: fqe_.FQEConfig, capacity: int):
        self.rule, self.tolerance = protocol.deploy, protocol.deploy_tolerance
        self.ties_to_newest = protocol.deploy_ties == "newest"
        self.spec, self.fqe, self.capacity = spec, fqe, capacity
        self.deployed: dict | None = None
        self.deployed_failures: np.ndarray | None = None  # "trial": failures in the deployed policy's block
        self.tried: tuple[dict, np.ndarray] | None = None  # "trial": the last explored policy, its failures
        self.generation = 0  # refreshes so far
        self.deployed_generation: np.ndarray | None = None  # "fqe": per trial, when the deployed was planned

    def refreshed(self) -> None:
        self.generation += 1

    def choose(self, candidates: dict, data: list[dict], point: int) -> tuple[dict, list[dict]]:
        t = len(data)
        if self.rule == "latest":
            return candidates, [{} for _ in range(t)]
        if self.rule == "trial":
            if self.tried is None:  # nothing has been tried yet: the first policy is all there is
                self.deployed = candidates
                return candidates, [{"deployed": "newest"} for _ in range(t)]
            tried, failures = self.tried
            old = failures if self.deployed_failures is None else self.deployed_failures
            # ties go to the newer policy, which saw more data (or, with deploy_ties=deployed, stay)
            better = failures <= old if self.ties_to_newest else failures < old
            self.deployed = _pick(better, tried, self.deployed)
            self.deployed_failures = np.where(better, failures, old)
            return self.deployed, [{"deployed": "tried" if b else "kept"} for b in better]
        # "fqe"
        if self.deployed is None:
            self.deployed = candidates
            self.deployed_generation = np.full(t, self.generation)
            return candidates, [{"deployed": "newest"} for _ in range(t)]
        joined = [planning_rows(joined_rows(d)) for d in data]
        own = None
        stale = self.deployed_generation < self.generation
        if stale.any():  # the deployed policy's own features of the records (planned before a refresh)
            own = _own_features(self.spec, self.deployed, joined, stale)
        v_new, v_old = compare_policies(
            self.spec, candidates, self.deployed, joined, self.fqe, self.capacity, point, own
        )
        better = v_new >= v_old - self.tolerance
        self.deployed = _pick(better, candidates, self.deployed)
        self.deployed_generation = np.where(better, self.generation, self.deployed_generation)
        notes = [
            {"deployed": "newest" if b else "kept", "fqe": {"newest": float(n), "deployed": float(o)}}
            for b, n, o in zip(better, v_new, v_old, strict=True)
        ]
        return self.deployed, notes

    def explored(self, agents: dict, failures: np.ndarray) -> None:
        if self.rule == "trial":
            self.tried = (agents, failures.astype(float))


def _own_features(spec, agents: dict, data: list[dict], which: np.ndarray) -> list[np.ndarray | None]:
    """Per trial (where ``which``) the features ``agents`` compute themselves for the records, else None."""
    obs = jnp.asarray(np.stack([np.asarray(d["obs"], np.float32) for d in data]))
    action = jnp.asarray(np.stack([np.asarray(d["action"], np.int32) for d in data]))
    first = jnp.asarray(np.stack([np.asarray(d["first"], bool) for d in data]))
    x = np.asarray(ag.replay_features(spec, agents, obs, action, first))
    return [x[i] if w else None for i, w in enumerate(which)]


def compare_policies(spec, new: dict, old: dict, data: list[dict], cfg, capacity: int, point: int, own=None):
    """FQE values per trial of two stacked policies (``new`` and ``old``) on each trial's records; ``own``:
    per trial None or the features the old policy computes itself (its actions are then taken on those)."""
    cap = max(capacity, max(len(d["x"]) for d in data))

    def padded(key: str, override: list | None = None):
        rows = [
            d[key] if override is None or override[i] is None else override[i] for i, d in enumerate(data)
        ]
        return jnp.asarray(np.stack([nfq_.pad_rows(np.asarray(r, np.float32), cap) for r in rows]))

    x, x_next = padded("x"), padded("x_next")
    old_x, old_next = x, x_next
    if own is not None:
        old_x = padded("x", own)
        old_next = padded("x_next", [None if o is None else next_states(o) for o in own])
    items = []
    for agent, xs, xn in ((new, x, x_next), (old, old_x, old_next)):
        next_action = np.asarray(ag.greedy_batch(spec, agent, xn))
        action_pi = np.asarray(ag.greedy_batch(spec, agent, xs))
        for i, d in enumerate(data):
            n = len(d["x"])
            items.append(
                fqe_.with_starts(
                    {k: d[k] for k in ("x", "x_next", "action", "reward", "terminal", "first")}
                    | {"next_action": next_action[i, :n], "action_pi": action_pi[i, :n]}
                )
            )
    values = np.array([r["value"] for r in fqe_.evaluate(cfg, items, spec.n_actions, 1_000 + point, cap)])
    return values[: len(data)], values[len(data) :]


def feature_dim(spec: ag.AgentSpec, agent: dict) -> int:
    """Size of the agent's feature vector (the state the grid cuts)."""
    buf = ag.filter_reset(spec.past, spec.obs_dim, spec.n_actions)
    return int(np.asarray(ag.features(spec, jax.tree.map(jnp.asarray, agent), buf)).shape[0])


def random_rollouts(
    seeds: list[int], n: int, view: str = "partial", distractors: int = 0, start_spread: float = 0.0
) -> dict:
    """``n`` steps with uniformly random actions per seed: the explore records (leading axis = seed),
    including the true states behind the observations."""
    spec = ag.AgentSpec(view=view, past=0, use_mpen=False, distractors=distractors, start_spread=start_spread)
    z = spec.obs_dim
    agent = {
        "mean": np.zeros(z),
        "std": np.ones(z),
        "mpen": {},
        **grid_arrays(Discretizer.from_ranges(-np.ones(z), np.ones(z), 2)),
        "policy": np.zeros(2**z if not distractors else 1, np.int32),  # unused: epsilon = 1
    }
    agents = stack_agents([agent] * len(seeds))
    keys = jnp.stack([trial_keys(s)["mpen_data"] for s in seeds])
    keys, start_keys = jax.vmap(jax.random.split, out_axes=1)(keys)
    state, buf = ag.start_batch(spec, agents, start_keys)
    return jax.tree.map(np.asarray, ag.explore(spec, agents, state, buf, keys, n, 1.0)[3])


def shared_prior(
    spec: ag.AgentSpec,
    agents: list[dict],
    seeds: list[int],
    n: int,
    distractors: int = 0,
    start_spread: float = 0.0,
) -> list[dict]:
    """Per trial the ``n`` random-action transitions of ``protocol.prior=random``: the plant steps the MPEN
    conditions' networks train on (:func:`random_rollouts` of the partial view with the run's
    ``distractors``), as ``prior_data`` records of the agent ``spec`` (its own features of what its view
    shows of those steps: the true state for "full", the observation for "partial", and the distractors
    it sees). The last row's ``x_next`` is the features after it (one plant step more is simulated)."""
    if spec.distractors not in (0, distractors):
        raise ValueError(f"the agent sees {spec.distractors} distractors, the plant has {distractors}")
    rec = random_rollouts(seeds, n + 1, "partial", distractors, start_spread)
    z = rec["obs"].shape[-1] - distractors  # the partial view's own observables
    view = rec["state"] if spec.view == "full" else rec["obs"][..., :z]
    shown = np.concatenate([view, rec["obs"][..., z : z + spec.distractors]], axis=-1)
    first = np.concatenate([np.ones((len(seeds), 1), bool), rec["terminal"][:, :-1]], axis=1)
    x = np.asarray(ag.replay_features(spec, stack_agents(agents), shown, rec["action"], first))
    return [
        {
            "x": x[i, :n],
            "action": rec["action"][i, :n],
            "reward": rec["reward"][i, :n],
            "terminal": rec["terminal"][i, :n],
            "x_next": x[i, 1 : n + 1],
            "obs": shown[i, :n],
            "state": rec["state"][i, :n],
            "first": first[i, :n],
        }
        for i in range(len(seeds))
    ]


def prior_digest(state: np.ndarray, action: np.ndarray, reward: np.ndarray, terminal: np.ndarray) -> str:
    """A short fingerprint of prior transitions (true states, actions, rewards, failures): conditions that
    got the same rows show the same digest in results.json."""
    h = hashlib.sha256()
    for part, dtype in ((state, np.float64), (action, np.int64), (reward, np.float64), (terminal, bool)):
        h.update(np.ascontiguousarray(np.asarray(part, dtype)).tobytes())
    return h.hexdigest()[:16]


def initial_rollouts(
    seeds: list[int],
    n: int,
    view: str = "partial",
    distractors: int = 0,
    start_spread: float = 0.0,
    initial: InitialData | None = None,
) -> dict:
    """``n`` steps per seed of the data a network first trains on (records as :func:`random_rollouts`;
    "random" is exactly that)."""
    initial = initial or InitialData()
    if initial.mode == "random":
        return random_rollouts(seeds, n, view, distractors, start_spread)
    plant = ag.AgentSpec(view, 0, False, distractors=distractors, start_spread=start_spread).plant
    keys = jnp.stack([trial_keys(s)["mpen_data"] for s in seeds])
    rec = ag.operator_rollouts(plant, keys, n, initial.mode, initial.persistence, initial.epsilon)
    return jax.tree.map(np.asarray, rec)


def as_transitions(rec: dict, i: int) -> Transitions:
    """Trial ``i`` of batched rollout records as Transitions (episodes end at failures)."""
    term = rec["terminal"][i]
    return Transitions(
        obs=rec["obs"][i].astype(np.float64),
        action=rec["action"][i].astype(np.int64),
        reward=rec["reward"][i].astype(np.float64),
        terminal=term,
        episode=np.r_[0, np.cumsum(term)[:-1]],
    )


def random_transitions(
    seeds: list[int], n: int, view: str = "partial", distractors: int = 0, start_spread: float = 0.0
) -> list[Transitions]:
    """``n`` transitions with uniformly random actions per seed (the MPEN's training data)."""
    rec = random_rollouts(seeds, n, view, distractors, start_spread)
    return [as_transitions(rec, i) for i in range(len(seeds))]
