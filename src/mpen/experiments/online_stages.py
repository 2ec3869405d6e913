"""The RL stages of the online protocol (:func:`mpen.experiments.protocol.run_online`): how each condition's
controller is re-planned on all transitions so far, and the arrays it hands the batched agent.

Every stage has one interface, so that the protocol's loop is the same for all of them:

- ``arrays(i)``: trial ``i``'s controller arrays for the agent (a grid and its policy table, and what the
  stage's controller reads beside them);
- ``batched()``: arrays that are stacked over trials already (the Q networks);
- ``replan(done, point, data)``: a new controller from every trial's records so far (``done`` transitions;
  ``point`` counts the re-plans);
- ``refreshed(done, grids)``: the features were retrained (their meaning changed); ``grids`` are the new
  per-trial grids of a condition whose grid is fixed (else None).

Stages: :class:`TableStage` (policy iteration on a grid, the paper's), :class:`QStage` (neural fitted Q
iteration on the continuous features) and :class:`PlannerStage` (any other controller, planned by a
condition's function, e.g. the linear regulator of mpen-lqr).
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from mpen.envs.cartpole import TASK_RANGES
from mpen.experiments import agent as ag
from mpen.rl import nfq as nfq_
from mpen.rl.discretize import Discretizer
from mpen.rl.table import TableConfig, fit_grid, grid_arrays, majority_policy, plan_table, same_grid

REFRESH_STREAM = 0x2E5E7  # fold_in data of the fresh Q networks' keys after a refresh (+ transitions)


def joined_rows(records: dict[str, list]) -> dict:
    """A trial's records, kept as lists of blocks, joined into one array per key."""
    return {k: np.concatenate(v) for k, v in records.items()}


def planning_rows(records: dict) -> dict:
    """The records a planner learns from: all but the rows after which an exploration episode was cut off
    (``protocol.explore_cap``), whose next state is not known."""
    cut = records.get("truncated")
    if cut is None or not cut.any():
        return records
    keep = ~np.asarray(cut, bool)
    return {k: np.asarray(v)[keep] for k, v in records.items()}


class Voter:
    """``protocol.vote``: per trial the last ``k`` policy tables planned on one grid, and their majority
    (:func:`mpen.rl.table.majority_policy`); a new grid starts the history afresh."""

    def __init__(self, trials: int, k: int, n_actions: int):
        self.k, self.n_actions = k, n_actions
        self.history: list[list[np.ndarray]] = [[] for _ in range(trials)]
        self.grids: list[Discretizer | None] = [None] * trials

    def clear(self) -> None:
        self.history = [[] for _ in self.history]

    def add(self, i: int, policy: np.ndarray, grid: Discretizer) -> np.ndarray:
        """Record trial ``i``'s new plan on ``grid``; returns the policy it acts on."""
        if self.k == 1:
            return policy
        if not same_grid(self.grids[i], grid):
            self.history[i] = []
        self.grids[i] = grid
        self.history[i] = [*self.history[i], policy][-self.k :]
        return majority_policy(self.history[i], self.n_actions)


class _Grids:
    """What every stage hands the agent: per trial a grid (a placeholder until one is fitted; the table
    controller alone reads it) and a policy table of ``n_states`` cells (one cell where no table is used)."""

    def __init__(self, trials: int, fixed_grids, bins: int, grid_k: int, dims: int, n_states: int):
        self.grids = list(fixed_grids) if fixed_grids is not None else [None] * trials
        self.placeholder = Discretizer(  # before the first plan (never used: the first steps are random)
            Discretizer.from_ranges(-np.ones(grid_k), np.ones(grid_k), bins).edges,
            rotation=np.eye(dims)[:, :grid_k],
        )
        self.policies = [np.zeros(n_states, np.int64) for _ in range(trials)]

    def arrays(self, i: int) -> dict:
        grid = self.grids[i] if self.grids[i] is not None else self.placeholder
        return {**grid_arrays(grid), "policy": self.policies[i].astype(np.int32)}

    def batched(self) -> dict:
        return {}

    def refreshed(self, done: int, grids) -> None:
        self.grids = list(grids)


class TableStage(_Grids):
    """Policy iteration on a grid of the features (the paper's stage): per trial a grid fitted to the
    planning rows (kept fixed where the condition fixed it, refitted per ``table.refit``), its policy table,
    and with ``protocol.vote`` k > 1 the majority of the last k tables."""

    def __init__(self, spec: ag.AgentSpec, table: TableConfig, vote: int, fixed_grids, bins: int, **grid):
        super().__init__(fixed_grids=fixed_grids, bins=bins, **grid)
        self.spec, self.table, self.bins = spec, table, bins
        self.fixed = fixed_grids is not None
        self.voter = Voter(len(self.grids), vote, spec.n_actions)

    def replan(self, done: int, point: int, data: list[dict]) -> None:
        for i in range(len(data)):
            d = planning_rows(joined_rows(data[i]))
            if not self.fixed and (self.grids[i] is None or self.table.refit):
                ranges = None if self.spec.use_mpen else TASK_RANGES[self.spec.view]
                self.grids[i] = fit_grid(d["x"], self.bins, self.table, ranges)
            planned = plan_table(d, self.grids[i], self.table, self.spec.n_actions)[1].policy
            self.policies[i] = self.voter.add(i, planned, self.grids[i])

    def refreshed(self, done: int, grids) -> None:
        super().refreshed(done, grids)
        self.voter.clear()  # the features changed meaning: earlier tables are not comparable


class QStage(_Grids):
    """Neural fitted Q iteration on the continuous features: every re-plan a warm-started fit of each
    trial's Q networks on all planning rows; with ``q_snapshots`` k > 1 the agent acts on the ensemble
    members of the last k fits together. After a refresh with ``reset_q`` the networks start afresh."""

    def __init__(
        self,
        spec: ag.AgentSpec,
        nfq: nfq_.NFQConfig,
        q_keys: jax.Array,
        q_snapshots: int,
        reset_q: bool,
        capacity: int,
        **grid,
    ):
        super().__init__(**grid)
        self.spec, self.nfq, self.q_keys = spec, nfq, q_keys
        self.snapshots, self.reset_q, self.capacity = q_snapshots, reset_q, capacity
        self.dims = grid["dims"]
        self.params = nfq_.init_batch(q_keys, self.dims, spec.n_actions, nfq)
        self.fits: list[dict] = []  # the layers of the last q_snapshots fits (q_snapshots > 1)

    def batched(self) -> dict:
        return {"q": self.acting_q()}

    def acting_q(self) -> dict:
        """The Q networks the policy acts on: the newest fit, or its members beside the fits' before it
        (always ``q_snapshots`` fits' worth: until there are that many, the oldest counts for the missing
        ones, which leaves the members' mean and standard deviation as they are)."""
        if self.snapshots == 1:
            return self.params
        if self.params["layers"]["l0"]["w"].ndim != 4:
            raise ValueError("protocol.q_snapshots > 1 needs an ensemble (nfq.ensemble > 1)")
        held = self.fits or [self.params["layers"]]
        held = [held[0]] * (self.snapshots - len(held)) + held
        layers = jax.tree.map(lambda *ws: jnp.concatenate(ws, axis=1), *held)
        return {**self.params, "layers": layers}

    def replan(self, done: int, point: int, data: list[dict]) -> None:
        joined = [planning_rows(joined_rows(d)) for d in data]
        fit_keys = jax.vmap(jax.random.fold_in, in_axes=(0, None))(self.q_keys, point)
        self.params = nfq_.fit_q(self.nfq, self.params, joined, fit_keys, capacity=self.capacity)
        if self.snapshots > 1:
            self.fits[:] = [*self.fits, self.params["layers"]][-self.snapshots :]

    def refreshed(self, done: int, grids) -> None:
        super().refreshed(done, grids)
        if self.reset_q:  # the state changed meaning: fresh Q networks, their scaling refitted
            fresh = jax.vmap(jax.random.fold_in, in_axes=(0, None))(self.q_keys, REFRESH_STREAM + done)
            self.params = nfq_.init_batch(fresh, self.dims, self.spec.n_actions, self.nfq)
            self.fits.clear()


class PlannerStage(_Grids):
    """A controller that is neither the table nor Q networks (``spec.controller``, e.g. "linear"): every
    re-plan calls the condition's ``planner(done, rows)`` with every trial's planning rows; the arrays it
    returns per trial replace those of the same name in the trial's agent."""

    def __init__(self, planner: Callable[[int, list[dict]], list[dict]], **grid):
        super().__init__(**grid)
        self.planner = planner
        self.controls: list[dict] = [{} for _ in self.grids]

    def arrays(self, i: int) -> dict:
        return super().arrays(i) | self.controls[i]

    def replan(self, done: int, point: int, data: list[dict]) -> None:
        self.controls = self.planner(done, [planning_rows(joined_rows(d)) for d in data])


class RoundsStage:
    """The stage of the rounds conditions (``mpen-rcnn``, ``mpen-mpc``): the controller's arrays, batched
    over trials, rebuilt at every point by ``build(point)`` from the condition's current networks (nothing
    per trial beside them, no grid)."""

    def __init__(self, build: Callable[[int], dict]):
        self.build = build
        self.current: dict = {}

    def arrays(self, i: int) -> dict:
        return {}

    def batched(self) -> dict:
        return self.current

    def replan(self, done: int, point: int, data: list[dict]) -> None:
        self.current = self.build(point)

    def refreshed(self, done: int, grids) -> None:
        """Nothing to do: ``build`` reads the retrained networks."""
