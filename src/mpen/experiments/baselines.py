"""The baselines the paper argues against (sections 2-3), as conditions of `mpen reproduce`.

- ``dcrnn``: the observation-predicting recurrent network (eq. 3; the dynamically consistent RNN of the
  paper's refs [2, 4]): the MPEN's past/future structure and state size, trained through the same vmapped
  code (:func:`mpen.models.training.train_mpens`) to predict all observables, distractors included
  (normalized), at the present and the future steps 0..F (``MPENConfig.target = "observation"``). Its state
  then goes through the MPEN condition's grid and policy iteration unchanged.
- ``stack``: the naive approach of section 2: the last ``mpen.stack`` (default 4) normalized observations
  and the actions before them, stacked, projected onto their first ``state_dim`` (4) principal axes fitted
  on the same random-action data the networks train on, then the same grid and policy iteration.

Both use the same data budget as the MPEN (``mpen.transitions`` random-action transitions per trial) and
the same table stage (``table.*``, grid fitted on the data's states as for the MPEN).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from pathlib import Path

import numpy as np

from mpen.data.windows import Normalizer, Windows, make_windows
from mpen.envs import cartpole
from mpen.experiments import agent as ag
from mpen.experiments.protocol import (
    ProtocolConfig,
    TableConfig,
    TrialResult,
    fit_grid,
    random_transitions,
    run_online,
)


def run_baseline(
    name: str,
    seeds: list[int],
    protocol: ProtocolConfig,
    table: TableConfig,
    mpen,
    progress: Callable[[str, dict], None] | None = None,
    cache_dir: Path | None = None,
    workers: int = 1,
) -> list[TrialResult]:
    """All trials of one baseline condition (``dcrnn`` or ``stack``)."""
    from mpen.experiments import conditions

    if name == "dcrnn":
        net = dataclasses.replace(mpen.network, target="observation")
        dc = dataclasses.replace(mpen, network=net)
        return conditions.run_condition("mpen", seeds, protocol, table, dc, progress, cache_dir, workers)
    if name == "stack":
        return run_stack(seeds, protocol, table, mpen, progress)
    raise ValueError(f"unknown baseline {name!r}; choose from {', '.join(conditions.BASELINES)}")


# ------------------------------------------------------------------------------------------------------
# stack: last k observations and actions, PCA


def stacked_inputs(w: Windows) -> np.ndarray:
    """Per window the flat vector the online agent stacks: normalized observations, then prior actions."""
    m = len(w)
    return np.concatenate([w.obs.reshape(m, -1), w.prev_action.reshape(m, -1)], axis=1).astype(np.float64)


def fit_pca(x: np.ndarray, dims: int) -> tuple[np.ndarray, np.ndarray]:
    """Mean (K,) and the first ``dims`` principal axes (K, dims), descending variance, sign fixed so that
    each axis' largest-magnitude component is positive."""
    mean = x.mean(0)
    xc = x - mean
    evals, evecs = np.linalg.eigh(xc.T @ xc / max(len(x) - 1, 1))
    axes = evecs[:, np.argsort(evals)[::-1][:dims]]
    pivot = np.argmax(np.abs(axes), axis=0)
    return mean, axes * np.sign(axes[pivot, np.arange(axes.shape[1])])[None, :]


def stack_features(data, k: int, dims: int) -> tuple[Normalizer, np.ndarray, np.ndarray, np.ndarray]:
    """Normalizer, PCA mean and axes, and the projected states of every row of ``data`` (Transitions)."""
    norm = Normalizer.fit(data.obs)
    w = make_windows(data, k - 1, 0, norm, cartpole.N_ACTIONS)
    x = stacked_inputs(w)
    mean, axes = fit_pca(x, dims)
    return norm, mean, axes, (x - mean) @ axes


def run_stack(seeds, protocol: ProtocolConfig, table: TableConfig, mpen, progress=None) -> list[TrialResult]:
    from mpen.experiments.conditions import seed_records

    k, dims = mpen.stack, mpen.network.state_dim
    if k < 1:
        raise ValueError(f"mpen.stack must be at least 1, got {k}")
    point_cb = (lambda done: progress("point", {"transitions": done})) if progress else None
    data = random_transitions(seeds, mpen.transitions, "partial", protocol.distractors)
    agents, grids, prior = [], [], []
    for d in data:
        norm, mean, axes, states = stack_features(d, k, dims)
        grids.append(fit_grid(states, "partial", table.bins or 8, table, use_mpen=True))
        agents.append(
            {"mean": norm.mean, "std": norm.std, "mpen": {}, "stack_mean": mean, "stack_proj": axes}
        )
        prior.append(seed_records(d, states))
    spec = ag.AgentSpec("partial", k - 1, False, distractors=protocol.distractors, stack=k)
    return run_online(
        spec,
        agents,
        seeds,
        protocol,
        table,
        fixed_grids=grids,
        prior_data=prior if mpen.table_seed else None,
        progress=point_cb,
    )
