"""The MPEN conditions: a network trained per trial on random-action data to predict the rewards, recalled
online from the partial observation, its state into the table (``mpen``, the paper's Fig. 2: 8 bins per
dimension, grid fitted on the network's training states) or into fitted Q iteration (``mpen-nfq``).

Also the pieces the other network conditions share: the ``mpen.*`` settings (:class:`MPENSettings`), the
per-trial training with its cache of trained networks (:func:`train_condition_mpens`) and the online path
from a trained state to a policy (:func:`run_on_state`, which the observation-predicting ``dcrnn`` reuses),
with the closed loop (retraining during the run, :mod:`mpen.experiments.closed_loop`) and the state
diagnostics of every run.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from collections.abc import Callable
from dataclasses import asdict
from functools import partial
from pathlib import Path
from typing import TYPE_CHECKING, NamedTuple

import numpy as np

from mpen.data.transitions import Transitions
from mpen.data.windows import Normalizer, Windows
from mpen.envs import cartpole
from mpen.experiments import agent as ag
from mpen.experiments.closed_loop import Retrainer, StateLog, online_transitions
from mpen.experiments.conditions import prior as prior_
from mpen.experiments.conditions.base import RunContext
from mpen.experiments.conditions.floor import FORCES
from mpen.experiments.protocol import (
    Hooks,
    Inputs,
    ProtocolConfig,
    TrialResult,
    as_transitions,
    initial_rollouts,
    next_states,
    run_online,
    seed_records,
)
from mpen.experiments.settings import MPENSettings
from mpen.models import training as training_code
from mpen.models.checkpoint import MPENModel, load_model, save_model
from mpen.models.mpen import MPENConfig, windows_for
from mpen.models.recall import encode_windows
from mpen.models.training import TrainResult, train_mpens
from mpen.rl.table import TableConfig, fit_grid
from mpen.stages import lqr as lqr_stage
from mpen.stages import nfq as nfq_stage
from mpen.stages import table as table_stage

if TYPE_CHECKING:
    from mpen.experiments.config import ExperimentConfig
    from mpen.stages.online import Builder


def with_plant_inputs(mpen: MPENSettings, protocol: ProtocolConfig) -> MPENSettings:
    """The network settings for the plant: obs_dim = the partial view (3) plus the distractors."""
    z = len(cartpole.PARTIAL_INDICES) + protocol.distractors
    if mpen.network.obs_dim == z:
        return mpen
    return dataclasses.replace(mpen, network=dataclasses.replace(mpen.network, obs_dim=z))


def network_key(mpen: MPENSettings, seed: int, distractors: int = 0, start_spread: float = 0.0) -> str:
    """A name for the network one trial trains: equal training code, settings and seed give the same
    network. The key holds the training code's version (``TRAINING_VERSION``) and what changes the first
    network; settings that came later count only away from their defaults."""
    settings = {
        "training_version": training_code.TRAINING_VERSION,
        "transitions": mpen.transitions,
        "network": mpen.network.to_dict(),  # asdict less later fields at their defaults: old keys stay
        "training": mpen.training.to_dict(),  # likewise
    }
    if distractors:
        settings["distractors"] = distractors
    if start_spread:
        settings["start_spread"] = start_spread
    if mpen.initial != "random":
        settings["initial"] = asdict(mpen.initial_data)
    digest = hashlib.sha256(json.dumps(settings, sort_keys=True).encode()).hexdigest()[:16]
    return f"{digest}-seed{seed}"


class TrainedNetworks(NamedTuple):
    """Per trial: the network's first data, normalization, windows, training result, and the true states
    behind the first data (for the diagnostics)."""

    data: list[Transitions]
    norms: list[Normalizer]
    windows: list[Windows]
    trained: list[TrainResult]
    states: list[np.ndarray]


def train_condition_mpens(
    seeds: list[int],
    mpen: MPENSettings,
    progress: Callable | None = None,
    cache_dir: Path | None = None,
    workers: int = 1,
    distractors: int = 0,
    start_spread: float = 0.0,
) -> TrainedNetworks:
    """Per trial: the first data (``mpen.initial``), windows and a trained network (all trials as one
    vmapped program).

    With ``cache_dir``, networks trained before with the same settings and seed are loaded from there (model
    directories, no pickle) and only the missing ones are trained and stored. ``distractors``: the plant's
    irrelevant observables (``mpen.network.obs_dim`` must be 3 + distractors); ``start_spread``: the plant's
    start spread (``protocol.start_spread``).
    """
    rec = initial_rollouts(seeds, mpen.transitions, "partial", distractors, start_spread, mpen.initial_data)
    data = [as_transitions(rec, i) for i in range(len(seeds))]
    states = [np.asarray(rec["state"][i], np.float64) for i in range(len(seeds))]
    norms = [Normalizer.fit(d.obs) for d in data]
    cfg = mpen.network
    windows = [windows_for(cfg, d, n, cartpole.N_ACTIONS) for d, n in zip(data, norms, strict=True)]
    results: list[TrainResult | None] = [None] * len(seeds)
    key = partial(network_key, mpen, distractors=distractors, start_spread=start_spread)
    if cache_dir is not None:
        for i, s in enumerate(seeds):
            path = Path(cache_dir) / key(s)
            if path.exists():
                m = load_model(path)
                results[i] = TrainResult(
                    m.params, m.meta["train_loss"], m.meta["val_loss"], m.meta["best_epoch"]
                )
    todo = [i for i, r in enumerate(results) if r is None]
    if todo:
        trained = train_mpens(
            [windows[i] for i in todo],
            cfg,
            mpen.training,
            [seeds[i] for i in todo],
            progress,
            workers=workers,
        )
        for i, r in zip(todo, trained, strict=True):
            results[i] = r
            if cache_dir is not None:
                meta = {
                    "train_loss": r.train_loss,
                    "val_loss": r.val_loss,
                    "best_epoch": r.best_epoch,
                    "training": mpen.training.to_dict(),
                    "training_version": training_code.TRAINING_VERSION,
                    "seed": seeds[i],
                }
                model = MPENModel(cfg, r.params, norms[i], list(range(cartpole.N_ACTIONS)), meta=meta)
                save_model(Path(cache_dir) / key(seeds[i]), model)
    return TrainedNetworks(data, norms, windows, results, states)  # type: ignore[arg-type]


def first_states(nets: TrainedNetworks, log: StateLog | None = None) -> list[np.ndarray]:
    """Every trial's states of its first data; with ``log``, their diagnostics at 0 online transitions."""
    out = []
    parts = zip(nets.data, nets.windows, nets.trained, nets.states, strict=True)
    for i, (d, w, r, truth) in enumerate(parts):
        states = encode_windows(r.params, w.obs, w.prev_action, w.valid)
        if log is not None:
            log.record(i, 0, states, truth, d.position == 0, r.params, w)
        out.append(states)
    return out


def run_on_state(
    seeds: list[int], cfg: ExperimentConfig, ctx: RunContext, mpen: MPENSettings, controller: str
) -> list[TrialResult]:
    """A trained network's state into the online protocol: ``controller`` "table" (grid and policy
    iteration; ``mpen.grid``), "q" (fitted Q iteration on the continuous state; with
    ``mpen.features=state+obs`` also the current observation) or "linear" (an affine model of the state and
    its LQR, :mod:`mpen.stages.lqr`), with the closed loop when a retraining
    schedule is set (:meth:`MPENSettings.schedule`) and the state diagnostics of :class:`StateLog`. ``mpen``
    may differ from ``cfg.mpen`` (the observation-predicting conditions change the network's target)."""
    protocol, table = cfg.protocol, cfg.table
    mpen = with_plant_inputs(mpen, protocol)
    epoch_cb = ctx.epoch_cb
    nets = train_condition_mpens(
        seeds, mpen, epoch_cb, ctx.cache_dir, ctx.workers, protocol.distractors, protocol.start_spread
    )
    data, norms, trained = nets.data, nets.norms, nets.trained
    cfg_net = mpen.network
    with_obs = controller == "q" and mpen.features == "state+obs"  # the table conditions use the state
    schedule = mpen.schedule(protocol)
    seeded = mpen.seeds_records(controller)
    log = StateLog(len(seeds), mpen.diagnose_rows, mpen.transitions, cfg_net.target == "reward")
    agents, grids, prior = [], [], []
    for d, n, r, states in zip(data, norms, trained, first_states(nets, log), strict=True):
        grids.append(fit_grid(states, table.bins or 8, table))
        agents.append({"mean": n.mean, "std": n.std, "mpen": r.params})
        if with_obs:
            states = np.concatenate([states, d.obs.astype(states.dtype)], axis=1)
        if seeded:
            prior.append(seed_records(d, states))
    spec = ag.AgentSpec(
        "partial",
        cfg_net.past,
        True,
        controller=controller,
        distractors=protocol.distractors,
        with_obs=with_obs,
        input_clip=cfg_net.input_clip,
    )
    n_prior = mpen.transitions if seeded else 0  # seeded: the records begin with the network's data
    retrainer = refresh = None
    if schedule:
        retrainer = Retrainer(
            cfg_net,
            mpen.training,
            mpen.retrain_epochs,
            list(seeds),
            data,
            norms,
            [r.params for r in trained],
            mpen.transitions + protocol.budget,
            epoch_cb,
            ctx.workers,
        )
        refresh = make_retrainer(mpen, retrainer, table, log, with_obs, seeded=seeded)
    params = retrainer or [r.params for r in trained]
    results = run_online(
        spec,
        agents,
        seeds,
        protocol,
        _stage(controller, cfg, mpen),
        Inputs(
            fixed_grids=grids if mpen.grid == "training" else None,
            prior_data=prior if seeded else None,
            fqe=cfg.fqe,
            offline=mpen.transitions,
        ),
        Hooks(
            progress=ctx.point_cb,
            refresh=refresh,
            refresh_at=schedule,
            finish=final_diagnostics(cfg_net, nets.norms, log, n_prior, params),
        ),
    )
    results = with_training_info(results, trained, log, retrainer)
    return prior_.annotate(results, prior_entries(nets, cfg, seeded))


def _stage(controller: str, cfg: ExperimentConfig, mpen: MPENSettings) -> Builder:
    """The RL stage of a network condition whose agent acts by ``controller`` (:mod:`mpen.stages`)."""
    if controller == "q":
        return nfq_stage.online(cfg.nfq, cfg.protocol.q_snapshots, reset_q=mpen.retrain_q == "reset")
    if controller == "linear":
        return lqr_stage.online(cfg.lqr, FORCES, latent=True)
    return table_stage.online(cfg.table, cfg.protocol.vote)


def prior_entries(nets: TrainedNetworks, cfg: ExperimentConfig, planner: bool) -> list[dict]:
    """Per trial the ``prior`` entry of a network condition: its network's first data (:mod:`.prior`)."""
    kind = prior_.network_kind(cfg)
    return [
        prior_.entry(
            kind, {"state": s, "action": d.action, "reward": d.reward, "terminal": d.terminal}, planner
        )
        for d, s in zip(nets.data, nets.states, strict=True)
    ]


def with_training_info(
    results: list[TrialResult],
    trained: list[TrainResult],
    log: StateLog | None = None,
    retrainer: Retrainer | None = None,
) -> list[TrialResult]:
    """Per trial under "mpen": the first training's best epoch, validation loss and epochs; the state
    diagnostics; with the closed loop, every retraining."""
    for i, (res, r) in enumerate(zip(results, trained, strict=True)):
        res.extra["mpen"] = {
            "best_epoch": r.best_epoch,
            "val_loss": r.val_loss[r.best_epoch],
            "epochs": len(r.val_loss),
        }
        if log is not None:
            res.extra["mpen"] |= log.entries(i)
        if retrainer is not None:
            res.extra["mpen"]["retraining"] = retrainer.log[i]
    return results


def make_retrainer(
    mpen: MPENSettings,
    retrainer: Retrainer,
    table: TableConfig,
    log: StateLog | None = None,
    with_obs: bool = False,
    *,
    seeded: bool,
):
    """The refresh hook of the online protocol: retrain every trial's MPEN on its first data plus all the
    transitions the agent collected (warm start), then re-encode every record (``with_obs``: the features are
    the state followed by the raw observation), refit the grids on the re-encoded states of the records (the
    states the agent visited) and record the state diagnostics on the agent's most recent data. ``seeded``:
    the records begin with the network's training transitions (:meth:`MPENSettings.seeds_records`)."""
    cfg = mpen.network
    n_prior = mpen.transitions if seeded else 0  # seeded: the records begin with the network's data

    def refresh(done: int, records: list[dict]):
        own = online_transitions(records)
        windows = retrainer.retrain(own, done, with_first=not seeded)
        agents, grids, out = [], [], []
        for i, (o, n, params) in enumerate(zip(own, retrainer.norms, retrainer.params, strict=True)):
            w = windows_for(cfg, o, n, cartpole.N_ACTIONS, future=0, target="reward")  # recall only
            x = encode_windows(params, w.obs, w.prev_action, w.valid)
            grids.append(fit_grid(x, table.bins or 8, table))
            agents.append({"mean": n.mean, "std": n.std, "mpen": params})
            feats = np.concatenate([x, o.obs.astype(x.dtype)], axis=1) if with_obs else x
            out.append({**records[i], "x": feats, "x_next": next_states(feats)})
            if log is not None:  # the agent's own rows are the last rows of the records and the windows
                rec, tw = records[i], windows[i]
                mine = tw.take(np.arange(len(tw) - (len(x) - n_prior), len(tw)))
                log.record(i, done, x[n_prior:], rec["state"][n_prior:], rec["first"][n_prior:], params, mine)
        return agents, grids, out

    return refresh


def final_diagnostics(
    cfg: MPENConfig, norms: list[Normalizer], log: StateLog, n_prior: int, params: Retrainer | list[dict]
) -> Callable[[int, list[dict]], None]:
    """The protocol's finish hook: the state diagnostics on the agent's last data with the networks it ends
    with (``params``: fixed ones, or the retrainer's latest), unless a retraining at the budget recorded
    them already."""

    def finish(done: int, records: list[dict]) -> None:
        if not log.rows:
            return
        current = params.params if isinstance(params, Retrainer) else params
        own = online_transitions(records, n_prior)
        for i, (o, n, p) in enumerate(zip(own, norms, current, strict=True)):
            if log.last_transitions(i) == done:
                continue
            keep = max(0, o.n - log.rows)
            tail = o.select_episodes(np.unique(o.episode[keep:]))  # whole episodes: windows see their past
            lo = n_prior + o.n - tail.n
            w = windows_for(cfg, tail, n, cartpole.N_ACTIONS)
            rec = records[i]
            states = np.asarray(rec["x"][lo:, : cfg.state_dim])  # the features begin with the state
            log.record(i, done, states, rec["state"][lo:], tail.position == 0, p, w)

    return finish


def run_mpen(seeds: list[int], cfg: ExperimentConfig, ctx: RunContext) -> list[TrialResult]:
    return run_on_state(seeds, cfg, ctx, cfg.mpen, "table")


def run_mpen_nfq(seeds: list[int], cfg: ExperimentConfig, ctx: RunContext) -> list[TrialResult]:
    return run_on_state(seeds, cfg, ctx, cfg.mpen, "q")


def run_mpen_lqr(seeds: list[int], cfg: ExperimentConfig, ctx: RunContext) -> list[TrialResult]:
    return run_on_state(seeds, cfg, ctx, cfg.mpen, "linear")
