"""Model directories: ``config.json`` (every setting, format version, normalization, loss history) plus
``weights.safetensors``. Loading never executes code: JSON and safetensors only, and a weights file that is
not a valid safetensors file (a planted pickle, a truncated file) is refused with a clear error.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from safetensors import SafetensorError
from safetensors.numpy import load_file, save_file

from mpen.data.windows import Normalizer
from mpen.files import ModelFileError, flatten_tree, read_json, write_dir_atomically
from mpen.models.mpen import MPENConfig

FORMAT = "mpen-model"
FORMAT_VERSION = 1
WEIGHTS = "weights.safetensors"
CONFIG = "config.json"


@dataclass
class MPENModel:
    """A trained MPEN with everything recall needs: architecture, weights and input normalization."""

    config: MPENConfig
    params: dict
    obs_normalizer: Normalizer
    action_labels: list | None = None  # discrete action labels as in the data (index = one-hot position)
    reward_scale: tuple[float, float] = (0.0, 1.0)  # targets were (r - offset) / scale
    meta: dict = field(default_factory=dict)  # training settings, loss history, column names, ...

    @property
    def discrete(self) -> bool:
        return self.action_labels is not None


def flatten(params: dict, prefix: str = "") -> dict[str, np.ndarray]:
    """Nested dict of arrays -> {"a.b.c": float32 array}, as stored in weights.safetensors."""
    return {
        k: np.ascontiguousarray(np.asarray(v, dtype=np.float32))
        for k, v in flatten_tree(params, prefix).items()
    }


def unflatten(flat: dict[str, np.ndarray]) -> dict:
    out: dict = {}
    for name, v in flat.items():
        node = out
        *path, leaf = name.split(".")
        for p in path:
            node = node.setdefault(p, {})
        node[leaf] = v
    return out


def save_model(path: str | Path, model: MPENModel) -> None:
    """Write a model directory atomically."""
    doc = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "mpen": model.config.to_dict(),
        "obs_normalizer": model.obs_normalizer.to_dict(),
        "action_labels": None if model.action_labels is None else np.asarray(model.action_labels).tolist(),
        "reward_scale": list(model.reward_scale),
        "meta": model.meta,
    }

    def write(tmp: Path) -> None:
        save_file(flatten(model.params), str(tmp / WEIGHTS))
        (tmp / CONFIG).write_text(json.dumps(doc, indent=2))

    write_dir_atomically(Path(path), write)


def check_format(doc: dict, fmt: str, version: int, path: Path) -> None:
    if doc.get("format") != fmt:
        raise ModelFileError(f"{path} is not an {fmt} file (format {doc.get('format')!r})")
    if doc.get("format_version") != version:
        raise ModelFileError(
            f"{path} has format version {doc.get('format_version')!r}; this mpen reads version {version}"
        )


def load_weights(path: Path) -> dict:
    """Read a safetensors file into a nested dict; anything else is refused without being executed."""
    try:
        return unflatten(load_file(str(path)))
    except FileNotFoundError:
        raise ModelFileError(f"weights file {path} not found") from None
    except (SafetensorError, OSError, ValueError) as e:
        raise ModelFileError(f"weights file {path} is corrupt or not safetensors ({e})") from None


def load_model(path: str | Path) -> MPENModel:
    """Read a model directory written by :func:`save_model`."""
    path = Path(path)
    if not path.is_dir():
        raise ModelFileError(f"model directory {path} not found")
    doc = read_json(path / CONFIG, "model config")
    check_format(doc, FORMAT, FORMAT_VERSION, path / CONFIG)
    try:
        cfg = MPENConfig.from_dict(doc["mpen"])
        norm = Normalizer.from_dict(doc["obs_normalizer"])
        reward_scale = tuple(float(v) for v in doc["reward_scale"])
        if len(reward_scale) != 2 or not reward_scale[1] > 0:
            raise ValueError("reward_scale must be [offset, positive scale]")
        if norm.mean.shape != (cfg.obs_dim,) or norm.std.shape != (cfg.obs_dim,):
            raise ValueError(f"normalization does not match obs_dim {cfg.obs_dim}")
        if not (np.all(np.isfinite(norm.mean)) and np.all(norm.std > 0)):
            raise ValueError("normalization must be finite with positive std")
    except (KeyError, TypeError, ValueError) as e:
        raise ModelFileError(f"model config {path / CONFIG} is incomplete or invalid ({e})") from None
    params = load_weights(path / WEIGHTS)
    _check_shapes(params, cfg, path)
    return MPENModel(cfg, params, norm, doc.get("action_labels"), reward_scale, doc.get("meta", {}))


def _check_shapes(params: dict, cfg: MPENConfig, path: Path) -> None:
    import jax

    from mpen.models.mpen import init_params

    want = jax.eval_shape(lambda: init_params(jax.random.PRNGKey(0), cfg))
    want_shapes = {k: tuple(v.shape) for k, v in flatten_tree(want).items()}
    got_shapes = {k: tuple(np.shape(v)) for k, v in flatten_tree(params).items()}
    if want_shapes != got_shapes:
        raise ModelFileError(f"weights in {path} do not match the architecture in its config.json")
