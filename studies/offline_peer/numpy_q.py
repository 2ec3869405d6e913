"""d3rlpy's discrete Q policies (DQN, DoubleDQN, DiscreteCQL, DiscreteBCQ) in NumPy: the greedy action of a
network that ``d3rlpy_run.py --export`` wrote, without torch, so that mpen's side (whose environment has no
torch) can act with it, e.g. through the model method's rollouts.

The networks are d3rlpy's defaults: per critic a ReLU encoder (Linear, ReLU, ...) and a linear head; the
value is the mean over critics. DiscreteBCQ also has an imitator of the logged actions and chooses, among
the actions whose imitation probability is at least ``flexibility`` times the most probable one's, the one
of highest value (as d3rlpy's ``inner_predict_best_action``)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
from frames import N_ACTIONS


def _layers(params: dict[str, np.ndarray], prefix: str) -> list[tuple[np.ndarray, np.ndarray]]:
    """The encoder's linear layers of one network (keys PREFIX_encoder._layers.I.weight), in order."""
    idx = sorted(
        int(k[len(prefix) + len("_encoder._layers.") :].split(".")[0])
        for k in params
        if k.startswith(prefix + "_encoder._layers.") and k.endswith(".weight")
    )
    return [
        (params[f"{prefix}_encoder._layers.{i}.weight"], params[f"{prefix}_encoder._layers.{i}.bias"])
        for i in idx
    ]


def forward(params: dict[str, np.ndarray], prefix: str, x: np.ndarray) -> np.ndarray:
    """One network's outputs (N, A) for inputs x (N, D): ReLU after every encoder layer, then the head."""
    h = np.asarray(x, np.float64)
    for w, b in _layers(params, prefix):
        h = np.maximum(h @ w.T + b, 0.0)
    return h @ params[f"{prefix}_fc.weight"].T + params[f"{prefix}_fc.bias"]


class QPolicy:
    """The greedy policy of an exported d3rlpy network: ``predict(x)`` as d3rlpy's ``algo.predict``."""

    def __init__(self, params: dict[str, np.ndarray], flexibility: float | None = None):
        self.params = {k: np.asarray(v, np.float64) for k, v in params.items()}
        self.critics = sorted({k.split(".")[1] for k in params if k.startswith("q.")})
        if not self.critics:
            raise ValueError("no Q network (keys q.CRITIC.*) among the exported parameters")
        self.flexibility = flexibility

    @classmethod
    def load(cls, path: str | Path) -> QPolicy:
        with np.load(path) as f:
            params = {k: f[k] for k in f.files if k != "flexibility"}
            flexibility = float(f["flexibility"]) if "flexibility" in f.files else None
        return cls(params, flexibility)

    def values(self, x: np.ndarray) -> np.ndarray:
        """(N, A) the mean over critics of their Q values."""
        return np.mean([forward(self.params, f"q.{c}.", x) for c in self.critics], axis=0)

    def predict(self, x: np.ndarray) -> np.ndarray:
        q = self.values(x)
        if self.flexibility is None:
            return q.argmax(axis=1)
        logits = forward(self.params, "imitator.", x)
        log_probs = logits - np.logaddexp.reduce(logits, axis=1, keepdims=True)
        mask = (log_probs - log_probs.max(axis=1, keepdims=True)) > np.log(self.flexibility)
        return ((q - q.min(axis=1, keepdims=True) + 1e-5) * mask).argmax(axis=1)


class _Frames:
    """What the model method's rollouts read of a policy's recall (``past``, ``action_dim``, ``normalize``)
    for a policy on k stacked frames of raw observations."""

    def __init__(self, k: int, n_actions: int):
        self.past, self.action_dim = k - 1, n_actions

    def normalize(self, raw: np.ndarray) -> np.ndarray:
        return np.asarray(raw, np.float64)  # d3rlpy's networks were trained on the raw observations


class RolloutPolicy:
    """A frame-stacking policy (``predict`` on the frames of ``frames.frames``) as
    :func:`mpen.rl.model_ope.rollout_values` steps a policy: ``net`` and ``choose`` on batched windows of
    the last k raw observations, the action before each, and their valid flags (oldest first)."""

    def __init__(self, policy, k: int, n_actions: int):
        if k < 1:
            raise ValueError(f"k must be at least 1, got {k}")
        self.policy, self.k, self.net = policy, k, _Frames(k, n_actions)

    def choose(
        self, p_obs: np.ndarray, p_prev: np.ndarray, p_valid: np.ndarray, raw: np.ndarray
    ) -> np.ndarray:
        w = self.k  # the window's rows t-k+1 .. t; row w-1-j is t-j, whose action is the one before row w-j
        parts = [p_obs[:, w - 1]]
        for j in range(1, self.k):
            ok = p_valid[:, w - 1 - j, None]
            parts += [p_obs[:, w - 1 - j] * ok, p_prev[:, w - j] * ok]
        return np.asarray(self.policy.predict(np.concatenate(parts, axis=1).astype(np.float32)), np.int64)


def log_actions(action_labels: Sequence) -> np.ndarray:
    """(N_ACTIONS,) the log's action index of each of d3rlpy's actions: d3rlpy acts by the label's value."""
    labels = [str(label) for label in action_labels]
    return np.array([labels.index(str(a)) for a in range(N_ACTIONS)])
