"""The deployable policy: MPEN recall and a controller in plain NumPy (no JAX), to run on a plant's computer.

The controller is a grid with a policy table (``mpen plan``, policy iteration) or a small network on the
recalled state: a Q network (``--method nfq``, the action with the largest Q value) or the recurrent-control
policy network behind the MPEN's expand layer (``--method rcnn``, the action with the largest logit); or
model-predictive control (``--method mpc``, :mod:`mpen.deploy.mpc`): the model's networks score candidate
plans
from the recall window at every step; or a linear regulator on the recalled state (``--method lqr``,
:class:`LinearController`).

    policy = load_policy("policy/")
    policy.reset()                          # at every episode start
    label = policy.act(observation)         # one row of the observation columns, in training order
    label = policy.act(observation, last_action=applied)   # when the plant applied another action

A policy directory holds ``policy.json`` (format "mpen-policy", version 3: the recall network's architecture,
the observation normalization, column names, action labels, the controller kind, planning settings and the
provenance of :mod:`mpen.provenance`, which loading ignores) and ``weights.safetensors`` (past-network
weights; grid, policy and Q tables, the controller network, the mpc controller's networks and plans, or the
linear regulator's gain, bias, action values and dead band).
Version 1 (always a table) and 2 directories still load; version 3 files hold only recall keys and tensors
that this version reads, and anything else is refused (a version 2 reader would have ignored a newer
feature and computed a wrong state without a word). Loading reads JSON and safetensors only (no pickle, no
code), and refuses a directory that is corrupt, incomplete or of another format version. A policy directory
is untrusted input: its files are read only if they are regular files below a size limit, every size in
policy.json is bounded (:mod:`mpen.deploy.limits`) and must agree with the weight shapes, and weights must be
finite.

``predict(observations)`` is the batched twin of ``act``: the actions for a whole sequence of observations
(one or more episodes), vectorized when the applied actions are given.

The recall is the NumPy twin of :func:`mpen.models.mpen.encode` with the padding rule of
:mod:`mpen.data.windows`: the last P+1 normalized observations, the action before each (zeros before an
episode's first observation) and a valid flag; it is computed in float64.
"""

from __future__ import annotations

import json
import os
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from mpen.deploy.connectors import connector as _connector
from mpen.deploy.controllers import (
    CONTROLLER_INPUTS,
    Controller,
    Layout,
    LinearController,
    NetworkController,
    PolicyInputError,
    TableController,
    as_float64,
    no_extra,
    read_connector,
)
from mpen.deploy.controllers import head_outputs as head_outputs  # re-exported: part of this module's API
from mpen.deploy.files import (
    ModelFileError,
    check_normalization,
    dir_problem,
    flatten_tree,
    label_key,
    read_bounded,
    read_json,
    write_dir_atomically,
)
from mpen.deploy.limits import (
    MAX_ACTIONS,
    MAX_LAGS,
    MAX_MAGNITUDE,
    MAX_WEIGHTS_BYTES,
)
from mpen.deploy.mpc import MPCController
from mpen.provenance import provenance

FORMAT = "mpen-policy"
FORMAT_VERSION = 3  # 3: every key and tensor must be one that this version reads (2 ignored unknown ones)
READABLE_VERSIONS = (1, 2, 3)
RECALL_KEYS = ("obs_dim", "action_dim", "past", "state_dim", "width", "connector", "bridge")
RECALL_OPTIONAL = ("linear_skip", "input_clip")  # written only where used
CONTROLLER_TYPES: dict[str, type[Controller]] = {
    c.kind: c for c in (TableController, NetworkController, MPCController, LinearController)
}
CONTROLLERS = tuple(CONTROLLER_TYPES)
CONFIG = "policy.json"
WEIGHTS = "weights.safetensors"
OWN_FILES = (CONFIG, WEIGHTS)


class PolicyFileError(ModelFileError):
    """A policy directory that is missing, corrupt, or of another format or version."""


# --------------------------------------------------------------------------------------------------------
# recall in NumPy


@dataclass(frozen=True)
class RecallNet:
    """The MPEN's past network (and bridge) with its input normalization, in float64 NumPy."""

    params: dict  # {"past": connector, "bridge": connector (only when hidden_dim != state_dim)}
    past: int
    obs_dim: int
    action_dim: int
    state_dim: int
    mean: np.ndarray
    std: np.ndarray
    input_clip: float = 0.0  # > 0: normalized observations clipped at +-input_clip (MPENConfig.input_clip)

    @classmethod
    def from_model(cls, model: Any) -> RecallNet:
        """From an :class:`mpen.models.checkpoint.MPENModel` (weights may be JAX or NumPy arrays)."""
        cfg = model.config
        params = {k: as_float64(model.params[k]) for k in ("past", "bridge") if k in model.params}
        norm = model.obs_normalizer
        return cls(
            params, cfg.past, cfg.obs_dim, cfg.action_dim, cfg.state_dim, norm.mean, norm.std, cfg.input_clip
        )

    @property
    def width(self) -> int:
        return int(self.params["past"]["out"]["b"].shape[0])

    def normalize(self, obs: np.ndarray) -> np.ndarray:
        """Normalized observations as the past network takes them (clipped with ``input_clip``)."""
        z = (np.asarray(obs, dtype=np.float64) - self.mean) / self.std
        return np.clip(z, -self.input_clip, self.input_clip) if self.input_clip else z

    def encode(self, obs: np.ndarray, prev_action: np.ndarray, valid: np.ndarray) -> np.ndarray:
        """States (..., S) from normalized windows: obs (..., P+1, Z), prev_action (..., P+1, A), valid."""
        obs, prev_action, valid = (np.asarray(a, dtype=np.float64) for a in (obs, prev_action, valid))
        h = np.zeros((*obs.shape[:-2], self.width))
        for k in range(obs.shape[-2]):
            x = np.concatenate([h, obs[..., k, :], prev_action[..., k, :], valid[..., k, None]], axis=-1)
            h = _connector(self.params["past"], x)
        return _connector(self.params["bridge"], h) if "bridge" in self.params else h


class StateFilter:
    """Online recall: ``reset()`` at an episode start, then ``update(observation, last_action)`` per step.

    ``action_labels`` (discrete models) are the labels in one-hot order; ``None`` for continuous actions,
    which are then given as vectors.
    """

    def __init__(
        self, net: RecallNet, action_labels: Sequence | None, obs_names: Sequence[str] | None = None
    ):
        self.net = net
        self.obs_names = list(obs_names) if obs_names is not None else None
        self.action_labels = None if action_labels is None else [label_key(v) for v in action_labels]
        if self.action_labels is not None:
            self._index = {k: i for i, k in enumerate(self.action_labels)}
            self._by_str = {str(k): i for i, k in enumerate(self.action_labels)}
        self.reset()

    def reset(self) -> None:
        p, z, a = self.net.past + 1, self.net.obs_dim, self.net.action_dim
        self._obs = np.zeros((p, z))
        self._prev = np.zeros((p, a))
        self._valid = np.zeros(p)
        self._started = False
        self.state: np.ndarray | None = None

    def action_index(self, label: Any) -> int:
        """The one-hot position of a discrete action label; PolicyInputError for an unknown one."""
        assert self.action_labels is not None
        key = label_key(label)
        idx = self._index.get(key, self._by_str.get(str(key)))
        if idx is None:
            known = ", ".join(repr(v) for v in self.action_labels)
            raise PolicyInputError(f"unknown action {label!r}; this model knows the labels {known}")
        return idx

    def encode_action(self, action: Any) -> np.ndarray:
        """The network's input for an action: one-hot of a label, or a continuous action vector."""
        if self.action_labels is not None:
            out = np.zeros(self.net.action_dim)
            out[self.action_index(action)] = 1.0
            return out
        vec = _float_vector(action, self.net.action_dim, "action")
        return vec

    def check_observation(self, observation: Any) -> np.ndarray:
        names = f" ({', '.join(self.obs_names)})" if self.obs_names else ""
        return _float_vector(observation, self.net.obs_dim, "observation", names)

    def update(self, observation: Any, last_action: Any = None) -> np.ndarray:
        """Take in z_t and a_{t-1} (ignored at an episode's first step); returns the state s_t (float64)."""
        z = self.check_observation(observation)
        a = np.zeros(self.net.action_dim) if last_action is None else self.encode_action(last_action)
        if not self._started:
            a = np.zeros(self.net.action_dim)
        self._obs = np.concatenate([self._obs[1:], self.net.normalize(z)[None]])
        self._prev = np.concatenate([self._prev[1:], a[None]])
        self._valid = np.r_[self._valid[1:], 1.0]
        self._started = True
        self.state = self.net.encode(self._obs, self._prev, self._valid)
        return self.state

    def window(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The recall window behind ``state``: normalized observations (P+1, Z), the action before each
        (P+1, A) and the valid flags (P+1,) (copies)."""
        return self._obs.copy(), self._prev.copy(), self._valid.copy()


def real_array(value: Any, what: str, expect: str = "real numbers") -> np.ndarray:
    """``value`` as a float64 array when it holds real numbers only (float or int: no complex, datetime,
    bool, object or masked arrays, nothing beyond float64 or MAX_MAGNITUDE in size, no NaN or inf);
    PolicyInputError naming ``what`` otherwise."""
    if isinstance(value, np.ma.MaskedArray):
        raise PolicyInputError(f"{what} is a masked array; give plain numbers (fill or drop the masked ones)")
    try:
        v = np.asarray(value)
    except (TypeError, ValueError, OverflowError):
        raise PolicyInputError(f"{what} must be {expect}, got {_short(value)}") from None
    if v.dtype.kind not in "iuf":
        raise PolicyInputError(
            f"{what} must be {expect} (float or int), got {_short(value)} of dtype {v.dtype}"
        )
    with np.errstate(over="ignore"):
        v = v.astype(np.float64)
    if not np.all(np.isfinite(v)):
        raise PolicyInputError(f"{what} contains NaN or inf")
    if np.any(np.abs(v) > MAX_MAGNITUDE):
        raise PolicyInputError(f"{what} holds a value beyond {MAX_MAGNITUDE:g} in size (the data limit)")
    return v


def _short(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 80 else text[:77] + "..."


def _float_vector(value: Any, dim: int, what: str, names: str = "") -> np.ndarray:
    v = real_array(value, what, f"{dim} numbers{names}")
    if v.shape != (dim,):
        got = f"{v.size} values" if v.ndim == 1 else f"shape {v.shape}"
        raise PolicyInputError(f"{what} has {got}; this policy expects {dim}{names}")
    return v


# --------------------------------------------------------------------------------------------------------
# the policy


@dataclass
class Policy:
    """Recall + controller: ``reset()``, then ``act(observation, last_action=None)`` per step.

    ``controller`` (:mod:`mpen.deploy.controllers`): a grid and a policy table, a network whose largest output
    picks the action, a linear regulator on the state, or model-predictive control on the recall window
    (:class:`mpen.deploy.mpc.MPCController`). It chooses an index: into ``action_labels`` (a model trained on
    discrete actions; ``act`` returns the label), or into ``action_set`` (K, A) (a model trained on
    continuous actions, planned on a discrete set of them; ``act`` returns the chosen action's vector, and
    the applied action is a vector too).
    """

    net: RecallNet
    action_labels: list | None
    obs_names: list[str]
    controller: Controller
    meta: dict = field(default_factory=dict)  # planning settings and statistics
    action_set: np.ndarray | None = None  # (K, action_dim): the actions of a continuous-action policy

    def __post_init__(self) -> None:
        if not isinstance(self.controller, Controller):
            raise ValueError(
                "a policy needs exactly one controller: a table (with its grid), a network, mpc or lqr"
            )
        if (self.action_labels is None) == (self.action_set is None):
            raise ValueError("a policy has action labels (discrete actions) or an action set (continuous)")
        if self.action_set is not None:
            a = np.asarray(self.action_set, np.float64)
            if a.ndim != 2 or a.shape[1] != self.net.action_dim or not 2 <= len(a) <= MAX_ACTIONS:
                raise ValueError(
                    f"action_set must be 2 to {MAX_ACTIONS:,} actions of {self.net.action_dim} numbers"
                )
            if not np.all(np.isfinite(a)) or len(np.unique(a, axis=0)) != len(a):
                raise ValueError("action_set must hold distinct, finite actions")
            self.action_set = a
            self._filter = StateFilter(self.net, None, self.obs_names)
        else:
            self.action_labels = [label_key(v) for v in self.action_labels]
            self._filter = StateFilter(self.net, self.action_labels, self.obs_names)
        self.controller.check(self.net.state_dim, self.net.action_dim, self.n_actions)
        self._last: Any = None
        self.state_index: int | None = None

    @property
    def kind(self) -> str:
        """The controller's kind: "table", "network", "mpc" or "lqr" (policy.json's "controller")."""
        return self.controller.kind

    @property
    def n_actions(self) -> int:
        """How many actions the controller chooses among (labels, or the action set's rows)."""
        return len(self.action_labels) if self.action_set is None else len(self.action_set)

    def action(self, index: int) -> Any:
        """The action of controller index ``index``: a label, or a copy of the action set's row."""
        if self.action_set is None:
            return self.action_labels[index]
        return self.action_set[index].copy()

    def action_index(self, action: Any) -> int:
        """The controller index of an action: a label's position, or the action set's row equal to a vector;
        PolicyInputError for any other."""
        if self.action_set is None:
            return self._filter.action_index(action)
        vec = _float_vector(action, self.net.action_dim, "action")
        hit = np.flatnonzero(np.all(self.action_set == vec, axis=1))
        if len(hit) != 1:
            raise PolicyInputError(f"action {vec.tolist()} is not in this policy's action set")
        return int(hit[0])

    @property
    def state(self) -> np.ndarray | None:
        """The MPEN state behind the last action (None after ``reset()``)."""
        return self._filter.state

    @property
    def n_states(self) -> int | None:
        """Grid cells of a table policy (None for any other controller)."""
        return self.controller.n_states if isinstance(self.controller, TableController) else None

    def reset(self) -> None:
        """Forget the history: call at every episode start."""
        self._filter.reset()
        self._last = None
        self.state_index = None

    def act(self, observation: Sequence[float] | np.ndarray, last_action: Any = None) -> Any:
        """The action label for the current observation (one row of the observation columns, in order).

        The action it returned last is taken as applied, unless ``last_action`` names what the plant applied.
        """
        prev = self._last if last_action is None else last_action
        label = self._decide(self._filter, observation, prev)
        self._last = label
        return label

    def _decide(self, f: StateFilter, observation: Any, prev: Any) -> Any:
        """Take in one step through the filter ``f`` and return the controller's action for it."""
        s = f.update(observation, prev)
        if not self.controller.reads_window:
            return self.action_for_state(s, observation)
        obs, prev_action, valid = f.window()
        return self.action(int(self.controller.choose_windows(obs[None], prev_action[None], valid[None])[0]))

    def _seen(self, observations: Any) -> np.ndarray | None:
        """The normalized observations for a controller that sees them beside the state (else None)."""
        if observations is None or not self.controller.needs_observation:
            return None
        return self.net.normalize(observations)

    def action_for_state(self, state: np.ndarray, observation: Any = None) -> Any:
        """The controller's action (label or vector) for a given MPEN state (S,) (and the observation it was
        recalled at, for a controller that sees it)."""
        if self.controller.reads_window:
            raise PolicyInputError(
                f"an {self.kind} policy acts on the recall window, not on a state (use act / choose)"
            )
        state = np.asarray(state, np.float64)
        if isinstance(self.controller, TableController):
            self.state_index = int(self.controller.cells(state))
            return self.action(int(self.controller.table[self.state_index]))
        return self.action(int(self.controller.choose_states(state, self._seen(observation))))

    def predict(
        self,
        observations: Any,
        actions: Sequence | np.ndarray | None = None,
        episode_starts: Sequence[bool] | np.ndarray | None = None,
        chunk: int = 4096,
    ) -> np.ndarray:
        """The actions for T observations in time order (labels (T,), or vectors (T, A) of an action set), as
        ``reset()`` + ``act`` per row would give them; the policy's own state (``act``) is not touched.

        observations: (T, Z) numbers, or a DataFrame holding the columns ``obs_names``.
        actions: the action applied at every row (labels or vectors); the recall at row t uses the one of row
        t-1. Without them the policy's own previous output counts as applied (then rows run one by one).
        episode_starts: (T,) true where an episode begins (default: only row 0).
        With ``actions`` given, the recall and the controller run vectorized in chunks of ``chunk`` rows.
        """
        obs = self._observation_matrix(observations)
        n = len(obs)
        starts = self._starts(n, episode_starts)
        if actions is None:
            out, f, last = [], StateFilter(self.net, self._filter.action_labels, self.obs_names), None
            for t in range(n):
                if starts[t]:
                    f.reset()
                    last = None
                last = self._decide(f, obs[t], last)
                out.append(last)
            return np.asarray(out, dtype=object if any(isinstance(v, str) for v in out) else None)
        labels = [self.action(int(i)) for i in self.logged_choices(obs, actions, starts, chunk)]
        return np.asarray(labels, dtype=object if any(isinstance(v, str) for v in labels) else None)

    def recall(
        self,
        observations: Any,
        actions: Sequence | np.ndarray,
        episode_starts: Sequence[bool] | np.ndarray | None = None,
        chunk: int = 4096,
    ) -> np.ndarray:
        """The recalled states (T, S) behind :meth:`predict`'s actions for a log: observations (T, Z) or a
        DataFrame, the action applied at every row, episode starts (default: only row 0)."""
        obs = self._observation_matrix(observations)
        return self._recall(obs, actions, self._starts(len(obs), episode_starts), chunk)

    def _starts(self, n: int, episode_starts: Sequence[bool] | np.ndarray | None) -> np.ndarray:
        starts = np.zeros(n, bool)
        if n:
            starts[0] = True
        if episode_starts is not None:
            given = np.asarray(episode_starts, bool).reshape(-1)
            if given.shape != (n,):
                raise PolicyInputError(f"episode_starts has {given.size} values for {n} observations")
            starts |= given
        return starts

    def logged_choices(
        self,
        observations: Any,
        actions: Sequence | np.ndarray,
        episode_starts: Sequence[bool] | np.ndarray | None = None,
        chunk: int = 4096,
        states: np.ndarray | None = None,
    ) -> np.ndarray:
        """The controller's action indices (T,) at every row of a log (observations, the action applied at
        every row, episode starts), as ``act`` would choose them there: every kind of controller.
        ``states``: the rows' recalled states (:meth:`recall`) where the caller has them already (a
        controller on the state decides on them; an mpc controller needs the windows and ignores them)."""
        obs = self._observation_matrix(observations)
        starts = self._starts(len(obs), episode_starts)
        if not self.controller.reads_window:
            if states is None:
                states = self._recall(obs, actions, starts, chunk)
            return self.action_indices(states, obs)
        parts = [self.choose(*w) for w in self._windows(obs, actions, starts, max(1, chunk // 64))]
        return np.concatenate([np.zeros(0, np.int64), *parts])

    def choose(
        self, obs: np.ndarray, prev_action: np.ndarray, valid: np.ndarray, observations: Any = None
    ) -> np.ndarray:
        """The controller's action indices (N,) for N recall windows (normalized observations (N, P+1, Z),
        the action before each (N, P+1, A), valid flags (N, P+1)); ``observations`` (N, Z): the current raw
        observations, for a controller that sees them."""
        if self.controller.reads_window:
            return self.controller.choose_windows(obs, prev_action, valid)
        return self.action_indices(self.net.encode(obs, prev_action, valid), observations)

    def _recall(self, obs: np.ndarray, actions: Any, starts: np.ndarray, chunk: int) -> np.ndarray:
        out = [np.zeros((0, self.net.state_dim))]
        out += [self.net.encode(*w) for w in self._windows(obs, actions, starts, chunk)]
        return np.concatenate(out)

    def _windows(self, obs: np.ndarray, actions: Any, starts: np.ndarray, chunk: int):
        """The recall windows (normalized observations, previous actions, valid flags) of every row, in
        chunks of ``chunk`` rows."""
        n = len(obs)
        acts = list(actions) if not isinstance(actions, np.ndarray) else actions
        if len(acts) != n:
            raise PolicyInputError(f"actions has {len(acts)} values for {n} observations")
        enc = (
            np.stack([self._filter.encode_action(a) for a in acts])
            if n
            else np.zeros((0, self.net.action_dim))
        )
        z = self.net.normalize(obs)
        episode = np.cumsum(starts) - 1
        pos = np.arange(n) - np.flatnonzero(starts)[episode] if n else np.zeros(0, int)
        p = self.net.past
        for lo in range(0, n, chunk):
            rows = np.arange(lo, min(n, lo + chunk))
            lag = np.arange(-p, 1)
            idx = rows[:, None] + lag[None, :]
            valid = lag[None, :] >= -pos[rows][:, None]
            prev_ok = lag[None, :] - 1 >= -pos[rows][:, None]
            w_obs = np.where(valid[..., None], z[np.clip(idx, 0, n - 1)], 0.0)
            w_prev = np.where(prev_ok[..., None], enc[np.clip(idx - 1, 0, n - 1)], 0.0)
            yield w_obs, w_prev, valid.astype(np.float64)

    def _observation_matrix(self, observations: Any) -> np.ndarray:
        if hasattr(observations, "columns") and hasattr(observations, "to_numpy"):  # a DataFrame
            missing = [c for c in self.obs_names if c not in observations.columns]
            if missing:
                raise PolicyInputError(f"observations lack the column(s) {', '.join(missing)}")
            observations = observations[self.obs_names].to_numpy(dtype=np.float64)
        try:
            obs = np.asarray(observations)
        except (TypeError, ValueError, OverflowError):
            raise PolicyInputError("observations must be a (T, Z) array of numbers") from None
        if obs.ndim != 2 or obs.shape[1] != self.net.obs_dim:
            raise PolicyInputError(
                f"observations have shape {obs.shape}; this policy expects (T, {self.net.obs_dim})"
            )
        if obs.dtype.kind in "iuf" and not isinstance(observations, np.ma.MaskedArray):
            finite = np.all(np.isfinite(obs.astype(np.float64)), axis=1)
            if not np.all(finite):
                raise PolicyInputError(
                    f"observation row {int(np.flatnonzero(~finite)[0])} contains NaN or inf"
                )
        return real_array(observations, "observations")

    def action_indices(self, states: np.ndarray, observations: Any = None) -> np.ndarray:
        """The controller's action indices (N,) (positions in ``action_labels`` or rows of ``action_set``) for
        MPEN states (N, S) (and the observations (N, Z) they were recalled at, for a controller that sees
        them: a network with ``inputs`` "state+observation")."""
        if self.controller.reads_window:
            raise PolicyInputError(
                f"an {self.kind} policy acts on recall windows, not on states (use logged_choices)"
            )
        states = np.asarray(states, np.float64).reshape(-1, self.net.state_dim)
        return self.controller.choose_states(states, self._seen(observations))

    def state_indices(self, states: np.ndarray) -> np.ndarray:
        """Grid cells of many states (N, S) (table policies only)."""
        if not isinstance(self.controller, TableController):
            raise ValueError(f"this policy's controller is {self.kind}, not a grid")
        return self.controller.cells(states)


# --------------------------------------------------------------------------------------------------------
# policy directories


def save_policy(path: str | Path, policy: Policy) -> None:
    """Write a policy directory atomically (a temporary sibling, then a rename); never replaces a directory
    that is not a policy directory or holds other files (OutputError, checked again right before the
    rename)."""
    from safetensors.numpy import save_file

    net = policy.net
    tensors = {
        f"recall.{k}": np.ascontiguousarray(v, np.float64) for k, v in flatten_tree(net.params).items()
    }
    tensors.update(policy.controller.tensors())
    doc = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "recall": {
            "obs_dim": net.obs_dim,
            "action_dim": net.action_dim,
            "past": net.past,
            "state_dim": net.state_dim,
            "width": net.width,
            "connector": "mlp" if "hid" in net.params["past"] else "linear",
            "bridge": "bridge" in net.params,
            **({"linear_skip": True} if "lin" in net.params["past"] else {}),
            **({"input_clip": float(net.input_clip)} if net.input_clip else {}),
        },
        "obs_normalizer": {"mean": np.asarray(net.mean).tolist(), "std": np.asarray(net.std).tolist()},
        "obs_names": list(policy.obs_names),
        "action_labels": None if policy.action_labels is None else list(policy.action_labels),
        **(
            {"action_set": np.asarray(policy.action_set, np.float64).tolist()}
            if policy.action_set is not None
            else {}
        ),
        "controller": policy.kind,
        **policy.controller.settings(),
        "meta": policy.meta,
        # never read back (mpen.provenance); the devices only where JAX runs already (a NumPy-only caller
        # saving a policy does not start it)
        "provenance": provenance(jax="jax" in sys.modules),
    }

    def write(tmp: Path) -> None:
        save_file(tensors, str(tmp / WEIGHTS))
        (tmp / CONFIG).write_text(json.dumps(doc, indent=2, allow_nan=False))

    write_dir_atomically(Path(path), write, replace_problem)


def replace_problem(path: str | Path) -> str | None:
    """Why ``path`` may not be (re)written as a policy directory (None: absent, empty, or a policy directory
    holding only a policy's own files)."""
    return dir_problem(Path(path), CONFIG, FORMAT, OWN_FILES)


def load_policy(path: str | Path) -> Policy:
    """Read a policy directory written by ``mpen plan``; needs only NumPy and safetensors, never runs code."""
    path = Path(path)
    if not path.is_dir():
        raise PolicyFileError(f"policy directory {path} not found")
    if not os.path.lexists(path / CONFIG) and os.path.lexists(path / "config.json"):
        raise PolicyFileError(
            f"{path} is a model directory (written by mpen fit), not a policy directory; plan a policy "
            "from it with mpen plan"
        )
    doc = read_json(path / CONFIG, "policy config", PolicyFileError, inside=path)
    if doc.get("format") != FORMAT:
        raise PolicyFileError(f"{path / CONFIG} is not an {FORMAT} file (format {doc.get('format')!r})")
    if doc.get("format_version") not in READABLE_VERSIONS:
        raise PolicyFileError(
            f"{path / CONFIG} has format version {doc.get('format_version')!r}; this mpen reads versions "
            f"{', '.join(map(str, READABLE_VERSIONS))}"
        )
    try:
        _recall_sizes(doc["recall"])  # bounded before anything is read or allocated
    except (KeyError, TypeError, ValueError) as e:
        msg = " ".join(str(e).split())
        raise PolicyFileError(f"policy directory {path} is incomplete or invalid ({msg})") from None
    tensors = _read_tensors(path / WEIGHTS, path)
    try:
        return _build(doc, tensors)
    except (KeyError, TypeError, ValueError, IndexError, AttributeError) as e:
        msg = " ".join(str(e).split())
        raise PolicyFileError(f"policy directory {path} is incomplete or invalid ({msg})") from None


def _read_tensors(path: Path, inside: Path) -> dict[str, np.ndarray]:
    from safetensors import SafetensorError
    from safetensors.numpy import load

    data = read_bounded(path, "policy weights", PolicyFileError, MAX_WEIGHTS_BYTES, inside)
    try:
        return load(data)
    except (SafetensorError, OSError, ValueError, TypeError, KeyError) as e:  # KeyError: an unknown dtype
        msg = " ".join(str(e).split())
        raise PolicyFileError(f"policy weights {path} are corrupt or not safetensors ({msg})") from None


def _int(d: dict, key: str, low: int, high: int | None = None) -> int:
    v = d[key]
    if isinstance(v, bool) or not isinstance(v, int) or v < low or (high is not None and v > high):
        limit = f"in [{low}, {high:,}]" if high is not None else f">= {low}"
        raise ValueError(f"recall.{key} must be an integer {limit}, got {v!r}")
    return v


def _recall_sizes(rc: dict) -> tuple[int, int, int, int, int]:
    """(obs_dim, action_dim, past, state_dim, width); past bounded by MAX_LAGS, the others by the weights."""
    if not isinstance(rc, dict):
        raise TypeError("recall must be a JSON object")
    return (
        _int(rc, "obs_dim", 1),
        _int(rc, "action_dim", 1, MAX_ACTIONS),
        _int(rc, "past", 0, MAX_LAGS),
        _int(rc, "state_dim", 1),
        _int(rc, "width", 1),
    )


def _build(doc: dict, t: dict[str, np.ndarray]) -> Policy:
    net, (connector, skip, bridge) = _read_recall(
        doc["recall"], doc["obs_normalizer"], t, doc["format_version"]
    )
    z, a = net.obs_dim, net.action_dim
    labels, action_set, n_out = _read_actions(doc, a)
    names = doc["obs_names"]
    if not isinstance(names, list) or len(names) != z or not all(isinstance(v, str) for v in names):
        raise ValueError(f"obs_names must be a list of {z} strings")
    meta = doc.get("meta", {})
    kind = doc.get("controller", "table")
    if kind not in CONTROLLER_TYPES:
        raise ValueError(f"controller must be one of {', '.join(CONTROLLERS)}, got {kind!r}")
    if doc["format_version"] == 1 and kind != "table":
        raise ValueError(f"a version 1 policy is a table, not {kind!r}")
    if doc["format_version"] >= 3:  # version 2 files may hold tensors that nothing reads
        own = ("recall.", *CONTROLLER_TYPES[kind].prefixes)
        unread = sorted(k for k in t if not k.startswith(own))
        if unread:
            raise ValueError(f"weights this {kind} policy does not read: {', '.join(unread[:5])}")
    seen = doc.get("controller_input", "state")
    if seen not in CONTROLLER_INPUTS or (kind == "table" and seen != "state"):
        raise ValueError(f"controller_input must be one of {', '.join(CONTROLLER_INPUTS)} (tables: state)")
    layout = Layout(
        z=z,
        a=a,
        h=net.width,
        s=net.state_dim,
        connector=connector,
        skip=skip,
        bridge=bridge,
        n_actions=n_out,
        action_inputs=np.eye(a) if action_set is None else action_set,
        labelled=labels is not None,
        controller_input=seen,
    )
    return Policy(
        net=net,
        action_labels=labels,
        obs_names=names,
        controller=CONTROLLER_TYPES[kind].read(doc, t, layout),
        meta=meta if isinstance(meta, dict) else {},
        action_set=action_set,
    )


def _read_recall(
    rc: dict, norm: dict, t: dict[str, np.ndarray], version: int
) -> tuple[RecallNet, tuple[str, bool, bool]]:
    """The recall network of policy.json's "recall" and "obs_normalizer" and the tensors "recall.*", and its
    connector (kind, linear skip, bridge)."""
    z, a, p, s, h = _recall_sizes(rc)
    unknown = sorted(set(rc) - set(RECALL_KEYS) - set(RECALL_OPTIONAL))
    if unknown and version >= 3:
        raise ValueError(f"recall has keys this mpen does not read: {', '.join(map(repr, unknown))}")
    connector, bridge, skip = rc["connector"], rc["bridge"], rc.get("linear_skip", False)
    if connector not in ("linear", "mlp") or not isinstance(bridge, bool) or not isinstance(skip, bool):
        raise ValueError(
            "recall.connector must be 'linear' or 'mlp', recall.bridge and recall.linear_skip booleans"
        )
    if bridge == (h == s):
        raise ValueError("a bridge is present exactly when the width differs from state_dim")

    def conn(prefix: str, n_in: int, n_out: int) -> dict:
        return read_connector(t, prefix, n_in, n_out, connector, skip)

    params = {"past": conn("recall.past", h + z + a + 1, h)}
    if bridge:
        params["bridge"] = conn("recall.bridge", h, s)
    no_extra(t, "recall.", {f"recall.{k}" for k in flatten_tree(params)}, "recall")
    try:
        mean, std = check_normalization(norm["mean"], norm["std"], z)
    except ValueError as e:
        raise ValueError(f"obs_normalizer: {e}") from None
    clip = rc.get("input_clip", 0.0)
    if isinstance(clip, bool) or not isinstance(clip, int | float) or not 0 <= clip < float("inf"):
        raise ValueError(f"recall.input_clip must be a finite number >= 0, got {clip!r}")
    return RecallNet(as_float64(params), p, z, a, s, mean, std, float(clip)), (connector, skip, bridge)


def _read_actions(doc: dict, a: int) -> tuple[list | None, np.ndarray | None, int]:
    """policy.json's action labels (or, for continuous actions, its action set) and how many actions the
    controller chooses among."""
    labels = doc["action_labels"]
    if labels is None:  # continuous actions: the controller chooses among the rows of "action_set"
        action_set = _action_set(doc.get("action_set"), a)
        return None, action_set, len(action_set)
    names_ok = all(isinstance(v, int | str) for v in labels) if isinstance(labels, list) else False
    if not names_ok or len(labels) != a:
        raise ValueError(f"action_labels must be a list of {a} integers or strings (or null)")
    if len({label_key(v) for v in labels}) != a:
        raise ValueError("action_labels must be distinct")
    if "action_set" in doc:
        raise ValueError("action_set belongs to a policy without action labels (continuous actions)")
    return labels, None, a


def _action_set(value: Any, action_dim: int) -> np.ndarray:
    """The "action_set" of policy.json: 2 to MAX_ACTIONS distinct rows of ``action_dim`` finite numbers."""
    ok = isinstance(value, list) and 2 <= len(value) <= MAX_ACTIONS
    ok = ok and all(
        isinstance(row, list)
        and len(row) == action_dim
        and all(isinstance(v, int | float) and not isinstance(v, bool) for v in row)
        for row in value
    )
    if not ok:
        raise ValueError(
            f"action_set must be a list of 2 to {MAX_ACTIONS:,} actions of {action_dim} numbers "
            "(a policy without action labels needs one)"
        )
    a = np.asarray(value, np.float64)
    if not np.all(np.isfinite(a)) or len(np.unique(a, axis=0)) != len(a):
        raise ValueError("action_set must hold distinct, finite actions")
    return a
