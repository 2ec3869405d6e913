"""The table stage (the paper's): discretize the states, count a tabular model, run policy iteration.

Offline, :func:`plan` makes a deployable policy of a trained MPEN and a log; online, :class:`Online`
re-plans every trial's table on its records so far and :func:`act` looks the agent's action up."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import jax
import numpy as np

from mpen.data.io import Dataset
from mpen.deploy.controllers import TableController
from mpen.deploy.limits import MAX_TABLE_STATES
from mpen.deploy.policy import Policy, RecallNet
from mpen.models.checkpoint import MPENModel
from mpen.rl.discretize import Discretizer, bin_index
from mpen.rl.table import (
    TableConfig,
    fit_grid,
    grid_arrays,
    grid_dims,
    majority_policy,
    plan_table,
    same_grid,
)
from mpen.stages.common import (
    Steps,
    model_summary,
    n_actions,
    planning_actions,
    recalled_states,
    transition_records,
)
from mpen.stages.online import Builder, Grids, Setup, joined_rows, planning_rows

Settings = TableConfig
DEFAULT_BINS = 8  # per state dimension when TableConfig.bins is 0 (8**4 = 4,096 cells for a 4-D state)
MEMORY_HINT = "use fewer --bins"


def memory(
    model: MPENModel, n_rows: int, table: TableConfig, n_actions: int, observation: bool = False
) -> int:
    """Estimated bytes of the counted model and policy iteration: about ten float64 arrays per (cell,
    action) pair, and the records of every row (cells beyond the table limit are refused anyway)."""
    dims = min(grid_dims(table, model.config.state_dim), 64)  # beyond the limit either way
    cells = min((table.bins or DEFAULT_BINS) ** dims, MAX_TABLE_STATES + 1)
    return 8 * 10 * cells * n_actions + 8 * 8 * n_rows


def plan(
    model: MPENModel,
    data: Dataset,
    table: TableConfig,
    seed: int = 0,
    progress: Steps | None = None,
    action_set: np.ndarray | None = None,
) -> Policy:
    """Discretize the recalled states, estimate the tabular model, run policy iteration: a deployable Policy.

    The grid is fitted on ``data``'s recalled states (``table.method``: "fixed" means the robust uniform range
    for learned states, also "uniform", "sigma", "quantile"; ``bins`` 0 means 8 per dimension). Pairs tried
    fewer than ``min_count`` times count as certain failure, every other pair gets ``failure_prior``
    pseudo-counts of failure (see :func:`mpen.rl.tabular.estimate_model`). ``seed`` and ``progress`` are
    unused (no randomness; policy iteration takes milliseconds). Continuous-action models plan on a discrete
    ``action_set`` (default {-1, 0, 1}^A; :func:`mpen.stages.common.planning_actions`).
    """
    action, aset = planning_actions(model, data, action_set)
    bins = table.bins or DEFAULT_BINS
    dims = grid_dims(table, model.config.state_dim)  # table.components, or every dimension
    n_states = bins**dims
    if n_states > MAX_TABLE_STATES:
        raise ValueError(
            f"{bins} bins per dimension of a {dims}-D grid make {n_states:,} table states; use fewer bins "
            f"(at most {MAX_TABLE_STATES:,} states)"
        )
    states = recalled_states(model, data)
    grid = fit_grid(states, bins, table)
    records = transition_records(data.transitions, states, action)
    tab, pi = plan_table(records, grid, table, n_actions(model, aset))
    meta = {
        "table": dataclasses.asdict(table) | {"bins": bins},
        "transitions": len(records["x"]),
        "visited_cells": len(np.unique(grid.transform(states))),
        "known_pairs": int((tab.counts >= table.min_count).sum()),
        "cells": int(grid.n_states),
        "iterations": int(pi.iterations),
        "converged": bool(pi.converged),
        "data_file": Path(data.path).name if data.path else None,
        "model": model_summary(model),
    }
    return Policy(
        net=RecallNet.from_model(model),
        action_labels=None if aset is not None else list(model.action_labels),
        action_set=aset,
        obs_names=list(data.columns.obs),
        controller=TableController(**grid_arrays(grid), table=pi.policy.astype(np.int64), q=pi.q),
        meta=meta,
    )


def act(agent: dict, x: jax.Array) -> jax.Array:
    """The online agent's action for features x: its policy table at x's cell of its grid."""
    return agent["policy"][bin_index(x, agent["edges"], agent["center"], agent["rotation"])]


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


def online(table: TableConfig, vote: int = 1) -> Builder:
    """The table stage of ``run_online`` with these settings (``vote``: ``protocol.vote``)."""
    return lambda setup: Online(setup, table, vote)


class Online(Grids):
    """Online, policy iteration on a grid of the features (the paper's stage): per trial a grid fitted to
    the planning rows (kept fixed where the condition fixed it, refitted per ``table.refit``; on raw
    features with ``table.method`` "fixed", the task's ranges), its policy table, and with ``vote`` k > 1
    the majority of the last k tables."""

    controller = "table"

    def __init__(self, setup: Setup, table: TableConfig, vote: int):
        task_ranges = setup.fixed_grids is None and setup.ranges is not None and table.method == "fixed"
        grid_k = setup.dims if task_ranges else grid_dims(table, setup.dims)  # the cells the table counts
        bins = table.bins or setup.default_bins
        super().__init__(**setup.grid(bins, grid_k, bins**grid_k))
        self.table, self.bins, self.n_actions, self.ranges = table, bins, setup.n_actions, setup.ranges
        self.gamma = table.gamma
        self.fixed = setup.fixed_grids is not None
        self.voter = Voter(len(self.grids), vote, setup.n_actions)

    def replan(self, done: int, point: int, data: list[dict]) -> None:
        for i in range(len(data)):
            d = planning_rows(joined_rows(data[i]))
            if not self.fixed and (self.grids[i] is None or self.table.refit):
                self.grids[i] = fit_grid(d["x"], self.bins, self.table, self.ranges)
            planned = plan_table(d, self.grids[i], self.table, self.n_actions)[1].policy
            self.policies[i] = self.voter.add(i, planned, self.grids[i])

    def refreshed(self, done: int, grids) -> None:
        super().refreshed(done, grids)
        self.voter.clear()  # the features changed meaning: earlier tables are not comparable
