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

A policy directory holds ``policy.json`` (format "mpen-policy", version 2: the recall network's architecture,
the observation normalization, column names, action labels, the controller kind, planning settings and the
provenance of :mod:`mpen.provenance`, which loading ignores) and ``weights.safetensors`` (past-network
weights; grid, policy and Q tables, the controller network, the mpc controller's networks and plans, or the
linear regulator's gain, bias, action values and dead band).
Version 1 directories (always a table) still load. Loading reads JSON and safetensors only (no pickle, no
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
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from mpen.deploy.connectors import connector as _connector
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
    MAX_MEMBERS,
    MAX_TABLE_STATES,
    MAX_WEIGHTS_BYTES,
)
from mpen.deploy.mpc import MPCController
from mpen.provenance import provenance
from mpen.rl.discretize import bin_index

FORMAT = "mpen-policy"
FORMAT_VERSION = 2
READABLE_VERSIONS = (1, 2)
CONTROLLERS = ("table", "network", "mpc", "lqr")
CONTROLLER_INPUTS = ("state", "state+observation")
MAX_ENSEMBLE = 64  # members of an ensemble controller network
CONFIG = "policy.json"
WEIGHTS = "weights.safetensors"
OWN_FILES = (CONFIG, WEIGHTS)


class PolicyFileError(ModelFileError):
    """A policy directory that is missing, corrupt, or of another format or version."""


class PolicyInputError(ValueError):
    """An observation or action given to a policy or filter that it cannot use."""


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
        params = {k: _as_float64(model.params[k]) for k in ("past", "bridge") if k in model.params}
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


def _as_float64(tree: dict) -> dict:
    return {
        k: _as_float64(v) if isinstance(v, dict) else np.asarray(v, dtype=np.float64) for k, v in tree.items()
    }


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


def head_outputs(head: dict, states: np.ndarray) -> np.ndarray:
    """The controller network's outputs (..., A) for MPEN states (..., S).

    head = {"mean", "std": input standardization; "expand": connector (optional, the MPEN's expand layer);
    "layers": {"l0": {"w", "b"}, ...}: tanh hidden layers and a linear output; an ensemble of K networks has
    a leading member axis on every layer's weights (K, in, out) and biases (K, out), and its output is the
    members' mean less "pessimism" (optional, shape (1,)) times their standard deviation}.
    """
    x = (np.asarray(states, np.float64) - head["mean"]) / head["std"]
    if "expand" in head:
        x = _connector(head["expand"], x)
    layers = head["layers"]
    members = layers["l0"]["w"].ndim == 3
    if members:
        x = np.broadcast_to(x, (layers["l0"]["w"].shape[0], *x.shape))
    for i in range(len(layers)):
        w, b = layers[f"l{i}"]["w"], layers[f"l{i}"]["b"]
        x = (
            np.einsum("k...i,kio->k...o", x, w) + b.reshape(b.shape[0], *[1] * (x.ndim - 2), -1)
            if members
            else x @ w + b
        )
        if i < len(layers) - 1:
            x = np.tanh(x)
    if members:
        x = x.mean(0) - float(np.reshape(head.get("pessimism", 0.0), -1)[0]) * x.std(0)
    return x


@dataclass(frozen=True)
class LinearController:
    """A linear regulator on the recalled state (``mpen plan --method lqr``): the force
    ``u = -gain @ s + bias``; the action of the largest of ``forces`` where u > 0, of the smallest where
    u <= 0, and the action of the smallest |force| where ``|u| < deadband`` (the rule of the experiments'
    agent, :func:`mpen.experiments.agent.linear_action`). ``forces`` (A,): each action's input value."""

    gain: np.ndarray  # (S,)
    bias: float
    forces: np.ndarray  # (A,) distinct
    deadband: float

    def __post_init__(self) -> None:
        gain, forces = np.asarray(self.gain, np.float64), np.asarray(self.forces, np.float64)
        if gain.ndim != 1 or len(gain) < 1 or forces.ndim != 1 or not 2 <= len(forces) <= MAX_ACTIONS:
            raise ValueError(f"an lqr controller needs a gain (S,) and 2 to {MAX_ACTIONS:,} action values")
        numbers = np.r_[gain, forces, self.bias, self.deadband]
        if not np.all(np.isfinite(numbers)):
            raise ValueError("the lqr gain, bias, action values and dead band must be finite")
        if len(np.unique(forces)) != len(forces):
            raise ValueError("the lqr action values must be distinct")
        if not self.deadband >= 0:
            raise ValueError(f"the lqr dead band must be >= 0, got {self.deadband}")
        object.__setattr__(self, "gain", gain)
        object.__setattr__(self, "forces", forces)
        object.__setattr__(self, "bias", float(self.bias))
        object.__setattr__(self, "deadband", float(self.deadband))

    def force(self, states: np.ndarray) -> np.ndarray:
        """The regulator's force u (...,) for states (..., S)."""
        return self.bias - np.asarray(states, np.float64) @ self.gain

    def choose(self, states: np.ndarray) -> np.ndarray:
        """The action indices (N,) for states (N, S)."""
        u = self.force(states)
        push = np.where(u > 0, np.argmax(self.forces), np.argmin(self.forces))
        return np.where(np.abs(u) < self.deadband, np.argmin(np.abs(self.forces)), push).astype(np.int64)


@dataclass
class Policy:
    """Recall + controller: ``reset()``, then ``act(observation, last_action=None)`` per step.

    The controller is a grid and a policy table (``edges``, ``center``, ``rotation``, ``table``), or, when
    ``head`` is given, a network whose largest output picks the action (see :func:`head_outputs`), or
    ``mpc``, or ``lqr`` (a :class:`LinearController` on the state). The
    controller chooses an index: into ``action_labels`` (a model trained on discrete actions; ``act`` returns
    the label), or into ``action_set`` (K, A) (a model trained on continuous actions, planned on a discrete
    set of them; ``act`` returns the chosen action's vector, and the applied action is a vector too).
    """

    net: RecallNet
    action_labels: list | None
    obs_names: list[str]
    edges: np.ndarray | None = None  # (K, B-1) inner bin edges (K = D unless the grid is on K < D axes)
    center: np.ndarray | None = None  # (D,)
    rotation: np.ndarray | None = None  # (D, K)
    table: np.ndarray | None = None  # (B**K,) action index per grid cell
    q: np.ndarray | None = None  # (B**D, A) Q values of the planned model
    meta: dict = field(default_factory=dict)  # planning settings and statistics
    head: dict | None = None  # controller network (float64 NumPy), instead of the grid and table
    action_set: np.ndarray | None = None  # (K, action_dim): the actions of a continuous-action policy
    # what the controller network sees: "state" (the MPEN state), or "state+observation" (the state and the
    # current observation, normalized, side by side)
    controller_input: str = "state"
    # model-predictive control (mpen plan --method mpc): plans scored by the model's networks at every step,
    # instead of a table or a controller network
    mpc: MPCController | None = None
    # a linear regulator on the recalled state (mpen plan --method lqr)
    lqr: LinearController | None = None

    def __post_init__(self) -> None:
        kinds = (self.table is not None) + (self.head is not None) + (self.mpc is not None)
        kinds += self.lqr is not None
        if kinds != 1:
            raise ValueError(
                "a policy needs exactly one controller: a table (with its grid), a network, mpc or lqr"
            )
        if self.controller_input not in CONTROLLER_INPUTS or (
            self.head is None and self.controller_input != "state"
        ):
            choices = ", ".join(CONTROLLER_INPUTS)
            raise ValueError(f"controller_input must be one of {choices} (a table: state)")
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
        if self.mpc is not None and self.mpc.action_inputs.shape != (self.n_actions, self.net.action_dim):
            raise ValueError("the mpc controller's action inputs must be one row per action of the policy")
        if self.lqr is not None and (
            self.lqr.gain.shape != (self.net.state_dim,) or self.lqr.forces.shape != (self.n_actions,)
        ):
            raise ValueError("the lqr controller needs one gain per state dimension and one value per action")
        self._last: Any = None
        self.state_index: int | None = None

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
    def controller(self) -> str:
        if self.mpc is not None:
            return "mpc"
        if self.lqr is not None:
            return "lqr"
        return "table" if self.head is None else "network"

    @property
    def n_states(self) -> int | None:
        """Grid cells of a table policy (None for a network controller)."""
        return None if self.table is None else len(self.table)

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
        if self.mpc is None:
            return self.action_for_state(s, observation)
        obs, prev_action, valid = f.window()
        return self.action(int(self.mpc.choose(obs[None], prev_action[None], valid[None])[0]))

    def controller_inputs(self, states: np.ndarray, observations: Any = None) -> np.ndarray:
        """What the controller network sees for MPEN states (..., S): the states, or with
        ``controller_input`` "state+observation" the states and the normalized observations (..., Z)."""
        states = np.asarray(states, np.float64)
        if self.controller_input == "state":
            return states
        if observations is None:
            raise PolicyInputError("this policy's controller needs the observation beside the state")
        return np.concatenate([states, self.net.normalize(observations)], axis=-1)

    def action_for_state(self, state: np.ndarray, observation: Any = None) -> Any:
        """The controller's action (label or vector) for a given MPEN state (S,) (and the observation it was
        recalled at, for a controller that sees it)."""
        if self.mpc is not None:
            raise PolicyInputError(
                "an mpc policy acts on the recall window, not on a state (use act / choose)"
            )
        if self.head is not None:
            x = self.controller_inputs(state, observation)
            return self.action(int(np.argmax(head_outputs(self.head, x))))
        if self.lqr is not None:
            return self.action(int(self.lqr.choose(np.asarray(state, np.float64)[None])[0]))
        self.state_index = int(
            bin_index(np.asarray(state, np.float64), self.edges, self.center, self.rotation)
        )
        return self.action(int(self.table[self.state_index]))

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
        if self.mpc is None:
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
        if self.mpc is not None:
            return self.mpc.choose(obs, prev_action, valid)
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
        them: ``controller_input`` "state+observation")."""
        if self.mpc is not None:
            raise PolicyInputError("an mpc policy acts on recall windows, not on states (use logged_choices)")
        states = np.asarray(states, np.float64).reshape(-1, self.net.state_dim)
        if self.head is not None:
            x = self.controller_inputs(states, observations)
            return np.argmax(head_outputs(self.head, x), axis=-1).astype(np.int64)
        if self.lqr is not None:
            return self.lqr.choose(states)
        return np.asarray(self.table[self.state_indices(states)], np.int64)

    def state_indices(self, states: np.ndarray) -> np.ndarray:
        """Grid cells of many states (N, S) (table policies only)."""
        if self.table is None:
            raise ValueError(f"this policy's controller is {self.controller}, not a grid")
        return np.asarray(bin_index(np.asarray(states, np.float64), self.edges, self.center, self.rotation))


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
    if policy.head is not None:
        tensors.update(
            {f"head.{k}": np.ascontiguousarray(v, np.float64) for k, v in flatten_tree(policy.head).items()}
        )
    elif policy.mpc is not None:
        mpc = policy.mpc
        tensors.update(
            {
                f"mpc.members.{k}": np.ascontiguousarray(v, np.float64)
                for k, v in flatten_tree(mpc.members).items()
            }
        )
        tensors["mpc.plans"] = np.ascontiguousarray(mpc.plans, np.int64)
        tensors["mpc.weights"] = np.ascontiguousarray(mpc.weights, np.float64)
    elif policy.lqr is not None:
        reg = policy.lqr
        tensors["lqr.gain"] = np.ascontiguousarray(reg.gain, np.float64)
        tensors["lqr.forces"] = np.ascontiguousarray(reg.forces, np.float64)
        tensors["lqr.bias"] = np.asarray([reg.bias], np.float64)
        tensors["lqr.deadband"] = np.asarray([reg.deadband], np.float64)
    else:
        tensors.update(
            {
                "grid.edges": np.ascontiguousarray(policy.edges, np.float64),
                "grid.center": np.ascontiguousarray(policy.center, np.float64),
                "grid.rotation": np.ascontiguousarray(policy.rotation, np.float64),
                "table.policy": np.ascontiguousarray(policy.table, np.int64),
            }
        )
    if policy.q is not None:
        tensors["table.q"] = np.ascontiguousarray(policy.q, np.float64)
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
        "controller": policy.controller,
        **({"controller_input": policy.controller_input} if policy.controller_input != "state" else {}),
        **(
            {
                "mpc": {
                    "members": policy.mpc.n_members,
                    "actions": policy.n_actions,
                    "plans": len(policy.mpc.plans),
                    "horizon": policy.mpc.horizon,
                    "pessimism": float(policy.mpc.pessimism),
                    "reward_scale": [float(v) for v in policy.mpc.reward_scale],
                }
            }
            if policy.mpc is not None
            else {}
        ),
        "meta": policy.meta,
        "provenance": provenance(),  # never read back (mpen.provenance)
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


def checked_tensor(t: dict, name: str, shape: tuple) -> np.ndarray:
    if name not in t:
        raise KeyError(f"weights lack {name!r}")
    a = t[name]
    if a.shape != shape:
        raise ValueError(f"{name} has shape {a.shape}, expected {shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} holds NaN or inf")
    return a


def _build(doc: dict, t: dict[str, np.ndarray]) -> Policy:
    rc = doc["recall"]
    z, a, p, s, h = _recall_sizes(rc)
    connector, bridge, skip = rc["connector"], rc["bridge"], rc.get("linear_skip", False)
    if connector not in ("linear", "mlp") or not isinstance(bridge, bool) or not isinstance(skip, bool):
        raise ValueError(
            "recall.connector must be 'linear' or 'mlp', recall.bridge and recall.linear_skip booleans"
        )
    if bridge == (h == s):
        raise ValueError("a bridge is present exactly when the width differs from state_dim")

    def conn(prefix: str, n_in: int, n_out: int) -> dict:
        out = {}
        if skip:
            out["lin"] = {"w": checked_tensor(t, f"{prefix}.lin.w", (n_in, n_out))}
        if connector == "mlp":
            hid_b = t.get(f"{prefix}.hid.b")
            if hid_b is None or hid_b.ndim != 1 or len(hid_b) < 1:
                raise KeyError(f"weights lack a valid {prefix + '.hid.b'!r}")
            m = len(hid_b)
            out["hid"] = {
                "w": checked_tensor(t, f"{prefix}.hid.w", (n_in, m)),
                "b": checked_tensor(t, f"{prefix}.hid.b", (m,)),
            }
            n_in = m
        out["out"] = {
            "w": checked_tensor(t, f"{prefix}.out.w", (n_in, n_out)),
            "b": checked_tensor(t, f"{prefix}.out.b", (n_out,)),
        }
        return out

    params = {"past": conn("recall.past", h + z + a + 1, h)}
    if bridge:
        params["bridge"] = conn("recall.bridge", h, s)
    expected = {f"recall.{k}" for k in flatten_tree(params)}
    extra = {k for k in t if k.startswith("recall.")} - expected
    if extra:
        raise ValueError(f"unexpected recall weights {sorted(extra)}")
    norm = doc["obs_normalizer"]
    try:
        mean, std = check_normalization(norm["mean"], norm["std"], z)
    except ValueError as e:
        raise ValueError(f"obs_normalizer: {e}") from None
    labels = doc["action_labels"]
    action_set = None
    if labels is None:  # continuous actions: the controller chooses among the rows of "action_set"
        action_set = _action_set(doc.get("action_set"), a)
        n_out = len(action_set)
    else:
        names_ok = all(isinstance(v, int | str) for v in labels) if isinstance(labels, list) else False
        if not names_ok or len(labels) != a:
            raise ValueError(f"action_labels must be a list of {a} integers or strings (or null)")
        if len({label_key(v) for v in labels}) != a:
            raise ValueError("action_labels must be distinct")
        if "action_set" in doc:
            raise ValueError("action_set belongs to a policy without action labels (continuous actions)")
        n_out = a
    names = doc["obs_names"]
    if not isinstance(names, list) or len(names) != z or not all(isinstance(v, str) for v in names):
        raise ValueError(f"obs_names must be a list of {z} strings")
    meta = doc.get("meta", {})
    clip = rc.get("input_clip", 0.0)
    if isinstance(clip, bool) or not isinstance(clip, int | float) or not 0 <= clip < float("inf"):
        raise ValueError(f"recall.input_clip must be a finite number >= 0, got {clip!r}")
    net = RecallNet(_as_float64(params), p, z, a, s, mean, std, float(clip))
    controller = doc.get("controller", "table")
    if controller not in CONTROLLERS:
        raise ValueError(f"controller must be one of {', '.join(CONTROLLERS)}, got {controller!r}")
    seen = doc.get("controller_input", "state")
    if seen not in CONTROLLER_INPUTS or (controller == "table" and seen != "state"):
        raise ValueError(f"controller_input must be one of {', '.join(CONTROLLER_INPUTS)} (tables: state)")
    if controller == "mpc":
        if seen != "state":
            raise ValueError("an mpc controller reads the recall window (controller_input: state)")
        inputs = np.eye(a) if action_set is None else action_set
        sizes = {"z": z, "a": a, "h": h, "s": s}
        return Policy(
            net=net,
            action_labels=labels,
            obs_names=names,
            meta=meta if isinstance(meta, dict) else {},
            action_set=action_set,
            mpc=_mpc(doc.get("mpc"), t, sizes, connector, skip, bridge, inputs),
        )
    if controller == "lqr":
        if seen != "state" or labels is None:
            raise ValueError(
                "an lqr controller acts on the state (controller_input: state) among action labels"
            )
        return Policy(
            net=net,
            action_labels=labels,
            obs_names=names,
            meta=meta if isinstance(meta, dict) else {},
            lqr=_lqr(t, s, n_out),
        )
    if controller == "network":
        return Policy(
            net=net,
            action_labels=labels,
            obs_names=names,
            meta=meta if isinstance(meta, dict) else {},
            head=_head(t, s + (z if seen == "state+observation" else 0), n_out),
            action_set=action_set,
            controller_input=seen,
        )
    edges = t.get("grid.edges")  # (K, B-1): K = S, or the K leading axes of the rotation (table.components)
    if edges is None or edges.ndim != 2 or not 1 <= edges.shape[0] <= s or edges.shape[1] < 1:
        raise ValueError(f"grid.edges must have shape (K, bins - 1) with 1 <= K <= {s}")
    if not np.all(np.isfinite(edges)) or np.any(np.diff(edges, axis=1) <= 0):
        raise ValueError("grid.edges must be finite and strictly ascending")
    k = edges.shape[0]
    if (edges.shape[1] + 1) ** min(k, 64) > MAX_TABLE_STATES:
        raise ValueError(f"the grid has more than {MAX_TABLE_STATES:,} cells")
    n_states = (edges.shape[1] + 1) ** k
    table = checked_tensor(t, "table.policy", (n_states,))
    if not np.issubdtype(table.dtype, np.integer) or table.min() < 0 or table.max() >= n_out:
        raise ValueError(f"table.policy must hold action indices in [0, {n_out})")
    q = checked_tensor(t, "table.q", (n_states, n_out)) if "table.q" in t else None
    return Policy(
        net=net,
        action_labels=labels,
        obs_names=names,
        edges=edges.astype(np.float64),
        center=checked_tensor(t, "grid.center", (s,)).astype(np.float64),
        rotation=checked_tensor(t, "grid.rotation", (s, k)).astype(np.float64),
        table=table.astype(np.int64),
        q=None if q is None else q.astype(np.float64),
        meta=meta if isinstance(meta, dict) else {},
        action_set=action_set,
    )


def _lqr(t: dict[str, np.ndarray], s: int, a: int) -> LinearController:
    """The linear regulator from the tensors "lqr.*": gain (S,), action values (A,), bias and dead band
    (1,) each, finite; no other "lqr." tensors."""
    expected = {"lqr.gain", "lqr.forces", "lqr.bias", "lqr.deadband"}
    extra = {k for k in t if k.startswith("lqr.")} - expected
    if extra:
        raise ValueError(f"unexpected lqr weights {sorted(extra)}")
    return LinearController(
        gain=checked_tensor(t, "lqr.gain", (s,)),
        bias=float(checked_tensor(t, "lqr.bias", (1,))[0]),
        forces=checked_tensor(t, "lqr.forces", (a,)),
        deadband=float(checked_tensor(t, "lqr.deadband", (1,))[0]),
    )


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


def _mpc(
    doc: Any,
    t: dict[str, np.ndarray],
    sizes: dict,
    connector: str,
    skip: bool,
    bridge: bool,
    inputs: np.ndarray,
) -> MPCController:
    """The mpc controller from policy.json's "mpc" and the tensors "mpc.*", its sizes checked both ways."""
    if not isinstance(doc, dict):
        raise KeyError("an mpc policy needs its 'mpc' settings")
    members = _member_tree(t, "mpc.members.", sizes, connector, skip, bridge)
    expected = {f"mpc.members.{k}" for k in flatten_tree(members)} | {"mpc.plans", "mpc.weights"}
    extra = {k for k in t if k.startswith("mpc.")} - expected
    if extra:
        raise ValueError(f"unexpected mpc weights {sorted(extra)}")
    plans = t.get("mpc.plans")
    if plans is None or plans.ndim != 2 or not np.issubdtype(plans.dtype, np.integer):
        raise KeyError("weights lack a valid 'mpc.plans' (plans, horizon) of action indices")
    n_members = members["past"]["out"]["b"].shape[0]
    sizes_seen = {
        "members": n_members,
        "actions": len(inputs),
        "plans": plans.shape[0],
        "horizon": plans.shape[1],
    }
    for key, value in sizes_seen.items():
        if doc.get(key) != value or isinstance(doc.get(key), bool):
            raise ValueError(
                f"mpc.{key} is {doc.get(key)!r} in policy.json, {value} in the weights and actions"
            )
    pessimism, scale = doc.get("pessimism", 0.0), doc.get("reward_scale", [0.0, 1.0])
    numbers = isinstance(scale, list) and len(scale) == 2
    numbers = numbers and all(
        isinstance(v, int | float) and not isinstance(v, bool) for v in [pessimism, *scale]
    )
    if not numbers:
        raise ValueError("mpc.pessimism must be a number and mpc.reward_scale two numbers")
    return MPCController(
        members=_as_float64(members),
        plans=plans,
        weights=checked_tensor(t, "mpc.weights", (plans.shape[1],)),
        action_inputs=np.asarray(inputs, np.float64),
        pessimism=float(pessimism),
        reward_scale=(float(scale[0]), float(scale[1])),
    )


def _member_tree(
    t: dict[str, np.ndarray], prefix: str, sizes: dict, connector: str, skip: bool, bridge: bool
) -> dict:
    """The member networks stored under ``prefix`` in the tensors ``t``, every shape checked against the
    chain of the recall's sizes (``sizes``: obs_dim z, action_dim a, width h, state_dim s) with a common
    member axis M and reward head width taken from the tensors. KeyError / ValueError on any mismatch."""
    z, a, h, s = sizes["z"], sizes["a"], sizes["h"], sizes["s"]
    first = t.get(f"{prefix}past.out.b")
    if first is None or first.ndim != 2 or not 1 <= first.shape[0] <= MAX_MEMBERS:
        raise KeyError(f"weights lack a valid {prefix + 'past.out.b'!r} (members, width)")
    n = first.shape[0]

    def conn(name: str, n_in: int, n_out: int) -> dict:
        p = f"{prefix}{name}."
        out: dict = {}
        if skip:
            out["lin"] = {"w": checked_tensor(t, p + "lin.w", (n, n_in, n_out))}
        if connector == "mlp":
            hid_b = t.get(p + "hid.b")
            if hid_b is None or hid_b.ndim != 2 or hid_b.shape[0] != n or hid_b.shape[1] < 1:
                raise KeyError(f"weights lack a valid {p + 'hid.b'!r}")
            width = hid_b.shape[1]
            out["hid"] = {
                "w": checked_tensor(t, p + "hid.w", (n, n_in, width)),
                "b": checked_tensor(t, p + "hid.b", (n, width)),
            }
            n_in = width
        out["out"] = {
            "w": checked_tensor(t, p + "out.w", (n, n_in, n_out)),
            "b": checked_tensor(t, p + "out.b", (n, n_out)),
        }
        return out

    tree = {
        "past": conn("past", h + z + a + 1, h),
        "present": conn("present", h + a, h),
        "future": conn("future", h + a, h),
    }
    if bridge:
        tree["bridge"] = conn("bridge", h, s)
        tree["expand"] = conn("expand", s, h)
    r_b = t.get(f"{prefix}reward.hid.b")
    if r_b is None or r_b.ndim != 2 or r_b.shape[0] != n or r_b.shape[1] < 1:
        raise KeyError(f"weights lack a valid {prefix + 'reward.hid.b'!r}")
    r = r_b.shape[1]
    tree["reward"] = {
        "hid": {
            "w": checked_tensor(t, f"{prefix}reward.hid.w", (n, h + a, r)),
            "b": checked_tensor(t, f"{prefix}reward.hid.b", (n, r)),
        },
        "out": {
            "w": checked_tensor(t, f"{prefix}reward.out.w", (n, r, 1)),
            "b": checked_tensor(t, f"{prefix}reward.out.b", (n, 1)),
        },
    }
    if skip:
        tree["reward"]["lin"] = {"w": checked_tensor(t, f"{prefix}reward.lin.w", (n, h + a, 1))}
    return tree


def _head(t: dict[str, np.ndarray], s: int, a: int) -> dict:
    """The controller network from its tensors, every shape checked against the chain S -> ... -> A."""
    head = {"mean": checked_tensor(t, "head.mean", (s,)), "std": checked_tensor(t, "head.std", (s,))}
    if not np.all(head["std"] > 0):
        raise ValueError("head.std must be positive")
    width = s
    if any(k.startswith("head.expand.") for k in t):
        hid = "head.expand.hid.b" in t
        out_b = t.get("head.expand.out.b")
        if out_b is None or out_b.ndim != 1:
            raise KeyError("weights lack a valid 'head.expand.out.b'")
        expand: dict = {}
        n_in = s
        if "head.expand.lin.w" in t:
            expand["lin"] = {"w": checked_tensor(t, "head.expand.lin.w", (s, out_b.shape[0]))}
        if hid:
            m = t["head.expand.hid.b"].shape[0]
            expand["hid"] = {
                "w": checked_tensor(t, "head.expand.hid.w", (s, m)),
                "b": checked_tensor(t, "head.expand.hid.b", (m,)),
            }
            n_in = m
        width = out_b.shape[0]
        expand["out"] = {
            "w": checked_tensor(t, "head.expand.out.w", (n_in, width)),
            "b": checked_tensor(t, "head.expand.out.b", (width,)),
        }
        head["expand"] = expand
    n_layers = len({k.split(".")[2] for k in t if k.startswith("head.layers.l")})
    if n_layers < 1:
        raise KeyError("weights lack the controller layers 'head.layers.l0...'")
    first_b = t.get("head.layers.l0.b")
    members = () if first_b is None or first_b.ndim != 2 else (first_b.shape[0],)  # an ensemble
    if members and not 2 <= members[0] <= MAX_ENSEMBLE:
        raise ValueError(f"an ensemble controller needs 2 to {MAX_ENSEMBLE} members, got {members[0]}")
    layers = {}
    for i in range(n_layers):
        b = t.get(f"head.layers.l{i}.b")
        if b is None or b.ndim != 1 + len(members) or b.shape[: len(members)] != members:
            raise KeyError(f"weights lack a valid 'head.layers.l{i}.b'")
        layers[f"l{i}"] = {
            "w": checked_tensor(t, f"head.layers.l{i}.w", (*members, width, b.shape[-1])),
            "b": checked_tensor(t, f"head.layers.l{i}.b", b.shape),
        }
        width = b.shape[-1]
    if width != a:
        raise ValueError(f"the controller network has {width} outputs for {a} actions")
    head["layers"] = layers
    if "head.pessimism" in t:
        if not members:
            raise ValueError("head.pessimism belongs to an ensemble controller only")
        head["pessimism"] = checked_tensor(t, "head.pessimism", (1,))
        if not head["pessimism"] >= 0:
            raise ValueError("head.pessimism must be at least 0")
    expected = {f"head.{k}" for k in flatten_tree(head)}
    extra = {k for k in t if k.startswith("head.")} - expected
    if extra:
        raise ValueError(f"unexpected controller weights {sorted(extra)}")
    return _as_float64(head)
