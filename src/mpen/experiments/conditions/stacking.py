"""Stacking conditions: the last ``mpen.stack`` (default 4) observations and the actions before them as the
state, the naive approach the paper argues against (section 2).

- ``stack`` (baseline): the stacked normalized observations and actions projected onto their first
  ``state_dim`` (4) principal axes, fitted on the same random-action data the networks train on
  (``mpen.transitions`` per trial), then the MPEN condition's table stage (``table.*``, grid fitted on the
  data's states).
- ``stack-nfq``: the stacked observations and actions, unreduced, into fitted Q iteration.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from mpen.data.windows import Normalizer, Windows, make_windows
from mpen.envs import cartpole
from mpen.experiments import agent as ag
from mpen.experiments.conditions import prior as prior_
from mpen.experiments.conditions.base import RunContext
from mpen.experiments.protocol import (
    Hooks,
    Inputs,
    TrialResult,
    as_transitions,
    random_rollouts,
    raw_agents,
    run_online,
    seed_records,
)
from mpen.rl.table import fit_grid
from mpen.stages import nfq as nfq_stage
from mpen.stages import table as table_stage

if TYPE_CHECKING:
    from mpen.experiments.config import ExperimentConfig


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


def _stack_size(k: int) -> int:
    if k < 1:
        raise ValueError(f"mpen.stack must be at least 1, got {k}")
    return k


def run_stack(seeds: list[int], cfg: ExperimentConfig, ctx: RunContext) -> list[TrialResult]:
    """``stack``: PCA of the stacked inputs, fitted on each trial's random data, into the table."""
    protocol, table, mpen = cfg.protocol, cfg.table, cfg.mpen
    k, dims = _stack_size(mpen.stack), mpen.network.state_dim
    rec = random_rollouts(seeds, mpen.transitions, "partial", protocol.distractors, protocol.start_spread)
    data = [as_transitions(rec, i) for i in range(len(seeds))]
    agents, grids, prior = [], [], []
    for d in data:
        norm, mean, axes, states = stack_features(d, k, dims)
        grids.append(fit_grid(states, table.bins or 8, table))
        agents.append(
            {"mean": norm.mean, "std": norm.std, "mpen": {}, "stack_mean": mean, "stack_proj": axes}
        )
        prior.append(seed_records(d, states))
    spec = ag.AgentSpec("partial", k - 1, False, distractors=protocol.distractors, stack=k)
    seeded = mpen.table_seed or protocol.prior == "random"  # the projection's data are the shared rows
    results = run_online(
        spec,
        agents,
        seeds,
        protocol,
        table_stage.online(table, protocol.vote),
        Inputs(
            fixed_grids=grids,
            prior_data=prior if seeded else None,
            fqe=cfg.fqe,
            offline=mpen.transitions,  # the random data of the projection are plant transitions too
        ),
        Hooks(progress=ctx.point_cb),
    )
    kind = prior_.network_kind(cfg)
    rows = [{k: rec[k][i] for k in ("state", "action", "reward", "terminal")} for i in range(len(seeds))]
    return prior_.annotate(results, [prior_.entry(kind, r, seeded) for r in rows])


def run_stack_nfq(seeds: list[int], cfg: ExperimentConfig, ctx: RunContext) -> list[TrialResult]:
    """``stack-nfq``: the stacked inputs, unreduced (identity projection), into fitted Q iteration."""
    protocol = cfg.protocol
    k = _stack_size(cfg.mpen.stack)
    spec = ag.AgentSpec(
        "partial",
        k - 1,
        False,
        controller="q",
        distractors=protocol.distractors,
        stack=k,
        stack_valid=cfg.mpen.stack_valid,
    )
    width = k * (spec.obs_dim + spec.n_actions + int(spec.stack_valid))
    agents = [
        {**a, "stack_mean": np.zeros(width), "stack_proj": np.eye(width)}
        for a in raw_agents(spec.obs_dim, len(seeds))
    ]
    stage = nfq_stage.online(cfg.nfq, protocol.q_snapshots)
    return prior_.run_online_shared(spec, agents, seeds, cfg, ctx, stage)
