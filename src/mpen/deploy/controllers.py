"""The controllers of a deployable policy, in float64 NumPy: each chooses an action index from the recalled
state (or, for model-predictive control, :mod:`mpen.deploy.mpc`, from the recall window), and each writes and
reads its own part of a policy directory.

A controller has a ``kind`` (policy.json's "controller"), chooses among ``n_actions`` actions, and has
``tensors()`` (its weights, named as in weights.safetensors), ``settings()`` (what policy.json holds beside
"controller") and ``read(doc, tensors, layout)`` (the inverse, every shape and value checked: the directory is
untrusted input). Adding a kind is one class here (or in its own module) and one entry in
:data:`mpen.deploy.policy.CONTROLLER_TYPES`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from mpen.deploy.connectors import connector as _connector
from mpen.deploy.files import flatten_tree
from mpen.deploy.limits import MAX_ACTIONS, MAX_TABLE_STATES
from mpen.rl.discretize import bin_index

CONTROLLER_INPUTS = ("state", "state+observation")
MAX_ENSEMBLE = 64  # members of an ensemble controller network


class PolicyInputError(ValueError):
    """An observation or action given to a policy or filter that it cannot use."""


def checked_tensor(t: dict, name: str, shape: tuple) -> np.ndarray:
    """The tensor ``name`` of ``t`` with exactly ``shape`` and finite values (KeyError / ValueError)."""
    if name not in t:
        raise KeyError(f"weights lack {name!r}")
    a = t[name]
    if a.shape != shape:
        raise ValueError(f"{name} has shape {a.shape}, expected {shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} holds NaN or inf")
    return a


def as_float64(tree: dict) -> dict:
    """A nested dict of arrays with every leaf as a float64 NumPy array."""
    return {
        k: as_float64(v) if isinstance(v, dict) else np.asarray(v, dtype=np.float64) for k, v in tree.items()
    }


def read_connector(
    t: dict, prefix: str, n_in: int, n_out: int, connector: str, skip: bool, members: tuple[int, ...] = ()
) -> dict:
    """One MPEN connector stored under ``prefix`` ("recall.past", "mpc.members.future", ...): a linear skip
    where ``skip``, a hidden layer of any width where ``connector`` is "mlp", and the output layer, every
    shape checked for ``n_in`` -> ``n_out`` with the leading ``members`` axes (none, or (M,) for several
    networks stored together). KeyError / ValueError on any mismatch."""
    lead = tuple(members)
    out: dict = {}
    if skip:
        out["lin"] = {"w": checked_tensor(t, f"{prefix}.lin.w", (*lead, n_in, n_out))}
    if connector == "mlp":
        hid_b = t.get(f"{prefix}.hid.b")
        if (
            hid_b is None
            or hid_b.ndim != 1 + len(lead)
            or hid_b.shape[: len(lead)] != lead
            or hid_b.shape[-1] < 1
        ):
            raise KeyError(f"weights lack a valid {prefix + '.hid.b'!r}")
        width = hid_b.shape[-1]
        out["hid"] = {
            "w": checked_tensor(t, f"{prefix}.hid.w", (*lead, n_in, width)),
            "b": checked_tensor(t, f"{prefix}.hid.b", (*lead, width)),
        }
        n_in = width
    out["out"] = {
        "w": checked_tensor(t, f"{prefix}.out.w", (*lead, n_in, n_out)),
        "b": checked_tensor(t, f"{prefix}.out.b", (*lead, n_out)),
    }
    return out


def no_extra(t: dict, prefix: str, expected: set[str], what: str) -> None:
    """ValueError when ``t`` holds a tensor under ``prefix`` that is not in ``expected``."""
    extra = {k for k in t if k.startswith(prefix)} - expected
    if extra:
        raise ValueError(f"unexpected {what} weights {sorted(extra)}")


@dataclass(frozen=True)
class Layout:
    """What a controller is read against: the recall's sizes (obs_dim z, action_dim a, width h, state_dim s),
    its connector ("linear" or "mlp", ``skip``: a linear skip, ``bridge``: a width-to-state layer), the
    number of actions the controller chooses among, the MPEN's input of each (K, A), whether they are action
    labels, and policy.json's "controller_input"."""

    z: int
    a: int
    h: int
    s: int
    connector: str
    skip: bool
    bridge: bool
    n_actions: int
    action_inputs: np.ndarray
    labelled: bool
    controller_input: str = "state"


class Controller:
    """The interface every controller has (see the module docstring)."""

    kind: ClassVar[str]
    prefixes: ClassVar[tuple[str, ...]]  # the names of its tensors begin with these (no other tensor is read)
    reads_window: ClassVar[bool] = False  # True: chooses from the recall window, not from the state

    @property
    def needs_observation(self) -> bool:
        """True: the controller sees the current (normalized) observation beside the state."""
        return False

    def choose_states(self, states: np.ndarray, observations: np.ndarray | None = None) -> np.ndarray:
        """Action indices (N,) for MPEN states (N, S) (and the normalized observations (N, Z) they were
        recalled at, for a controller that sees them)."""
        raise NotImplementedError

    def choose_windows(self, obs: np.ndarray, prev_action: np.ndarray, valid: np.ndarray) -> np.ndarray:
        """Action indices (N,) for N recall windows (controllers with ``reads_window``)."""
        raise NotImplementedError

    def check(self, state_dim: int, action_dim: int, n_actions: int) -> None:
        """ValueError when the controller does not fit a policy of these sizes."""

    def tensors(self) -> dict[str, np.ndarray]:
        raise NotImplementedError

    def settings(self) -> dict:
        """policy.json's keys for this controller beside "controller" (none by default)."""
        return {}


@dataclass(frozen=True)
class TableController(Controller):
    """A grid over the state (``edges`` (K, B-1) inner bin edges on K <= S axes of the rotated, centred state:
    :func:`mpen.rl.discretize.bin_index`) and a policy table (B**K,) of action indices per cell, with the
    planned model's Q values (B**K, A) when known."""

    edges: np.ndarray
    center: np.ndarray
    rotation: np.ndarray
    table: np.ndarray
    q: np.ndarray | None = None

    kind: ClassVar[str] = "table"
    prefixes: ClassVar[tuple[str, ...]] = ("grid.", "table.")

    @property
    def n_states(self) -> int:
        return len(self.table)

    def cells(self, states: np.ndarray) -> np.ndarray:
        """The grid cells of states (N, S)."""
        return np.asarray(bin_index(np.asarray(states, np.float64), self.edges, self.center, self.rotation))

    def choose_states(self, states: np.ndarray, observations: np.ndarray | None = None) -> np.ndarray:
        return np.asarray(self.table[self.cells(states)], np.int64)

    def tensors(self) -> dict[str, np.ndarray]:
        out = {
            "grid.edges": np.ascontiguousarray(self.edges, np.float64),
            "grid.center": np.ascontiguousarray(self.center, np.float64),
            "grid.rotation": np.ascontiguousarray(self.rotation, np.float64),
            "table.policy": np.ascontiguousarray(self.table, np.int64),
        }
        if self.q is not None:
            out["table.q"] = np.ascontiguousarray(self.q, np.float64)
        return out

    @classmethod
    def read(cls, doc: dict, t: dict[str, np.ndarray], layout: Layout) -> TableController:
        s, n_out = layout.s, layout.n_actions
        edges = t.get(
            "grid.edges"
        )  # (K, B-1): K = S, or the K leading axes of the rotation (table.components)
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
        no_extra(t, "grid.", {"grid.edges", "grid.center", "grid.rotation"}, "grid")
        no_extra(t, "table.", {"table.policy", "table.q"}, "table")
        return cls(
            edges=edges.astype(np.float64),
            center=checked_tensor(t, "grid.center", (s,)).astype(np.float64),
            rotation=checked_tensor(t, "grid.rotation", (s, k)).astype(np.float64),
            table=table.astype(np.int64),
            q=None if q is None else q.astype(np.float64),
        )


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
class NetworkController(Controller):
    """A network on the state (a Q network or a policy network, :func:`head_outputs`): the action of its
    largest output. ``inputs``: what it sees, "state" or "state+observation" (the state and the current
    observation, normalized, side by side)."""

    head: dict
    inputs: str = "state"

    kind: ClassVar[str] = "network"
    prefixes: ClassVar[tuple[str, ...]] = ("head.",)

    def __post_init__(self) -> None:
        if self.inputs not in CONTROLLER_INPUTS:
            raise ValueError(
                f"controller_input must be one of {', '.join(CONTROLLER_INPUTS)} (a table: state)"
            )

    @property
    def needs_observation(self) -> bool:
        return self.inputs == "state+observation"

    def choose_states(self, states: np.ndarray, observations: np.ndarray | None = None) -> np.ndarray:
        x = np.asarray(states, np.float64)
        if self.needs_observation:
            if observations is None:
                raise PolicyInputError("this policy's controller needs the observation beside the state")
            x = np.concatenate([x, observations], axis=-1)
        return np.argmax(head_outputs(self.head, x), axis=-1).astype(np.int64)

    def tensors(self) -> dict[str, np.ndarray]:
        return {f"head.{k}": np.ascontiguousarray(v, np.float64) for k, v in flatten_tree(self.head).items()}

    def settings(self) -> dict:
        return {"controller_input": self.inputs} if self.inputs != "state" else {}

    @classmethod
    def read(cls, doc: dict, t: dict[str, np.ndarray], layout: Layout) -> NetworkController:
        seen = layout.controller_input
        width = layout.s + (layout.z if seen == "state+observation" else 0)
        return cls(head=_read_head(t, width, layout.n_actions), inputs=seen)


def _read_head(t: dict[str, np.ndarray], s: int, a: int) -> dict:
    """The controller network from its tensors, every shape checked against the chain S -> ... -> A."""
    head = {"mean": checked_tensor(t, "head.mean", (s,)), "std": checked_tensor(t, "head.std", (s,))}
    if not np.all(head["std"] > 0):
        raise ValueError("head.std must be positive")
    width = s
    if any(k.startswith("head.expand.") for k in t):
        head["expand"], width = _read_expand(t, s)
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
    no_extra(t, "head.", {f"head.{k}" for k in flatten_tree(head)}, "controller")
    return as_float64(head)


def _read_expand(t: dict[str, np.ndarray], s: int) -> tuple[dict, int]:
    """The controller network's expand connector (the MPEN's expand layer) and its output width."""
    out_b = t.get("head.expand.out.b")
    if out_b is None or out_b.ndim != 1:
        raise KeyError("weights lack a valid 'head.expand.out.b'")
    expand: dict = {}
    n_in = s
    if "head.expand.lin.w" in t:
        expand["lin"] = {"w": checked_tensor(t, "head.expand.lin.w", (s, out_b.shape[0]))}
    if "head.expand.hid.b" in t:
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
    return expand, width


@dataclass(frozen=True)
class LinearController(Controller):
    """A linear regulator on the recalled state (``mpen plan --method lqr``): the force
    ``u = -gain @ s + bias``; the action of the largest of ``forces`` where u > 0, of the smallest where
    u <= 0, and the action of the smallest |force| where ``|u| < deadband`` (the rule of the experiments'
    agent, :func:`mpen.stages.lqr.linear_action`). ``forces`` (A,): each action's input value."""

    gain: np.ndarray  # (S,)
    bias: float
    forces: np.ndarray  # (A,) distinct
    deadband: float

    kind: ClassVar[str] = "lqr"
    prefixes: ClassVar[tuple[str, ...]] = ("lqr.",)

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

    def choose_states(self, states: np.ndarray, observations: np.ndarray | None = None) -> np.ndarray:
        return self.choose(states)

    def check(self, state_dim: int, action_dim: int, n_actions: int) -> None:
        if self.gain.shape != (state_dim,) or self.forces.shape != (n_actions,):
            raise ValueError("the lqr controller needs one gain per state dimension and one value per action")

    def tensors(self) -> dict[str, np.ndarray]:
        return {
            "lqr.gain": np.ascontiguousarray(self.gain, np.float64),
            "lqr.forces": np.ascontiguousarray(self.forces, np.float64),
            "lqr.bias": np.asarray([self.bias], np.float64),
            "lqr.deadband": np.asarray([self.deadband], np.float64),
        }

    @classmethod
    def read(cls, doc: dict, t: dict[str, np.ndarray], layout: Layout) -> LinearController:
        """The regulator from the tensors "lqr.*": gain (S,), action values (A,), bias and dead band (1,)
        each, finite; no other "lqr." tensors."""
        if layout.controller_input != "state" or not layout.labelled:
            raise ValueError(
                "an lqr controller acts on the state (controller_input: state) among action labels"
            )
        no_extra(t, "lqr.", {"lqr.gain", "lqr.forces", "lqr.bias", "lqr.deadband"}, "lqr")
        return cls(
            gain=checked_tensor(t, "lqr.gain", (layout.s,)),
            bias=float(checked_tensor(t, "lqr.bias", (1,))[0]),
            forces=checked_tensor(t, "lqr.forces", (layout.n_actions,)),
            deadband=float(checked_tensor(t, "lqr.deadband", (1,))[0]),
        )
