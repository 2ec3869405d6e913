"""d3rlpy's discrete Q policies (DQN, DoubleDQN, DiscreteCQL, DiscreteBCQ) in NumPy: the greedy action of a
network that ``d3rlpy_run.py --export`` wrote, without torch, so that mpen's side (whose environment has no
torch) can act with it, e.g. through the model method's rollouts.

The networks are d3rlpy's defaults: per critic a ReLU encoder (Linear, ReLU, ...) and a linear head; the
value is the mean over critics. DiscreteBCQ also has an imitator of the logged actions and chooses, among
the actions whose imitation probability is at least ``flexibility`` times the most probable one's, the one
of highest value (as d3rlpy's ``inner_predict_best_action``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np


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
