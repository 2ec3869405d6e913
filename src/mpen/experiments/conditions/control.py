"""Recurrent control: ``mpen-rcnn``, a policy trained through each trial's frozen MPEN (batch RL, no table).

Per trial: the MPEN's random-action transitions, the trained MPEN (shared with the ``mpen`` condition and its
cache), then a policy network trained on the predicted rewards of the future network (see
:mod:`mpen.models.rcnn`), evaluated greedily with online recall. Optionally ``rounds`` of closed-loop data:
collect ``round_transitions`` epsilon-greedy transitions with the current policy, retrain the MPEN on all data
so far (warm start), retrain the policy, evaluate again. Every evaluation is one curve point at the total
number of plant transitions used so far (random data included).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp
import numpy as np

from mpen.data.transitions import Transitions
from mpen.experiments import agent as ag
from mpen.experiments.closed_loop import Retrainer, StateLog
from mpen.experiments.conditions.base import RunContext
from mpen.experiments.conditions.mpen_state import (
    TrainedNetworks,
    first_states,
    train_condition_mpens,
    with_plant_inputs,
    with_training_info,
)
from mpen.experiments.protocol import ProtocolConfig, TrialResult, stack_agents, summarize, trial_keys
from mpen.models.rcnn import ControlConfig, train_policies
from mpen.models.recall import encode_windows

if TYPE_CHECKING:
    from mpen.experiments.config import ExperimentConfig


@dataclass(frozen=True)
class RCNNSettings:
    """Recurrent control on the MPEN state: the policy's training and the closed-loop data rounds."""

    control: ControlConfig = field(default_factory=ControlConfig)
    rounds: int = 0  # closed-loop rounds after the first policy (0 = pure batch RL on the random data)
    round_transitions: int = 2_500  # plant transitions collected with the current policy per round
    epsilon: float = 0.1  # random-action probability while collecting
    start_states: int = 8_192  # start states per trial for policy training (sampled from the recalled states)

    def __post_init__(self) -> None:
        if self.rounds < 0 or self.round_transitions < 1 or self.start_states < 1:
            raise ValueError("rcnn.rounds must be >= 0, rcnn.round_transitions and start_states >= 1")
        if not 0.0 <= self.epsilon <= 1.0:
            raise ValueError(f"rcnn.epsilon must be in [0, 1], got {self.epsilon}")


def _start_states(params_list, windows, n: int, seeds: list[int]) -> np.ndarray:
    """Per trial ``n`` recalled states from its training windows (equal shapes for the vmapped training)."""
    out = []
    for p, w, s in zip(params_list, windows, seeds, strict=True):
        states = encode_windows(p, w.obs, w.prev_action, w.valid)
        rows = np.random.default_rng(s + 31).choice(len(states), n, replace=len(states) < n)
        out.append(states[rows])
    return np.stack(out)


def _as_transitions(rec: dict, i: int, fresh: bool) -> Transitions:
    term = np.asarray(rec["terminal"][i], bool)
    first = np.r_[fresh, term[:-1]]
    return Transitions(
        obs=np.asarray(rec["obs"][i], np.float64),
        action=np.asarray(rec["action"][i], np.int64),
        reward=np.asarray(rec["reward"][i], np.float64),
        terminal=term,
        episode=np.cumsum(first) - 1,
    )


def run_rcnn(
    seeds: list[int],
    protocol: ProtocolConfig,
    mpen,
    rcnn: RCNNSettings,
    trained_setup: TrainedNetworks,
    epoch_cb: Callable | None = None,
    point_cb: Callable[[int], None] | None = None,
    workers: int = 1,
    log: StateLog | None = None,
) -> list[TrialResult]:
    """All trials of ``mpen-rcnn`` in lockstep. ``trained_setup``: the networks of
    :func:`mpen.experiments.conditions.mpen_state.train_condition_mpens`. Every round's retraining is the
    closed loop's (:class:`mpen.experiments.closed_loop.Retrainer`); ``log`` records the state diagnostics
    after it, on the data collected so far."""
    data, norms, windows, trained = trained_setup[:4]
    cfg = mpen.network
    t = len(seeds)
    params = [r.params for r in trained]
    spec = ag.AgentSpec(
        "partial",
        cfg.past,
        True,
        controller="network",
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
    keys = [trial_keys(s) for s in seeds]
    collect_keys = jnp.stack([jax.random.fold_in(k["explore"], 1) for k in keys])
    collected: list[list[Transitions]] = [[] for _ in range(t)]
    truth: list[list[np.ndarray]] = [[] for _ in range(t)]
    results = [TrialResult(seed=s) for s in seeds]
    used = mpen.transitions
    for rnd in range(rcnn.rounds + 1):
        starts = _start_states(params, windows, rcnn.start_states, [s + 1_000 * rnd for s in seeds])
        stacked_mpen = stack_agents(params)
        pis = train_policies(
            stacked_mpen, starts, rcnn.control, [s + 1_000 * rnd for s in seeds], spec.n_actions, cfg.future
        )
        agents = stack_agents([{"mean": n.mean, "std": n.std} for n in norms])
        agents["mpen"], agents["pi"] = stacked_mpen, pis
        eval_keys = jnp.stack(
            [jax.random.split(jax.random.fold_in(k["eval"], rnd), protocol.eval_runs) for k in keys]
        )
        steps = np.asarray(ag.evaluate(spec, agents, eval_keys, protocol.eval_cap))
        for i in range(t):
            point = summarize(steps[i], protocol.eval_cap, used) | {"transitions_total": used}
            results[i].curve.append({**point, "round": rnd})
            if results[i].solved_at is None and steps[i].min() >= protocol.eval_cap:
                results[i].solved_at = used
        if point_cb is not None:
            point_cb(used)
        if rnd == rcnn.rounds:
            break
        # closed loop: fresh episodes with the current policy, then retrain the MPEN on everything so far
        collect_keys, start_keys = jax.vmap(jax.random.split, out_axes=1)(collect_keys)
        state, buf = ag.start_batch(spec, agents, start_keys)
        _, _, collect_keys, rec = ag.explore(
            spec, agents, state, buf, collect_keys, rcnn.round_transitions, rcnn.epsilon
        )
        rec = jax.tree.map(np.asarray, rec)
        for i in range(t):
            collected[i].append(_as_transitions(rec, i, True))
            truth[i].append(np.asarray(rec["state"][i], np.float64))
        used += rcnn.round_transitions
        own = [Transitions.concatenate(c) for c in collected]
        windows = retrainer.retrain(own, used - mpen.transitions)
        params = retrainer.params
        if log is not None:
            for i, (w, p) in enumerate(zip(windows, params, strict=True)):
                mine = w.take(np.arange(len(data[i].obs), len(w)))
                x = encode_windows(p, mine.obs, mine.prev_action, mine.valid)
                log.record(i, own[i].n, x, np.concatenate(truth[i]), own[i].position == 0, p, mine)
    for i, res in enumerate(results):
        res.extra["rcnn"] = {"rounds": rcnn.rounds, "transitions_total": used}
        if rcnn.rounds:
            res.extra["rcnn"]["retraining"] = retrainer.log[i]
    return results


def run_mpen_rcnn(seeds: list[int], cfg: ExperimentConfig, ctx: RunContext) -> list[TrialResult]:
    """``mpen-rcnn``: the MPEN condition's networks (same data, same cache), then :func:`run_rcnn`."""
    mpen = with_plant_inputs(cfg.mpen, cfg.protocol)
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
    rcnn = cfg.rcnn or RCNNSettings()
    results = run_rcnn(seeds, cfg.protocol, mpen, rcnn, setup, ctx.epoch_cb, ctx.point_cb, ctx.workers, log)
    return with_training_info(results, setup.trained, log)
