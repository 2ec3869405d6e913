"""The experiment's conditions: what the table agent sees and how its features are made.

- ``full``: the true 4-D state, 8 bins per dimension (4,096 states);
- ``observed``: the raw partial observation (x, x_dot, angle), 16 bins per dimension (4,096 states);
- ``mpen``: the 4-D MPEN state recalled online from the partial observation, 8 bins per dimension, the
  network trained per trial on ``mpen_transitions`` random-action transitions (the paper's 25,000).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from mpen.data.windows import Normalizer, make_windows
from mpen.envs import cartpole
from mpen.experiments import agent as ag
from mpen.experiments.protocol import (
    ProtocolConfig,
    TableConfig,
    TrialResult,
    random_transitions,
    run_online,
)
from mpen.models.mpen import MPENConfig
from mpen.models.recall import encode_windows
from mpen.models.training import TrainConfig, train_mpens
from mpen.rl.discretize import Discretizer

CONDITIONS = ("full", "observed", "mpen")


@dataclass(frozen=True)
class MPENSettings:
    """How the MPEN condition builds its state estimator."""

    transitions: int = 25_000  # random-action transitions per trial for training the network
    network: MPENConfig = field(default_factory=lambda: MPENConfig(obs_dim=3, action_dim=3))
    training: TrainConfig = field(default_factory=TrainConfig)
    table_seed: bool = False  # also put the network's training transitions into the table (option)


def raw_agents(z: int, t: int) -> list[dict]:
    return [{"mean": np.zeros(z), "std": np.ones(z), "mpen": {}} for _ in range(t)]


def train_condition_mpens(seeds: list[int], mpen: MPENSettings, progress: Callable | None = None):
    """Per trial: random data, windows and a trained network (all trials as one vmapped program)."""
    data = random_transitions(seeds, mpen.transitions, "partial")
    norms = [Normalizer.fit(d.obs) for d in data]
    cfg = mpen.network
    windows = [
        make_windows(d, cfg.past, cfg.future, n, cartpole.N_ACTIONS) for d, n in zip(data, norms, strict=True)
    ]
    results = train_mpens(windows, cfg, mpen.training, seeds, progress)
    return data, norms, windows, results


def run_condition(
    name: str,
    seeds: list[int],
    protocol: ProtocolConfig,
    table: TableConfig,
    mpen: MPENSettings,
    progress: Callable[[str, dict], None] | None = None,
) -> list[TrialResult]:
    """All trials of one condition. ``progress(stage, info)`` reports training epochs and curve points."""
    t = len(seeds)
    point_cb = (lambda done: progress("point", {"transitions": done})) if progress else None
    if name == "full":
        return run_online(
            ag.AgentSpec("full", 0, False), raw_agents(4, t), seeds, protocol, table, progress=point_cb
        )
    if name == "observed":
        return run_online(
            ag.AgentSpec("partial", 0, False), raw_agents(3, t), seeds, protocol, table, progress=point_cb
        )
    if name != "mpen":
        raise ValueError(f"unknown condition {name!r}; choose from {', '.join(CONDITIONS)}")

    epoch_cb = (
        (lambda e, best, active: progress("epoch", {"epoch": e, "best": best, "active": active}))
        if progress
        else None
    )
    data, norms, windows, trained = train_condition_mpens(seeds, mpen, epoch_cb)
    cfg = mpen.network
    agents, grids, prior = [], [], []
    for d, n, w, r in zip(data, norms, windows, trained, strict=True):
        states = encode_windows(r.params, w.obs, w.prev_action, w.valid)
        bins = table.bins or 8
        method = "uniform" if table.method == "fixed" else table.method
        grids.append(Discretizer.fit(states, bins=bins, method=method, clip=table.clip, rotate=table.rotate))
        agents.append({"mean": n.mean, "std": n.std, "mpen": r.params})
        if mpen.table_seed:
            nxt = np.r_[states[1:], states[-1:]]
            prior.append(
                {
                    "x": states,
                    "action": d.action,
                    "reward": d.reward,
                    "terminal": d.terminal,
                    "x_next": nxt,
                    "obs": d.obs,
                    "state": np.zeros((d.n, 4)),
                }
            )
    spec = ag.AgentSpec("partial", cfg.past, True)
    results = run_online(
        spec,
        agents,
        seeds,
        protocol,
        table,
        fixed_grids=grids,
        prior_data=prior if mpen.table_seed else None,
        progress=point_cb,
    )
    for res, r in zip(results, trained, strict=True):
        res.extra["mpen"] = {
            "best_epoch": r.best_epoch,
            "val_loss": r.val_loss[r.best_epoch],
            "epochs": len(r.val_loss),
        }
    return results
