"""Model directories: ``config.json`` (every setting, format version, normalization, loss history, and the
provenance of :mod:`mpen.provenance`, which loading ignores) plus ``weights.safetensors`` (and, from ``mpen
fit``, ``metrics.csv`` and ``loss.png``). Loading never executes code: JSON and safetensors only, and a
weights file that is not a valid safetensors file (a planted pickle, a truncated file) is refused with a
clear error.

A model directory is untrusted input: both files are read only if they are regular files (a symbolic link
only to a file inside the directory) below a size limit, every size in config.json is bounded
(:mod:`mpen.deploy.limits`) and checked against the weight shapes, and the weights must be finite.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from safetensors import SafetensorError
from safetensors.numpy import load, save_file

from mpen.data.windows import Normalizer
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
from mpen.deploy.limits import MAX_ACTIONS, MAX_MEMBERS, MAX_WEIGHTS_BYTES
from mpen.models.mpen import MPENConfig
from mpen.provenance import provenance

FORMAT = "mpen-model"
FORMAT_VERSION = 1
WEIGHTS = "weights.safetensors"
CONFIG = "config.json"
METRICS = "metrics.csv"
LOSS_FIGURE = "loss.png"
OWN_FILES = (CONFIG, WEIGHTS, METRICS, LOSS_FIGURE)  # what a model directory may hold
MEMBERS = "forecast_members"  # the weights file's prefix of the forecast's networks (mpen fit --forecast)


@dataclass
class MPENModel:
    """A trained MPEN with everything recall needs: architecture, weights and input normalization."""

    config: MPENConfig
    params: dict
    obs_normalizer: Normalizer
    action_labels: list | None = None  # discrete action labels as in the data (index = one-hot position)
    reward_scale: tuple[float, float] = (0.0, 1.0)  # targets were (r - offset) / scale
    meta: dict = field(default_factory=dict)  # training settings, loss history, column names, ...
    forecast_members: dict | None = None  # ``mpen fit --forecast mean``: the weights of every restart
    # stacked (leading axis = restart); the reward forecast is their mean, the state stays ``params``'

    @property
    def discrete(self) -> bool:
        return self.action_labels is not None

    @property
    def n_forecast_members(self) -> int:
        """How many networks the reward forecast averages (1: the network of ``params`` alone)."""
        if self.forecast_members is None:
            return 1
        return int(np.shape(next(iter(flatten_tree(self.forecast_members).values())))[0])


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


def replace_problem(path: str | Path) -> str | None:
    """Why ``path`` may not be (re)written as a model directory (None: absent, empty, or a model directory
    holding only a model's own files)."""
    return dir_problem(Path(path), CONFIG, FORMAT, OWN_FILES)


def save_model(path: str | Path, model: MPENModel, extra_files: Mapping[str, bytes] | None = None) -> None:
    """Write a model directory atomically; ``extra_files``: more of a model's own files (metrics.csv,
    loss.png). Never replaces a directory that is not a model directory or holds other files (OutputError,
    checked again right before the rename)."""
    extra = dict(extra_files or {})
    unknown = set(extra) - set(OWN_FILES[2:])
    if unknown:
        raise ValueError(f"a model directory holds no {sorted(unknown)}")
    doc = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "mpen": model.config.to_dict(),
        "obs_normalizer": model.obs_normalizer.to_dict(),
        "action_labels": None if model.action_labels is None else np.asarray(model.action_labels).tolist(),
        "reward_scale": list(model.reward_scale),
        "forecast_members": model.n_forecast_members if model.forecast_members is not None else None,
        "meta": model.meta,
        "provenance": provenance(),  # never read back (mpen.provenance)
    }

    weights = flatten(model.params)
    if model.forecast_members is not None:
        weights |= flatten(model.forecast_members, f"{MEMBERS}.")

    def write(tmp: Path) -> None:
        save_file(weights, str(tmp / WEIGHTS))
        (tmp / CONFIG).write_text(json.dumps(doc, indent=2, allow_nan=False))
        for name, data in extra.items():
            (tmp / name).write_bytes(data)

    write_dir_atomically(Path(path), write, replace_problem)


def check_format(doc: dict, fmt: str, version: int, path: Path) -> None:
    if doc.get("format") != fmt:
        raise ModelFileError(f"{path} is not an {fmt} file (format {doc.get('format')!r})")
    if doc.get("format_version") != version:
        raise ModelFileError(
            f"{path} has format version {doc.get('format_version')!r}; this mpen reads version {version}"
        )


def load_weights(path: Path, inside: Path | None = None) -> dict:
    """Read a safetensors file (a regular file below MAX_WEIGHTS_BYTES) into a nested dict; anything else
    is refused without being executed."""
    data = read_bounded(path, "weights file", ModelFileError, MAX_WEIGHTS_BYTES, inside)
    try:
        return unflatten(load(data))
    except (SafetensorError, OSError, ValueError, TypeError, KeyError) as e:  # KeyError: an unknown dtype
        msg = " ".join(str(e).split())
        raise ModelFileError(f"weights file {path} is corrupt or not safetensors ({msg})") from None


def load_model(path: str | Path) -> MPENModel:
    """Read a model directory written by :func:`save_model` (refusing anything else, see the module doc)."""
    path = Path(path)
    if not path.is_dir():
        raise ModelFileError(f"model directory {path} not found")
    if not os.path.lexists(path / CONFIG) and os.path.lexists(path / "policy.json"):
        raise ModelFileError(
            f"{path} is a policy directory (written by mpen plan), not a model directory (mpen fit)"
        )
    doc = read_json(path / CONFIG, "model config", inside=path)
    check_format(doc, FORMAT, FORMAT_VERSION, path / CONFIG)
    try:
        cfg = MPENConfig.from_dict(doc["mpen"])
        norm = Normalizer.from_dict(doc["obs_normalizer"])
        reward_scale = tuple(float(v) for v in doc["reward_scale"])
        if len(reward_scale) != 2 or not (np.all(np.isfinite(reward_scale)) and reward_scale[1] > 0):
            raise ValueError("reward_scale must be [finite offset, finite positive scale]")
        if norm.mean.shape != (cfg.obs_dim,) or norm.std.shape != (cfg.obs_dim,):
            raise ValueError(f"normalization does not match obs_dim {cfg.obs_dim}")
        check_normalization(norm.mean, norm.std, cfg.obs_dim)
        labels = _action_labels(doc.get("action_labels"), cfg)
        meta = doc.get("meta", {})
        if not isinstance(meta, dict):
            raise ValueError("meta must be a JSON object")
        members = doc.get("forecast_members")
        if members is not None and not (
            isinstance(members, int) and not isinstance(members, bool) and 2 <= members <= MAX_MEMBERS
        ):
            raise ValueError(f"forecast_members must be null or an integer in 2..{MAX_MEMBERS}")
    except (KeyError, TypeError, ValueError, AttributeError) as e:
        msg = " ".join(str(e).split())
        raise ModelFileError(f"model config {path / CONFIG} is incomplete or invalid ({msg})") from None
    params = load_weights(path / WEIGHTS, inside=path)
    stacked = params.pop(MEMBERS, None)
    _check_shapes(params, cfg, path)
    if (stacked is None) != (members is None):
        raise ModelFileError(f"weights in {path} and its config.json disagree on the forecast's networks")
    if stacked is not None:
        _check_shapes(stacked, cfg, path, lead=(members,))
    return MPENModel(cfg, params, norm, labels, reward_scale, meta, stacked)


def _action_labels(labels, cfg: MPENConfig) -> list | None:
    """None (continuous actions) or one distinct integer or string label per one-hot input."""
    if labels is None:
        return None
    if not isinstance(labels, list) or not all(isinstance(v, int | str) for v in labels):
        raise ValueError("action_labels must be null or a list of integers or strings")
    if len(labels) != cfg.action_dim or not 2 <= len(labels) <= MAX_ACTIONS:
        raise ValueError(
            f"{len(labels)} action_labels for {cfg.action_dim} action inputs (and 2 to {MAX_ACTIONS} labels)"
        )
    if len({(type(k), k) for k in (label_key(v) for v in labels)}) != len(labels):
        raise ValueError("action_labels must be distinct")
    return labels


def _check_shapes(params: dict, cfg: MPENConfig, path: Path, lead: tuple[int, ...] = ()) -> None:
    """Exactly the tensors of the config's architecture (abstract shapes: nothing is allocated), each with
    the leading axes ``lead`` (stacked networks), finite."""
    import jax

    from mpen.models.mpen import init_params

    want = jax.eval_shape(lambda: init_params(jax.random.PRNGKey(0), cfg))
    want_shapes = {k: (*lead, *v.shape) for k, v in flatten_tree(want).items()}
    got = flatten_tree(params)
    got_shapes = {k: tuple(np.shape(v)) for k, v in got.items()}
    if want_shapes != got_shapes:
        raise ModelFileError(f"weights in {path} do not match the architecture in its config.json")
    for k, v in got.items():
        if not np.issubdtype(v.dtype, np.floating) or not np.all(np.isfinite(v)):
            raise ModelFileError(f"weights in {path} hold NaN, inf or non-float values ({k})")
