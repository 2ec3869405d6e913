"""Control through each trial's frozen MPEN, no table: ``mpen-rcnn`` (a policy network trained on the future
network's predicted rewards, see :mod:`mpen.models.rcnn`) and ``mpen-mpc`` (model-predictive control: at every
step the first action of the candidate plan whose rewards the MPEN forecasts best, see
:mod:`mpen.models.planning`; nothing is trained beyond the MPEN).

Per trial: the MPEN's random-action transitions, the trained MPEN (shared with the ``mpen`` condition and its
cache), then the controller, evaluated greedily with online recall. Optionally ``rounds`` of closed-loop data:
collect ``round_transitions`` epsilon-greedy transitions with the current controller, retrain the MPEN on all
data so far (warm start), rebuild the controller, evaluate again. Every evaluation is one curve point at the
total number of plant transitions used so far (random data included).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from mpen.envs.cartpole import N_ACTIONS
from mpen.experiments import agent as ag
from mpen.experiments.closed_loop import Retrainer, StateLog, online_transitions
from mpen.experiments.conditions import prior as prior_
from mpen.experiments.conditions.base import RunContext
from mpen.experiments.conditions.mpen_state import (
    TrainedNetworks,
    first_states,
    prior_entries,
    train_condition_mpens,
    with_plant_inputs,
    with_training_info,
)
from mpen.experiments.protocol import Hooks, Inputs, ProtocolConfig, TrialResult, run_online, stack_agents
from mpen.experiments.settings import MPCSettings, RCNNSettings, Rounds
from mpen.models.rcnn import train_policies
from mpen.models.recall import encode_windows
from mpen.stages.online import RoundsStage

if TYPE_CHECKING:
    from mpen.experiments.config import ExperimentConfig


@dataclass(frozen=True)
class Control:
    """A controller of the rounds loop (:func:`run_rounds`): its :class:`AgentSpec` controller name, the key
    of its record in a trial's results (with ``info`` added), and ``build(params, windows, stacked, rnd)``:
    round ``rnd``'s entries of the agent dict from the trials' MPEN params, their training windows and the
    params stacked over trials."""

    controller: str
    key: str
    build: Callable[[list, list, dict, int], dict]
    info: dict = field(default_factory=dict)


def _start_states(params_list, windows, n: int, seeds: list[int]) -> np.ndarray:
    """Per trial ``n`` recalled states from its training windows (equal shapes for the vmapped training)."""
    out = []
    for p, w, s in zip(params_list, windows, seeds, strict=True):
        states = encode_windows(p, w.obs, w.prev_action, w.valid)
        rows = np.random.default_rng(s + 31).choice(len(states), n, replace=len(states) < n)
        out.append(states[rows])
    return np.stack(out)


def rcnn_control(seeds: list[int], mpen, rcnn: RCNNSettings) -> Control:
    """``mpen-rcnn``'s controller: per round a policy network per trial, trained through its MPEN."""

    def policies(params: list, windows: list, stacked: dict, rnd: int) -> dict:
        keyed = [s + 1_000 * rnd for s in seeds]
        starts = _start_states(params, windows, rcnn.start_states, keyed)
        return {"pi": train_policies(stacked, starts, rcnn.control, keyed, N_ACTIONS, mpen.network.future)}

    return Control("network", "rcnn", policies)


def mpc_control(seeds: list[int], mpen, mpc: MPCSettings) -> Control:
    """``mpen-mpc``'s controller: the plans of ``mpc`` scored through each trial's (re)trained MPEN (nothing
    else is trained)."""
    arrays = mpc.agent_arrays(mpen.network.future)
    plans = arrays["plans"]
    shared = stack_agents([arrays] * len(seeds))
    info = {"plans": len(plans), "horizon": int(plans.shape[1]), "candidates": mpc.candidates}
    return Control("mpc", "mpc", lambda *_: dict(shared), info)


# size: the rounds conditions' setup for run_online (the retraining, the controller's rebuild and the state
# diagnostics as the loop's refresh and stage), kept together because they share the trials' networks
def run_rounds(
    seeds: list[int],
    protocol: ProtocolConfig,
    mpen,
    rounds: Rounds,
    control: Control,
    trained_setup: TrainedNetworks,
    epoch_cb: Callable | None = None,
    point_cb: Callable[[int], None] | None = None,
    workers: int = 1,
    log: StateLog | None = None,
) -> list[TrialResult]:
    """All trials of a control condition in lockstep. ``trained_setup``: the networks of
    :func:`mpen.experiments.conditions.mpen_state.train_condition_mpens`. Build the ``control``, evaluate it,
    and for ``rounds.rounds`` rounds collect ``rounds.round_transitions`` epsilon-greedy transitions with it,
    retrain the MPEN on everything so far (the closed loop's
    :class:`mpen.experiments.closed_loop.Retrainer`), rebuild and evaluate; ``log`` records the state
    diagnostics after each retraining, on the data collected so far. Each trial's results carry
    ``extra[control.key]`` (the rounds, all transitions, the retrainings and ``control.info``).

    The loop is the protocol's (:func:`mpen.experiments.protocol.run_online`) with the rounds' schedule:
    blocks of fresh episodes, the MPEN retrained after each, the controller rebuilt at every point."""
    data, norms, windows, trained = trained_setup[:4]
    cfg = mpen.network
    params = [r.params for r in trained]
    spec = ag.AgentSpec(
        "partial",
        cfg.past,
        True,
        controller=control.controller,
        distractors=getattr(protocol, "distractors", 0),
        input_clip=cfg.input_clip,
        start_spread=getattr(protocol, "start_spread", 0.0),
    )
    retrainer = Retrainer(
        cfg,
        mpen.training,
        mpen.retrain_epochs,
        list(seeds),
        data,
        norms,
        params,
        0,  # no padding: the rounds train exactly as they did before the closed loop existed
        epoch_cb,
        workers,
        # reward targets whatever the network's target (as this code always did; only a reward network
        # makes sense here, and mpen-rcnn trains one unless mpen.network.target is set otherwise)
        target="reward",
    )
    current = {"windows": windows}  # the networks' training windows; their weights are retrainer.params

    def base_agents() -> list[dict]:
        return [
            {"mean": n.mean, "std": n.std, "mpen": p} for n, p in zip(norms, retrainer.params, strict=True)
        ]

    def build(point: int) -> dict:
        params = retrainer.params
        return control.build(params, current["windows"], stack_agents(params), point)

    def refresh(done: int, joined: list[dict]) -> tuple[list[dict], None, list[dict]]:
        """After a round: retrain every trial's MPEN on all it collected, record the state diagnostics."""
        own = online_transitions(joined)
        current["windows"] = retrainer.retrain(own, done)
        if log is not None:
            for i, (w, p) in enumerate(zip(current["windows"], retrainer.params, strict=True)):
                mine = w.take(np.arange(len(data[i].obs), len(w)))
                x = encode_windows(p, mine.obs, mine.prev_action, mine.valid)
                truth = np.asarray(joined[i]["state"], np.float64)
                log.record(i, own[i].n, x, truth, own[i].position == 0, p, mine)
        return base_agents(), None, joined

    n = rounds.round_transitions
    schedule = dataclasses.replace(
        protocol, random_steps=0, replan_every=n, epsilon=rounds.epsilon, deploy="latest", explore_cap=0
    )
    results = run_online(
        spec,
        base_agents(),
        seeds,
        schedule,
        lambda setup: RoundsStage(build, control.controller),
        Inputs(offline=mpen.transitions, rounds=rounds.rounds),
        Hooks(
            progress=point_cb, refresh=refresh, refresh_at=tuple(n * k for k in range(1, rounds.rounds + 1))
        ),
    )
    used = mpen.transitions + rounds.rounds * n
    for i, res in enumerate(results):
        res.extra[control.key] = {"rounds": rounds.rounds, "transitions_total": used} | control.info
        if rounds.rounds:
            res.extra[control.key]["retraining"] = retrainer.log[i]
    return results


def run_mpen_rcnn(seeds: list[int], cfg: ExperimentConfig, ctx: RunContext) -> list[TrialResult]:
    """``mpen-rcnn``: the MPEN condition's networks (same data, same cache), then :func:`run_rounds` with
    the policy networks of :func:`rcnn_control`."""
    return _run_control(seeds, cfg, ctx, cfg.rcnn or RCNNSettings(), rcnn_control)


def run_mpen_mpc(seeds: list[int], cfg: ExperimentConfig, ctx: RunContext) -> list[TrialResult]:
    """``mpen-mpc``: the MPEN condition's networks (same data, same cache), then :func:`run_rounds` with
    the candidate plans of :func:`mpc_control`."""
    return _run_control(seeds, cfg, ctx, cfg.mpc, mpc_control)


def _run_control(
    seeds: list[int], cfg: ExperimentConfig, ctx: RunContext, settings, make: Callable[..., Control]
) -> list[TrialResult]:
    """Train (or load) the MPEN condition's networks, record their first state diagnostics, then
    :func:`run_rounds` with ``settings`` and the controller ``make(seeds, mpen, settings)``."""
    mpen = with_plant_inputs(cfg.mpen, cfg.protocol)
    control = make(seeds, mpen, settings)  # bad settings refused before any training
    setup = train_condition_mpens(
        seeds,
        mpen,
        ctx.epoch_cb,
        ctx.cache_dir,
        ctx.workers,
        cfg.protocol.distractors,
        cfg.protocol.start_spread,
    )
    log = StateLog(len(seeds), mpen.diagnose_rows, mpen.transitions, mpen.network.target == "reward")
    first_states(setup, log)
    results = run_rounds(
        seeds, cfg.protocol, mpen, settings, control, setup, ctx.epoch_cb, ctx.point_cb, ctx.workers, log
    )
    results = with_training_info(results, setup.trained, log)
    return prior_.annotate(results, prior_entries(setup, cfg, planner=True))  # control.build reads the data
