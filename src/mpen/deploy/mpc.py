"""Model-predictive control through an MPEN, in float64 NumPy: the controller of ``mpen plan --method mpc``.

At every step each of the controller's networks (the model's forecast members, or its own network) encodes
the recall window into its state and forecasts the rewards of every candidate plan, a sequence of H controller
actions; a plan's score is the sum of its forecast rewards weighted by ``weights`` (gamma^h), in reward units,
averaged over the networks less ``pessimism`` times their standard deviation. The first action of the best
plan is applied, and the next step plans anew (a receding horizon). With the plans "each action once, then
the rest action" this is one step of policy improvement on resting, re-planned at every step.

No JAX: the deployable policy (:mod:`mpen.deploy.policy`) runs it on a plant's computer. The member networks
are
stored with a leading member axis on every weight (M, ...), as ``forecast_members`` of a model are.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from mpen.deploy.connectors import connector as _connector
from mpen.deploy.controllers import Controller, Layout, as_float64, checked_tensor, no_extra, read_connector
from mpen.deploy.files import flatten_tree
from mpen.deploy.limits import MAX_LAGS, MAX_MEMBERS

MAX_MPC_WORK = 2_000_000  # members x plans x horizon: the network steps of one decision
# the parts of a network an mpc controller keeps (bridge and expand exist when the width differs from S)
PARTS = ("past", "present", "future", "reward", "bridge", "expand")


def _reward(p: dict, s: np.ndarray, a: np.ndarray) -> np.ndarray:
    """The reward heads g(s, a) of M networks: s (M, B, h), a (M, B, A) -> (M, B)."""
    x = np.concatenate([s, a], axis=-1)
    out = np.tanh(x @ p["hid"]["w"] + p["hid"]["b"][:, None]) @ p["out"]["w"] + p["out"]["b"][:, None]
    if "lin" in p:
        out = out + x @ p["lin"]["w"]
    return out[..., 0]


@dataclass(frozen=True)
class MPCController(Controller):
    """Receding-horizon control among candidate plans, scored by the forecasts of M MPEN networks.

    members: MPEN weights (float64) with a leading member axis; plans (C, H): controller action indices;
    weights (H,): the weight of each forecast reward; action_inputs (K, A): the MPEN's action input of each
    controller action (one-hot rows for action labels, the action set's rows for continuous actions);
    reward_scale (offset, scale): the networks forecast (r - offset) / scale."""

    members: dict
    plans: np.ndarray
    weights: np.ndarray
    action_inputs: np.ndarray
    pessimism: float = 0.0
    reward_scale: tuple[float, float] = (0.0, 1.0)

    kind: ClassVar[str] = "mpc"
    prefixes: ClassVar[tuple[str, ...]] = ("mpc.",)
    reads_window: ClassVar[bool] = True

    def __post_init__(self) -> None:
        plans = np.asarray(self.plans)
        k = len(self.action_inputs)
        if plans.ndim != 2 or plans.shape[0] < 1 or not 1 <= plans.shape[1] <= MAX_LAGS + 1:
            raise ValueError(f"plans must have shape (C, H) with C >= 1 and 1 <= H <= {MAX_LAGS + 1:,}")
        if not np.issubdtype(plans.dtype, np.integer) or plans.min() < 0 or plans.max() >= k:
            raise ValueError(f"plans must hold action indices in [0, {k})")
        w = np.asarray(self.weights, np.float64)
        if w.shape != (plans.shape[1],) or not np.all(np.isfinite(w)) or np.any(w < 0) or not w.any():
            raise ValueError(f"weights must be {plans.shape[1]} finite numbers >= 0, not all zero")
        if not (np.isfinite(self.pessimism) and self.pessimism >= 0):
            raise ValueError(f"pessimism must be finite and >= 0, got {self.pessimism}")
        offset, scale = self.reward_scale
        if not (np.isfinite(offset) and np.isfinite(scale) and scale > 0):
            raise ValueError("reward_scale must be a finite offset and a finite positive scale")
        if not 1 <= self.n_members <= MAX_MEMBERS:
            raise ValueError(f"an mpc controller needs 1 to {MAX_MEMBERS} networks, got {self.n_members}")
        if self.n_members * plans.size > MAX_MPC_WORK:
            raise ValueError(
                f"{self.n_members} networks x {plans.shape[0]:,} plans x {plans.shape[1]} steps exceed "
                f"{MAX_MPC_WORK:,} network steps a decision"
            )
        object.__setattr__(self, "plans", plans.astype(np.int64))
        object.__setattr__(self, "weights", w)

    @property
    def n_members(self) -> int:
        return int(self.members["past"]["out"]["b"].shape[0])

    @property
    def horizon(self) -> int:
        return int(self.plans.shape[1])

    def states(self, obs: np.ndarray, prev_action: np.ndarray, valid: np.ndarray) -> np.ndarray:
        """Every network's state (M, N, S) for N normalized recall windows: obs (N, P+1, Z), prev_action
        (N, P+1, A), valid (N, P+1) (the windows of :class:`mpen.deploy.policy.StateFilter`)."""
        m = self.members
        n_members, n = self.n_members, obs.shape[0]
        h = np.zeros((n_members, n, m["past"]["out"]["b"].shape[1]))
        inputs = np.concatenate([obs, prev_action, valid[..., None]], axis=-1)  # (N, P+1, Z + A + 1)
        for k in range(inputs.shape[1]):
            x = np.broadcast_to(inputs[None, :, k], (n_members, n, inputs.shape[-1]))
            h = _connector(m["past"], np.concatenate([h, x], axis=-1))
        return _connector(m["bridge"], h) if "bridge" in m else h

    def forecasts(self, obs: np.ndarray, prev_action: np.ndarray, valid: np.ndarray) -> np.ndarray:
        """Every network's forecast rewards (M, N, C, H) of every plan, in reward units."""
        m = self.members
        s0 = self.states(obs, prev_action, valid)
        u = _connector(m["expand"], s0) if "expand" in m else s0  # (M, N, h)
        n_members, n, c = u.shape[0], u.shape[1], len(self.plans)
        s = np.repeat(u[:, :, None], c, axis=2).reshape(n_members, n * c, -1)
        out = np.empty((n_members, n * c, self.horizon))
        for k in range(self.horizon):
            a = self.action_inputs[self.plans[:, k]]  # (C, A)
            a = np.broadcast_to(a[None, None], (n_members, n, c, a.shape[-1])).reshape(n_members, n * c, -1)
            out[..., k] = _reward(m["reward"], s, a)
            if k + 1 < self.horizon:
                s = _connector(m["present" if k == 0 else "future"], np.concatenate([s, a], axis=-1))
        offset, scale = self.reward_scale
        return (out * scale + offset).reshape(n_members, n, c, self.horizon)

    def scores(self, obs: np.ndarray, prev_action: np.ndarray, valid: np.ndarray) -> np.ndarray:
        """Every plan's score (N, C): the weighted forecast sum, the networks' mean less ``pessimism``
        standard deviations."""
        sums = self.forecasts(obs, prev_action, valid) @ self.weights  # (M, N, C)
        if self.n_members == 1 or not self.pessimism:
            return sums.mean(0)
        return sums.mean(0) - self.pessimism * sums.std(0)

    def choose(self, obs: np.ndarray, prev_action: np.ndarray, valid: np.ndarray) -> np.ndarray:
        """The controller action (N,) for N recall windows: the first action of the best-scored plan."""
        return self.plans[np.argmax(self.scores(obs, prev_action, valid), axis=1), 0]

    def choose_windows(self, obs: np.ndarray, prev_action: np.ndarray, valid: np.ndarray) -> np.ndarray:
        return self.choose(obs, prev_action, valid)

    def check(self, state_dim: int, action_dim: int, n_actions: int) -> None:
        if self.action_inputs.shape != (n_actions, action_dim):
            raise ValueError("the mpc controller's action inputs must be one row per action of the policy")

    def tensors(self) -> dict[str, np.ndarray]:
        out = {
            f"mpc.members.{k}": np.ascontiguousarray(v, np.float64)
            for k, v in flatten_tree(self.members).items()
        }
        out["mpc.plans"] = np.ascontiguousarray(self.plans, np.int64)
        out["mpc.weights"] = np.ascontiguousarray(self.weights, np.float64)
        return out

    def settings(self) -> dict:
        return {
            "mpc": {
                "members": self.n_members,
                "actions": len(self.action_inputs),
                "plans": len(self.plans),
                "horizon": self.horizon,
                "pessimism": float(self.pessimism),
                "reward_scale": [float(v) for v in self.reward_scale],
            }
        }

    @classmethod
    def read(cls, doc: dict, t: dict[str, np.ndarray], layout: Layout) -> MPCController:
        """The controller from policy.json's "mpc" and the tensors "mpc.*", its sizes checked both ways."""
        if layout.controller_input != "state":
            raise ValueError("an mpc controller reads the recall window (controller_input: state)")
        settings = doc.get("mpc")
        if not isinstance(settings, dict):
            raise KeyError("an mpc policy needs its 'mpc' settings")
        members = _member_tree(t, "mpc.members.", layout)
        expected = {f"mpc.members.{k}" for k in flatten_tree(members)} | {"mpc.plans", "mpc.weights"}
        no_extra(t, "mpc.", expected, "mpc")
        plans = t.get("mpc.plans")
        if plans is None or plans.ndim != 2 or not np.issubdtype(plans.dtype, np.integer):
            raise KeyError("weights lack a valid 'mpc.plans' (plans, horizon) of action indices")
        inputs = layout.action_inputs
        sizes_seen = {
            "members": members["past"]["out"]["b"].shape[0],
            "actions": len(inputs),
            "plans": plans.shape[0],
            "horizon": plans.shape[1],
        }
        for key, value in sizes_seen.items():
            if settings.get(key) != value or isinstance(settings.get(key), bool):
                raise ValueError(
                    f"mpc.{key} is {settings.get(key)!r} in policy.json, {value} in the weights and actions"
                )
        pessimism, scale = settings.get("pessimism", 0.0), settings.get("reward_scale", [0.0, 1.0])
        numbers = isinstance(scale, list) and len(scale) == 2
        numbers = numbers and all(
            isinstance(v, int | float) and not isinstance(v, bool) for v in [pessimism, *scale]
        )
        if not numbers:
            raise ValueError("mpc.pessimism must be a number and mpc.reward_scale two numbers")
        return cls(
            members=as_float64(members),
            plans=plans,
            weights=checked_tensor(t, "mpc.weights", (plans.shape[1],)),
            action_inputs=np.asarray(inputs, np.float64),
            pessimism=float(pessimism),
            reward_scale=(float(scale[0]), float(scale[1])),
        )


def _member_tree(t: dict[str, np.ndarray], prefix: str, layout: Layout) -> dict:
    """The member networks stored under ``prefix`` in the tensors ``t``, every shape checked against the
    chain of the recall's sizes (``layout``: obs_dim z, action_dim a, width h, state_dim s, the connector)
    with a common member axis M and reward head width taken from the tensors. KeyError / ValueError on any
    mismatch."""
    z, a, h, s = layout.z, layout.a, layout.h, layout.s
    first = t.get(f"{prefix}past.out.b")
    if first is None or first.ndim != 2 or not 1 <= first.shape[0] <= MAX_MEMBERS:
        raise KeyError(f"weights lack a valid {prefix + 'past.out.b'!r} (members, width)")
    n = first.shape[0]

    def conn(name: str, n_in: int, n_out: int) -> dict:
        return read_connector(t, f"{prefix}{name}", n_in, n_out, layout.connector, layout.skip, (n,))

    tree = {
        "past": conn("past", h + z + a + 1, h),
        "present": conn("present", h + a, h),
        "future": conn("future", h + a, h),
    }
    if layout.bridge:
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
    if layout.skip:
        tree["reward"]["lin"] = {"w": checked_tensor(t, f"{prefix}reward.lin.w", (n, h + a, 1))}
    return tree


CANDIDATES = ("nudge", "held", "both")


def check_candidates(kind: str) -> None:
    if kind not in CANDIDATES:
        raise ValueError(f"mpc candidates must be one of {', '.join(CANDIDATES)}, got {kind!r}")


def candidate_plans(kind: str, n_actions: int, horizon: int, rest: int | None) -> np.ndarray:
    """The plans (C, H) of controller action indices: "held" (action k at every step), "nudge" (action k,
    then ``rest``), or "both" (held, then nudge, without the duplicate plan of resting throughout)."""
    check_candidates(kind)
    actions = np.arange(n_actions, dtype=np.int64)
    held = np.repeat(actions[:, None], horizon, axis=1)
    if kind == "held":
        return held
    assert rest is not None
    nudge = np.full((n_actions, horizon), rest, np.int64)
    nudge[:, 0] = actions
    if kind == "nudge":
        return nudge
    return np.concatenate([held, np.delete(nudge, rest, axis=0)]) if horizon > 1 else held
