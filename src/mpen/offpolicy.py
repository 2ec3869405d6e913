"""Off-policy evaluation of deployable policies on a log (`mpen evaluate-policy`, `mpen plan --incumbent`).

The policy's own recall encodes the log (:meth:`mpen.deploy.policy.Policy.recall`, with the actions that were
applied), its controller gives its actions there (:meth:`mpen.deploy.policy.Policy.logged_choices`), and
fitted Q
evaluation (:mod:`mpen.rl.fqe`) estimates its expected discounted return from the log's episode starts, with
a bootstrap interval over episodes. Nothing here depends on how the policy was planned (a table, a Q
network, a recurrent-control network, model-predictive control): every policy is evaluated the same way.
The second method (:func:`evaluate_with_model`, :mod:`mpen.rl.model_ope`) learns one-step models of the
log instead and rolls every policy out through them.

    policy = load_policy("policy/")
    data = read_dataset("log.csv", columns, policy.action_labels)
    (result,) = evaluate_policies([policy], data, FQEConfig(gamma=0.99, bootstrap=50))

A policy that is not mpen's (another library's, a plant's own controller) is evaluated from its choices at
the log's rows (:func:`logged_policy`: a column of the log), on the recalled states of a trained MPEN.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from itertools import pairwise
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np
import pandas as pd

from mpen.data.io import Columns, DataError, Dataset, read_dataset
from mpen.deploy.controllers import Controller
from mpen.deploy.files import label_key
from mpen.deploy.limits import check_memory
from mpen.deploy.policy import Policy, RecallNet
from mpen.rl import fqe as fqe_
from mpen.rl import model_ope

if TYPE_CHECKING:
    from mpen.models.checkpoint import MPENModel

FEATURES = ("state", "state+obs", "state+stack")


def policy_columns(policy: Policy, **overrides: Any) -> Columns:
    """The column mapping of the model a policy was planned with (``policy.meta["model"]["columns"]``),
    with ``overrides`` (Columns fields, None = keep) applied as :func:`mpen.pipeline.columns_for_model`
    does; a policy that records none needs at least obs, action and reward."""
    given = {k: v for k, v in overrides.items() if v is not None}
    if given.get("terminal"):
        given.setdefault("terminal_on_last", False)
    if given.get("terminal_on_last"):
        given["terminal"] = None
    recorded = (policy.meta.get("model") or {}).get("columns")
    if recorded is None:
        if not {"obs", "action", "reward"} <= set(given):
            raise ValueError("the policy does not record its data columns; give --obs, --action and --reward")
        return Columns(**given)
    try:
        return dataclasses.replace(Columns.from_dict(recorded), **given)
    except (KeyError, TypeError) as e:
        raise ValueError(f"the policy's recorded columns are invalid ({e})") from None


def read_for_policy(path: str | Path | pd.DataFrame, policy: Policy, **overrides: Any) -> Dataset:
    """A log read with the policy's column mapping (``overrides``: see :func:`policy_columns`); refuses a
    log whose observation columns are not as many as the policy takes."""
    cols = policy_columns(policy, **overrides)
    if len(cols.obs) != policy.net.obs_dim:
        raise DataError(
            f"the policy takes {policy.net.obs_dim} observation columns ({', '.join(policy.obs_names)}), "
            f"got {len(cols.obs)} ({', '.join(cols.obs)})"
        )
    return read_dataset(path, cols, policy.action_labels, continuous=False)


@dataclass(frozen=True)
class LoggedController(Controller):
    """The choices of a policy that is not mpen's at the rows of one log (``choices`` (N,): the action index
    it takes at each transition row, in the log's row order): for off-policy evaluation by FQE, which needs
    the policy's action at every logged state and nothing else. It cannot act on a new state, nor be saved."""

    kind: ClassVar[str] = "logged"
    choices: np.ndarray

    def choose_states(self, states: np.ndarray, observations: np.ndarray | None = None) -> np.ndarray:
        if len(states) != len(self.choices):
            raise ValueError(
                f"a logged policy knows its actions at the {len(self.choices):,} rows of its log only, "
                f"not at {len(states):,} other states"
            )
        return self.choices

    def check(self, state_dim: int, action_dim: int, n_actions: int) -> None:
        if len(self.choices) and not 0 <= int(self.choices.min()) <= int(self.choices.max()) < n_actions:
            raise ValueError(f"logged choices must be action indices below {n_actions}")

    def tensors(self) -> dict[str, np.ndarray]:
        raise ValueError("a logged policy (its choices at a log's rows) cannot be saved")


def logged_policy(model: MPENModel, data: Dataset, choices: Sequence, name: str = "choices") -> Policy:
    """Another policy, given by its action at every row of the file ``data`` was read from (``choices``:
    one action label per file row, in the file's order, as labels of the log's action column), as a
    :class:`Policy` on ``model``'s recall that FQE can evaluate (:func:`evaluate_policies`). DataError for a
    missing value or a label the model does not know (``name``: the column, for messages)."""
    if not model.discrete:
        raise DataError("evaluating logged choices needs discrete actions; the model has continuous ones")
    values = list(choices)
    index = {label_key(v): i for i, v in enumerate(model.action_labels)}
    out = np.empty(len(data.rows), np.int64)
    for k, row in enumerate(data.rows):
        value = values[int(row)]
        i = None if pd.isna(value) else index.get(label_key(value), index.get(str(value)))
        if i is None:
            known = ", ".join(repr(v) for v in model.action_labels)
            raise DataError(f"{name}: row {int(row)} holds {value!r}, not an action of the log ({known})")
        out[k] = i
    meta = {"method": "logged", "choices": name, "model": {"columns": model.meta.get("columns")}}
    return Policy(
        net=RecallNet.from_model(model),
        action_labels=list(model.action_labels),
        obs_names=list(data.columns.obs),
        controller=LoggedController(out),
        meta=meta,
    )


def check_evaluable(policy: Policy) -> None:
    """Refuse a policy whose actions are not discrete labels (FQE here has one Q output per action)."""
    if not policy.action_labels or getattr(policy.net, "action_dim", 0) != len(policy.action_labels):
        raise ValueError(
            "off-policy evaluation needs a policy with discrete actions (one label per action); "
            "this policy has continuous actions"
        )


def check_reads(policy: Policy, data: Dataset) -> None:
    """Refuse a policy that an off-policy method cannot evaluate on ``data``: continuous actions
    (:func:`check_evaluable`), or another number of observation columns than the log's."""
    check_evaluable(policy)
    width = data.transitions.obs.shape[1]
    if width != policy.net.obs_dim:
        raise DataError(f"the policy takes {policy.net.obs_dim} observation columns, got {width}")


def log_to_policy_actions(policy: Policy, data: Dataset) -> np.ndarray:
    """(L,) the position in the policy's ``action_labels`` of each of the log's action labels (DataError for
    a label the policy does not know, or a log of continuous actions)."""
    if data.action_labels is None:
        raise DataError("the log has continuous actions; this policy takes discrete action labels")
    index = {label_key(v): i for i, v in enumerate(policy.action_labels)}
    mapping = []
    for label in data.action_labels:
        i = index.get(label_key(label), index.get(str(label)))
        if i is None:
            known = ", ".join(repr(v) for v in policy.action_labels)
            raise DataError(f"the log has the action {label!r}, which this policy does not know ({known})")
        mapping.append(i)
    return np.asarray(mapping, np.int64)


def logged_actions(policy: Policy, data: Dataset) -> np.ndarray:
    """The log's actions as positions in the policy's ``action_labels`` (DataError for an unknown label)."""
    return log_to_policy_actions(policy, data)[data.transitions.action]


def fqe_features(
    policy: Policy,
    obs: np.ndarray,
    actions: np.ndarray,
    starts: np.ndarray,
    states: np.ndarray,
    features: str,
) -> np.ndarray:
    """The inputs of the evaluation's Q function per row: the policy's recalled state ("state"), with the
    normalized observation beside it ("state+obs"), or also the previous observation, the previous action
    (one-hot) and a flag that they exist ("state+stack"; zeros at an episode's first row). Any function of
    the history is a valid input; the closer it is to a Markov state, the smaller the bias of FQE."""
    if features == "state":
        return states
    z = policy.net.normalize(obs)
    if features == "state+obs":
        return np.concatenate([states, z], axis=1)
    has_prev = ~starts
    prev_z = np.where(has_prev[:, None], np.r_[z[:1], z[:-1]], 0.0)
    prev_a = np.where(has_prev[:, None], np.eye(policy.net.action_dim)[np.r_[actions[:1], actions[:-1]]], 0.0)
    return np.concatenate([states, z, prev_z, prev_a, has_prev[:, None].astype(float)], axis=1)


def policy_log(policy: Policy, data: Dataset, features: str = "state") -> dict[str, np.ndarray]:
    """The log as :func:`mpen.rl.fqe.evaluate` takes it for ``policy``: the recalled states of every row
    (with the extra inputs of :func:`fqe_features`), the transitions that have a
    successor or failed (a truncated episode's last row has neither; failures are absorbing), the policy's
    actions at the next states and at every episode's first state."""
    if features not in FEATURES:
        raise ValueError(f"features must be one of {', '.join(FEATURES)}, got {features!r}")
    check_reads(policy, data)
    t = data.transitions
    actions = logged_actions(policy, data)
    starts = np.zeros(t.n, bool)
    starts[t.episode_starts] = True
    labels = [policy.action_labels[i] for i in actions]
    states = policy.recall(t.obs, labels, starts)
    pi = policy.logged_choices(t.obs, labels, starts, states=states)
    x = fqe_features(policy, t.obs, actions, starts, states, features)
    keep = ~t.last_rows | t.terminal
    if not keep.any():
        raise DataError("no transitions to evaluate with (every episode has a single row)")
    x_next = np.where(t.terminal[:, None], x, np.r_[x[1:], x[-1:]])
    next_action = np.where(t.terminal, pi, np.r_[pi[1:], pi[-1:]])
    return {
        "x": x[keep],
        "action": actions[keep],
        "reward": t.reward[keep],
        "terminal": t.terminal[keep],
        "x_next": x_next[keep],
        "next_action": next_action[keep],
        "episode": t.episode[keep],
        "x_start": x[starts],
        "start_action": pi[starts],
    }


def evaluate_policies(
    policies: Sequence[Policy],
    data: Dataset,
    settings: fqe_.FQEConfig | None = None,
    seed: int = 0,
    features: str = "state",
    progress: Callable[[int, int], None] | None = None,
) -> list[dict[str, Any]]:
    """Fitted Q evaluation of every policy on the same log, as one program: per policy {"gamma", "value",
    "ci_low", "ci_high", "episodes", "method", ...}. ``value`` is the expected discounted return from the
    first rows of the log's episodes; [ci_low, ci_high] the percentile interval of ``settings.bootstrap``
    resamples of the episodes (the value itself without a bootstrap); every number lies in the range the
    log's rewards allow (``value_range``). Same seed, same result."""
    cfg = settings or fqe_.FQEConfig()
    check_estimate_memory(policies, data, cfg)
    start = time.monotonic()
    items = [policy_log(p, data, features) for p in policies]
    n_actions = {len(p.action_labels) for p in policies}
    if len(n_actions) != 1:
        raise ValueError("the policies compared must have the same actions")
    results = fqe_.evaluate(cfg, items, n_actions.pop(), seed, progress=progress)
    seconds = time.monotonic() - start
    out = []
    for item, r in zip(items, results, strict=True):
        out.append(
            {
                "gamma": cfg.gamma,
                "value": r["value"],
                "fit_value": r["fit_value"],
                "ci_low": r["ci_low"],
                "ci_high": r["ci_high"],
                "episodes": len(item["x_start"]),
                "method": "fqe",
                "level": cfg.level,
                "replicates": r["replicates"],
                "outside": r["outside"],
                "transitions": len(item["x"]),
                "failures": int(np.sum(item["terminal"])),
                "value_range": [r["low"], r["high"]],
                "features": features,
                "seed": seed,
                "settings": cfg.to_dict(),
                "seconds": round(seconds, 1),
            }
        )
    return out


def policy_to_log_actions(policy: Policy, data: Dataset) -> np.ndarray:
    """(A,) the log's action index of each of the policy's actions; refuses a policy action that the log
    never takes (a model of the log cannot tell what it does)."""
    mapping = log_to_policy_actions(policy, data)
    out = np.full(len(policy.action_labels), -1, np.int64)
    out[mapping] = np.arange(len(mapping))
    for label, j in zip(policy.action_labels, out, strict=True):
        if j < 0:
            raise DataError(
                f"the log never takes the action {label!r}; a model of it cannot evaluate a policy that does "
                "(--method fqe extrapolates its value there instead)"
            )
    return out


def model_log(data: Dataset, n_actions: int) -> model_ope.Log:
    """The log as :func:`mpen.rl.model_ope.fit` takes it (actions as the log's own indices)."""
    t = data.transitions
    first = np.zeros(t.n, bool)
    first[t.episode_starts] = True
    return model_ope.Log(t.obs, t.action, t.reward, t.terminal, first, n_actions)


@dataclass
class LogModels:
    """The one-step models of a log (:func:`mpen.rl.model_ope.fit`), fitted once, with what rolling a policy
    out through them needs: the feasible values, the episodes' first observations and, built when a halt
    first asks for it, the log's support."""

    cfg: model_ope.ModelEvalConfig
    log: model_ope.Log
    fitted: model_ope.Fitted
    bounds: tuple[float, float]
    starts: np.ndarray
    _support: model_ope.Support | None = dataclasses.field(default=None, repr=False)

    def support(self) -> model_ope.Support:
        """The log's support (its trees and radii; the settings' halt), built once."""
        if self._support is None:
            self._support = model_ope.support(self.fitted, self.log, self.bounds[0])
        return self._support

    def estimate(
        self,
        policy: Any,
        to_log: np.ndarray,
        halt: float | None = None,
        progress: Callable[[int], None] | None = None,
    ) -> dict:
        """{"value", "fit_value", "ci_low", "ci_high", "replicates"} of ``policy`` (acting by
        :func:`mpen.rl.model_ope.rollout_values`; ``to_log`` its actions as the log's indices), its
        rollouts halting off the log's support at ``halt`` (default the settings'; 0: never); ``progress(t)``
        after each rollout step."""
        return self.estimate_by_halt(policy, to_log, [self.cfg.halt if halt is None else halt], progress)[0]

    def estimate_by_halt(
        self,
        policy: Any,
        to_log: np.ndarray,
        halts: Sequence[float],
        progress: Callable[[int], None] | None = None,
    ) -> list[dict]:
        """:meth:`estimate` at each of ``halts``, from one pass of rollouts
        (:func:`mpen.rl.model_ope.rollout_values_by_halt`)."""
        sup = self.support() if any(h > 0 for h in halts) else None
        values = model_ope.rollout_values_by_halt(
            self.fitted, self.starts, policy, to_log, list(halts), sup, progress
        )
        return [model_ope.summarize(self.cfg, v, self.fitted.counts, self.bounds) for v in values]


def fit_log_models(
    data: Dataset,
    settings: model_ope.ModelEvalConfig,
    seed: int = 0,
    progress: Callable[[int, int], None] | None = None,
) -> LogModels:
    """The :class:`LogModels` of ``data``: fitted on its transitions, rolled out from its episodes' starts."""
    log = model_log(data, len(data.action_labels))
    if not log.scored.any():
        raise DataError("no transitions to evaluate with (every episode has a single row)")
    fitted = model_ope.fit(settings, log, seed, progress)
    bounds = fqe_.value_range(log.reward[log.scored], log.terminal[log.scored], settings.gamma)
    starts = data.transitions.obs[data.transitions.episode_starts]
    return LogModels(settings, log, fitted, bounds, starts)


def model_work(cfg: model_ope.ModelEvalConfig, n_policies: int) -> int:
    """The units of work the model method reports as it goes: the models' Adam steps, then each policy's
    rollout steps."""
    return cfg.steps + n_policies * cfg.n_steps


def evaluate_with_model(
    policies: Sequence[Policy],
    data: Dataset,
    settings: model_ope.ModelEvalConfig | None = None,
    seed: int = 0,
    progress: Callable[[int, int], None] | None = None,
) -> list[dict[str, Any]]:
    """Model-based evaluation (:mod:`mpen.rl.model_ope`) of every policy on the same log: one set of
    one-step models fitted on the log (member 0 on all episodes, then one per episode resample), every
    policy rolled out through each from the log's episode starts. The same keys as
    :func:`evaluate_policies` (``method`` "model"; ``outside`` is FQE's and None here). ``progress(done,
    total)`` counts the models' Adam steps, then every policy's rollout steps
    (:func:`model_work`). Same seed, same result."""
    cfg = settings or model_ope.ModelEvalConfig()
    check_estimate_memory(policies, data, cfg)
    start = time.monotonic()
    for p in policies:
        check_reads(p, data)
        if isinstance(p.controller, LoggedController):
            raise ValueError(
                "a logged policy (its choices at the log's rows) cannot act on the model's simulated states; "
                "evaluate it by fitted Q evaluation"
            )
    to_log = [policy_to_log_actions(p, data) for p in policies]
    total = model_work(cfg, len(policies))
    fit_progress = None if progress is None else (lambda k, n: progress(k, total))
    models = fit_log_models(data, cfg, seed, fit_progress)
    log = models.log
    out = []
    for i, (p, actions) in enumerate(zip(policies, to_log, strict=True)):
        done = cfg.steps + i * cfg.n_steps
        step = None if progress is None else (lambda t, done=done: progress(done + t, total))
        out.append(
            models.estimate(p, actions, progress=step)
            | {
                "gamma": cfg.gamma,
                "episodes": len(models.starts),
                "method": "model",
                "level": cfg.level,
                "outside": None,
                "transitions": int(log.scored.sum()),
                "failures": int(np.sum(log.terminal)),
                "value_range": list(models.bounds),
                "features": None,
                "seed": seed,
                "settings": cfg.to_dict(),
            }
        )
    seconds = round(time.monotonic() - start, 1)
    return [r | {"seconds": seconds} for r in out]


Settings = fqe_.FQEConfig | model_ope.ModelEvalConfig
METHODS = ("fqe", "model")
#: the method names a command takes: "auto" is :func:`chosen_method`'s choice
METHOD_NAMES = ("auto", *METHODS)


def chosen_method(method: str, acts: bool) -> tuple[str, str]:
    """The off-policy method that ``method`` names and why: "auto" is the model method for a policy that
    acts (``acts``: it can choose its actions on simulated states; its rollouts halt off the log's support)
    and fitted Q evaluation for logged choices, which cannot act off the log (see
    studies/offline_peer/README.md)."""
    if method not in METHOD_NAMES:
        raise ValueError(f"the off-policy method must be one of {', '.join(METHOD_NAMES)}, got {method!r}")
    if method != "auto":
        return method, "as asked"
    if acts:
        return "model", "auto: the policy is rolled out through one-step models of the log"
    return "fqe", "auto: logged choices cannot act on simulated states"


def estimate(
    policies: Sequence[Policy],
    data: Dataset,
    settings: Settings | None = None,
    seed: int = 0,
    features: str = "state",
    progress: Callable[[int, int], None] | None = None,
) -> list[dict[str, Any]]:
    """The off-policy estimates of every policy on one log by the method ``settings`` name: fitted Q
    evaluation (an :class:`~mpen.rl.fqe.FQEConfig`, the default; ``features`` its inputs) or rollouts
    through one-step models of the log (a :class:`~mpen.rl.model_ope.ModelEvalConfig`)."""
    if isinstance(settings, model_ope.ModelEvalConfig):
        return evaluate_with_model(policies, data, settings, seed, progress)
    return evaluate_policies(policies, data, settings, seed, features, progress)


def check_estimate_memory(policies: Sequence[Policy], data: Dataset, settings: Settings | None) -> None:
    """Refuse an estimate whose peak memory (:func:`estimate_memory`) exceeds the limit, before any work."""
    check_memory(
        estimate_memory(policies, data, settings),
        f"estimating {len(policies)} {'policy' if len(policies) == 1 else 'policies'} on "
        f"{data.transitions.n:,} rows",
        "use a smaller --model-lags or --bootstrap, or fewer rows"
        if isinstance(settings, model_ope.ModelEvalConfig)
        else "use a smaller --bootstrap, or fewer rows",
    )


def _mlp_params(sizes: Sequence[int]) -> int:
    return sum((a + 1) * b for a, b in pairwise(sizes))


def estimate_memory(policies: Sequence[Policy], data: Dataset, settings: Settings | None = None) -> int:
    """Estimated peak bytes of :func:`estimate`: the policies' recall of the log, and per fit (one per
    bootstrap replicate, all side by side) its inputs, weights with Adam's state and the activations of
    every row; for the model method the windows of ``lags + 1`` rows of every row."""
    n = data.transitions.n
    z = data.transitions.obs_dim
    acts = max(p.n_actions for p in policies)
    recall = sum(8 * 3 * n * (p.net.state_dim + p.net.width + 2 * z + acts) for p in policies)
    if isinstance(settings, model_ope.ModelEvalConfig):
        fits = settings.bootstrap + 1
        inputs = (settings.lags + 1) * (z + acts + 1)
        params = _mlp_params([inputs, *settings.hidden, z + 2]) + inputs * (z + 2)
        per_fit = 4 * n + 16 * params + 4 * 4 * settings.batch_size * (inputs + sum(settings.hidden))
        return recall + 8 * 3 * n * inputs + fits * per_fit
    cfg = settings or fqe_.FQEConfig()
    fits = len(policies) * (cfg.bootstrap + 1)
    width = max(p.net.state_dim for p in policies) + 2 * z + acts
    params = _mlp_params([width, *cfg.hidden, acts])
    per_fit = 4 * n + 16 * params + 4 * 2 * n * (sum(cfg.hidden) + acts)
    return recall + 8 * 3 * n * width * len(policies) + fits * per_fit


RULE = "replace the incumbent only if the candidate's ci_low is above the incumbent's value"
SUMMARY = ("gamma", "value", "ci_low", "ci_high", "episodes", "method", "level", "replicates")


def check_comparable(incumbent: Policy, candidate_obs: Sequence[str], candidate_labels: Sequence) -> None:
    """Refuse an incumbent that does not read the same observation columns or act with the same labels."""
    if list(incumbent.obs_names) != list(candidate_obs):
        raise ValueError(
            f"the incumbent reads the observations {', '.join(incumbent.obs_names)}, the new policy "
            f"{', '.join(candidate_obs)}; they cannot be compared on one log"
        )
    if sorted(map(str, incumbent.action_labels)) != sorted(map(str, candidate_labels)):
        raise ValueError("the incumbent and the new policy have different action labels")
    check_evaluable(incumbent)


def choose(
    incumbent: Policy,
    candidate: Policy,
    data: Dataset,
    settings: Settings | None = None,
    seed: int = 0,
    progress: Callable[[int, int], None] | None = None,
) -> tuple[Policy, dict[str, Any]]:
    """The policy to deploy of an incumbent and a new candidate, both estimated on the same log by the
    method of ``settings`` (:func:`estimate`: FQE by default; the commands' default is the model method)
    (:data:`RULE`: a candidate must be better beyond its own uncertainty), and the record of the choice
    ({"kept": "incumbent" | "candidate", "rule", "incumbent": estimate, "candidate": estimate, "settings"}),
    which is
    also stored in the kept policy's ``meta["deployment"]``."""
    check_comparable(incumbent, candidate.obs_names, candidate.action_labels)
    inc, cand = estimate([incumbent, candidate], data, settings, seed, progress=progress)
    replace = cand["ci_low"] > inc["value"]
    record = {
        "kept": "candidate" if replace else "incumbent",
        "rule": RULE,
        "incumbent": {k: inc[k] for k in SUMMARY},
        "candidate": {k: cand[k] for k in SUMMARY},
        "settings": cand["settings"],  # the estimates' (the same for both)
        "data_file": Path(data.path).name if data.path else None,
    }
    kept = candidate if replace else incumbent
    return dataclasses.replace(kept, meta={**kept.meta, "deployment": record}), record
