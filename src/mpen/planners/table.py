"""The table planner: discretize the recalled states, count a tabular model, run policy iteration."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from mpen.data.io import Dataset
from mpen.deploy.controllers import TableController
from mpen.deploy.limits import MAX_TABLE_STATES
from mpen.deploy.policy import Policy, RecallNet
from mpen.models.checkpoint import MPENModel
from mpen.planners.common import (
    Steps,
    model_summary,
    n_actions,
    planning_actions,
    recalled_states,
    transition_records,
)
from mpen.rl.table import TableConfig, fit_grid, grid_arrays, grid_dims, plan_table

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
    ``action_set`` (default {-1, 0, 1}^A; :func:`mpen.planners.common.planning_actions`).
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
