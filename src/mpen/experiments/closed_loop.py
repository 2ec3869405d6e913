"""The closed loop of the network conditions: retrain the state estimator during the run on all data so far,
and say after every (re)training what its state knows.

- :func:`retrain_schedule`: the online transition counts at which the MPEN is retrained (``mpen.retrain_at``,
  ``mpen.retrain_every``: every N transitions, or a geometric schedule from ``mpen.retrain_start``), snapped
  to the protocol's re-plan points.
- :class:`Retrainer`: the warm-started retraining of every trial's network on its first data plus the
  agent's own transitions, padded to one fixed capacity so that all retrainings of a run share one compiled
  training program (``mpen_state``'s loop and ``mpen-rcnn``'s data rounds use it).
- :class:`StateLog`: the state diagnostics of every trial, in ``results.json`` under ``"mpen"``:
  ``"state_r2"`` (linear and k-nearest-neighbour read-outs of the true x, x_dot, theta, theta_dot on held-out
  blocks of the most recent data, :mod:`mpen.experiments.analysis`) and ``"reward_mse"`` (the network's
  reward error per horizon on the same held-out blocks).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from mpen.data.transitions import Transitions
from mpen.data.windows import Normalizer, Windows
from mpen.envs import cartpole
from mpen.experiments.analysis import block_split, readout_r2, reward_error_per_horizon
from mpen.models.mpen import MPENConfig, windows_for
from mpen.models.training import TrainConfig, TrainResult, train_mpens


def retrain_schedule(
    at: tuple[int, ...], every: int, start: int, random_steps: int, replan_every: int, budget: int
) -> tuple[int, ...]:
    """The online transition counts of the retrainings: ``at`` plus ``every`` > 0 (every that many
    transitions) or ``every`` = -g <= -2 (``start``, g start, g^2 start, ...), each moved up to the next
    re-plan point of the protocol (random_steps, then every replan_every, and the budget); counts past the
    budget are dropped."""
    points = np.r_[np.arange(random_steps, budget, replan_every), budget]
    wanted = [int(v) for v in at]
    if every == -1 or (every < 0 and start < 1):
        raise ValueError("a geometric retraining schedule needs a factor of at least 2 and a start >= 1")
    if every > 0:
        wanted += list(range(every, budget + 1, every))
    elif every < 0:
        k = start
        while k <= budget:
            wanted.append(k)
            k *= -every
    out = set()
    for w in wanted:
        later = points[points >= w]
        if len(later):
            out.add(int(later[0]))
    return tuple(sorted(out))


def padded_rows(rows: int, capacity: int, buckets: int = 8) -> int:
    """The rows a retraining on ``rows`` rows is padded to: the smallest multiple of capacity / ``buckets``
    that holds them. An epoch costs as many minibatch steps as the padded size, so padding every retraining
    to the full capacity would waste most of the early ones; buckets keep it to a few compiled programs per
    run. ``capacity`` 0: no padding."""
    if capacity <= 0:
        return 0
    step = -(-capacity // buckets)
    return max(rows, min(capacity, -(-rows // step) * step))


def online_transitions(records: list[dict], skip: int = 0) -> list[Transitions]:
    """Per trial the protocol's records (from row ``skip`` on) as Transitions ("first" marks episode
    starts)."""
    out = []
    for rec in records:
        first = np.asarray(rec["first"][skip:], bool)
        first[:1] = True
        out.append(
            Transitions(
                obs=np.asarray(rec["obs"][skip:], np.float64),
                action=np.asarray(rec["action"][skip:], np.int64),
                reward=np.asarray(rec["reward"][skip:], np.float64),
                terminal=np.asarray(rec["terminal"][skip:], bool),
                episode=np.cumsum(first) - 1,
            )
        )
    return out


@dataclass
class Retrainer:
    """Every trial's network, retrained (warm start) on its first data plus the agent's own data.

    ``capacity``: the most rows a retraining sees (first data + every online transition); retrainings pad
    to one of eighths of it (:func:`padded_rows`), so a run compiles a few training programs (0: no
    padding, each size compiles its own).
    ``target``: the windows' target (None: the
    network's own).
    """

    cfg: MPENConfig
    training: TrainConfig
    epochs: int  # epoch cap of each retraining (mpen.retrain_epochs)
    seeds: list[int]
    first_data: list[Transitions]
    norms: list[Normalizer]
    params: list[dict]
    capacity: int
    epoch_cb: Callable | None = None
    workers: int = 1
    target: str | None = None
    log: list[list[dict]] = field(default_factory=list)  # per trial one entry per retraining

    def __post_init__(self) -> None:
        self.log = [[] for _ in self.seeds]

    def retrain(self, own: list[Transitions], done: int, with_first: bool = True) -> list[Windows]:
        """Retrain every trial's network on its first data (unless ``with_first`` is False: ``own`` holds
        it already) and ``own``; returns the training windows (rows: first data, then ``own``)."""
        pairs = zip(self.first_data, own, strict=True)
        sets = [Transitions.concatenate([d, o]) if with_first else o for d, o in pairs]
        windows = [
            windows_for(self.cfg, ts, n, cartpole.N_ACTIONS, target=self.target)
            for ts, n in zip(sets, self.norms, strict=True)
        ]
        tcfg = dataclasses.replace(self.training, max_epochs=self.epochs)
        trained = train_mpens(
            windows,
            self.cfg,
            tcfg,
            self.seeds,
            self.epoch_cb,
            init=self.params,
            workers=self.workers,
            capacity=padded_rows(max(len(w) for w in windows), self.capacity),
        )
        self.params = [r.params for r in trained]
        for entries, r, w in zip(self.log, trained, windows, strict=True):
            entries.append(_training_entry(r, done, len(w)))
        return windows


def _training_entry(r: TrainResult, done: int, rows: int) -> dict:
    """One retraining's record (no wall time: results.json must be the same for the same seed)."""
    return {
        "transitions": int(done),
        "rows": int(rows),
        "epochs": len(r.val_loss),
        "best_epoch": int(r.best_epoch),
        "val_loss": float(r.val_loss[r.best_epoch]),
    }


@dataclass
class StateLog:
    """The state diagnostics of every trial (see the module docstring).

    ``rows``: how many of the most recent rows of the agent's own data are read (0: no diagnostics);
    ``offline``: transitions spent before the online protocol (for ``transitions_total``); ``reward``:
    whether the network predicts rewards (else no reward error is recorded).
    """

    n_trials: int
    rows: int = 5_000
    offline: int = 0
    reward: bool = True
    k: int = 20
    block: int = 500
    state_r2: list[list[dict]] = field(default_factory=list)
    reward_mse: list[list[dict]] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.state_r2 = [[] for _ in range(self.n_trials)]
        self.reward_mse = [[] for _ in range(self.n_trials)]

    def last_transitions(self, i: int) -> int | None:
        return self.state_r2[i][-1]["transitions"] if self.state_r2[i] else None

    def record(
        self,
        i: int,
        done: int,
        states: np.ndarray,
        truth: np.ndarray,
        first: np.ndarray,
        params: dict | None = None,
        windows: Windows | None = None,
    ) -> None:
        """Trial ``i`` at ``done`` online transitions: the read-outs of ``truth`` (N, 4) from ``states``
        (N, S) on the last ``rows`` rows (``first``: episode starts), and, given the network's ``params``
        and its training ``windows`` of the same N rows, the reward error per horizon on the held-out rows.
        Too little data for two blocks records nothing."""
        if not self.rows:
            return
        lo = max(0, len(states) - self.rows)
        first = np.asarray(first[lo:], bool).copy()
        first[:1] = True
        held = block_split(first, self.block)
        if held.all() or not held.any():
            return
        stamp = {"transitions": int(done), "transitions_total": int(done) + self.offline}
        r2 = readout_r2(states[lo:], truth[lo:], first, k=self.k, block=self.block)
        self.state_r2[i].append(stamp | r2)
        if self.reward and params is not None and windows is not None:
            rows = lo + np.flatnonzero(held)
            err = reward_error_per_horizon(params, windows, rows)
            self.reward_mse[i].append(stamp | {"mse": [float(v) for v in err["mse"]]})

    def entries(self, i: int) -> dict:
        """What trial ``i``'s ``"mpen"`` entry gains: {"state_r2": [...], "reward_mse": [...]}."""
        out: dict = {"state_r2": self.state_r2[i]}
        if self.reward:
            out["reward_mse"] = self.reward_mse[i]
        return out
