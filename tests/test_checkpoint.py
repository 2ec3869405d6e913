"""Tests for model directories: round trip, refusal of planted/corrupt/mismatched files, atomic writes."""

from __future__ import annotations

import json
import os
import pickle
from pathlib import Path

import jax
import numpy as np
import pytest

from mpen.data.windows import Normalizer
from mpen.deploy import files
from mpen.models import checkpoint as ck
from mpen.models.checkpoint import CONFIG, WEIGHTS, ModelFileError, MPENModel, load_model, save_model
from mpen.models.mpen import MPENConfig, init_params

CFG = MPENConfig(obs_dim=3, action_dim=3, past=3, future=4, state_dim=2, hidden_dim=4, connector="mlp")


@pytest.fixture(scope="module")
def model() -> MPENModel:
    params = jax.tree.map(np.asarray, jax.jit(init_params, static_argnums=1)(jax.random.PRNGKey(0), CFG))
    rng = np.random.default_rng(0)
    params = jax.tree.map(lambda x: rng.normal(size=x.shape).astype(np.float32), params)
    norm = Normalizer(np.array([0.1, -2.0, 3.5]), np.array([1.5, 0.25, 1.0]))
    meta = {
        "train_loss": [0.5, 0.25],
        "best_epoch": 1,
        "columns": ["x", "x_dot", "theta"],
        "nested": {"a": 1},
    }
    return MPENModel(CFG, params, norm, action_labels=[0, 1, 2], reward_scale=(-0.5, 2.0), meta=meta)


@pytest.fixture
def saved(tmp_path, model) -> Path:
    path = tmp_path / "model"
    save_model(path, model)
    return path


def leftovers(parent: Path, keep: set[str]) -> list[str]:
    return sorted(p.name for p in parent.iterdir() if p.name not in keep)


def test_round_trip(saved, model):
    assert sorted(p.name for p in saved.iterdir()) == sorted([CONFIG, WEIGHTS])
    back = load_model(saved)
    assert back.config == model.config
    assert back.action_labels == [0, 1, 2]
    assert back.discrete
    assert back.reward_scale == (-0.5, 2.0)
    assert back.meta == model.meta
    np.testing.assert_array_equal(back.obs_normalizer.mean, model.obs_normalizer.mean)
    np.testing.assert_array_equal(back.obs_normalizer.std, model.obs_normalizer.std)
    assert jax.tree.structure(back.params) == jax.tree.structure(model.params)
    for a, b in zip(jax.tree.leaves(back.params), jax.tree.leaves(model.params), strict=True):
        assert a.dtype == np.float32
        np.testing.assert_array_equal(a, b)


def test_round_trip_continuous_model(tmp_path, model):
    m = MPENModel(model.config, model.params, model.obs_normalizer, action_labels=None)
    save_model(tmp_path / "c", m)
    back = load_model(tmp_path / "c")
    assert back.action_labels is None and not back.discrete
    assert back.reward_scale == (0.0, 1.0)
    assert back.meta == {}


def test_config_json_is_self_describing(saved):
    doc = json.loads((saved / CONFIG).read_text())
    assert doc["format"] == "mpen-model"
    assert doc["format_version"] == ck.FORMAT_VERSION
    assert doc["mpen"] == CFG.to_dict()
    assert doc["obs_normalizer"] == {"mean": [0.1, -2.0, 3.5], "std": [1.5, 0.25, 1.0]}


def test_planted_pickle_is_refused_and_never_executed(saved, tmp_path):
    marker = tmp_path / "pwned"

    class Evil:
        def __reduce__(self):
            return (os.system, (f"touch {marker}",))

    payload = pickle.dumps(Evil())
    assert b"system" in payload
    (saved / WEIGHTS).write_bytes(payload)
    with pytest.raises(ModelFileError, match="corrupt or not safetensors"):
        load_model(saved)
    assert not marker.exists()
    # the same with a protocol-0 (text) pickle and with the pickle in place of the whole file name
    (saved / WEIGHTS).write_bytes(pickle.dumps(Evil(), protocol=0))
    with pytest.raises(ModelFileError, match="corrupt or not safetensors"):
        load_model(saved)
    assert not marker.exists()


@pytest.mark.parametrize("cut", ["empty", "header-only", "half", "last-bytes"])
def test_truncated_weights_refused(saved, cut):
    raw = (saved / WEIGHTS).read_bytes()
    data = {"empty": b"", "header-only": raw[:8], "half": raw[: len(raw) // 2], "last-bytes": raw[:-4]}[cut]
    (saved / WEIGHTS).write_bytes(data)
    with pytest.raises(ModelFileError, match=r"weights file .* is corrupt or not safetensors"):
        load_model(saved)


def test_garbage_weights_refused(saved):
    (saved / WEIGHTS).write_bytes(np.random.default_rng(0).bytes(4096))
    with pytest.raises(ModelFileError, match="corrupt or not safetensors"):
        load_model(saved)


def test_missing_weights_refused(saved):
    (saved / WEIGHTS).unlink()
    with pytest.raises(ModelFileError, match="not found"):
        load_model(saved)


def test_missing_directory(tmp_path):
    with pytest.raises(ModelFileError, match=r"model directory .* not found"):
        load_model(tmp_path / "nope")
    (tmp_path / "file").write_text("x")
    with pytest.raises(ModelFileError, match="not found"):
        load_model(tmp_path / "file")


def test_missing_config(saved):
    (saved / CONFIG).unlink()
    with pytest.raises(ModelFileError, match=r"model config:? .* not found"):
        load_model(saved)


@pytest.mark.parametrize("text", ["{not json", "", "\xff\xfe", "[1, 2]", '"a string"'])
def test_invalid_json(saved, text):
    (saved / CONFIG).write_bytes(text.encode("latin-1"))
    with pytest.raises(ModelFileError, match=r"not valid JSON|does not hold a JSON object"):
        load_model(saved)


def _edit_config(path: Path, edit) -> None:
    doc = json.loads((path / CONFIG).read_text())
    edit(doc)
    (path / CONFIG).write_text(json.dumps(doc))


@pytest.mark.parametrize("version", [0, 2, "1", None])
def test_other_format_version(saved, version):
    _edit_config(saved, lambda d: d.update(format_version=version))
    with pytest.raises(ModelFileError, match=r"format version .* this mpen reads version 1"):
        load_model(saved)


def test_other_format(saved):
    _edit_config(saved, lambda d: d.update(format="mpen-policy"))
    with pytest.raises(ModelFileError, match="is not an mpen-model file"):
        load_model(saved)


@pytest.mark.parametrize(
    "edit",
    [
        lambda d: d.pop("mpen"),
        lambda d: d.pop("obs_normalizer"),
        lambda d: d.pop("reward_scale"),
        lambda d: d["mpen"].update(dropout=0.5),
        lambda d: d["obs_normalizer"].update(mean=["a", "b", "c"]),
        lambda d: d.update(reward_scale="abc"),
    ],
    ids=["no-mpen", "no-normalizer", "no-reward-scale", "unknown-field", "bad-mean", "bad-reward-scale"],
)
def test_incomplete_config(saved, edit):
    _edit_config(saved, edit)
    with pytest.raises(ModelFileError, match="incomplete or invalid"):
        load_model(saved)


@pytest.mark.parametrize(
    "change",
    [{"state_dim": 3}, {"hidden_dim": 0}, {"connector": "linear"}, {"obs_dim": 4}, {"mlp_hidden": 8}],
)
def test_weights_not_matching_config(saved, change):
    _edit_config(saved, lambda d: d["mpen"].update(change))
    with pytest.raises(ModelFileError, match=r"do not match the architecture|does not match obs_dim"):
        load_model(saved)


def test_weights_with_missing_tensor(saved):
    from safetensors.numpy import load_file, save_file

    flat = load_file(str(saved / WEIGHTS))
    flat.pop("reward.out.b")
    save_file(flat, str(saved / WEIGHTS))
    with pytest.raises(ModelFileError, match=r"do not match the architecture|does not match obs_dim"):
        load_model(saved)


def test_normalizer_not_matching_obs_dim(saved):
    _edit_config(saved, lambda d: d["obs_normalizer"].update(mean=[0.0, 0.0], std=[1.0, 1.0]))
    with pytest.raises(ModelFileError, match="normalization does not match obs_dim 3"):
        load_model(saved)


@pytest.mark.parametrize(
    "change", [{"connector": "gru"}, {"obs_dim": "3"}, {"past": "3"}], ids=["connector", "obs_dim", "past"]
)
def test_invalid_architecture_values_are_model_file_errors(saved, change):
    _edit_config(saved, lambda d: d["mpen"].update(change))
    with pytest.raises(ModelFileError):
        load_model(saved)


@pytest.mark.parametrize(
    "edit",
    [lambda d: d.update(reward_scale=[1.0]), lambda d: d["obs_normalizer"].update(std=[0.0, 1.0, 1.0])],
    ids=["reward-scale-1", "zero-std"],
)
def test_invalid_values_are_model_file_errors(saved, edit):
    _edit_config(saved, edit)
    with pytest.raises(ModelFileError):
        load_model(saved)


# --------------------------------------------------------------------------------------------------------
# atomic writes


def test_save_leaves_no_temporary_directories(tmp_path, model):
    save_model(tmp_path / "m", model)
    assert leftovers(tmp_path, {"m"}) == []
    # overwriting an existing model replaces it and cleans up as well
    m2 = MPENModel(model.config, model.params, model.obs_normalizer, meta={"version": 2})
    save_model(tmp_path / "m", m2)
    assert leftovers(tmp_path, {"m"}) == []
    assert load_model(tmp_path / "m").meta == {"version": 2}
    # parents are created
    save_model(tmp_path / "a" / "b" / "m", model)
    assert load_model(tmp_path / "a" / "b" / "m").config == CFG


def test_failed_save_creates_nothing(tmp_path, model, monkeypatch):
    def boom(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(ck, "save_file", boom)
    with pytest.raises(OSError, match="disk full"):
        save_model(tmp_path / "m", model)
    assert not (tmp_path / "m").exists()
    assert leftovers(tmp_path, set()) == []


def test_failed_save_keeps_old_content(saved, model, monkeypatch):
    before = {p.name: p.read_bytes() for p in saved.iterdir()}

    def boom(*args, **kwargs):
        raise RuntimeError("interrupted")

    monkeypatch.setattr(ck, "save_file", boom)
    m2 = MPENModel(model.config, model.params, model.obs_normalizer, meta={"version": 2})
    with pytest.raises(RuntimeError, match="interrupted"):
        save_model(saved, m2)
    assert {p.name: p.read_bytes() for p in saved.iterdir()} == before
    assert leftovers(saved.parent, {saved.name}) == []
    assert load_model(saved).meta == model.meta


def test_failed_save_of_unserializable_meta_keeps_old_content(saved, model):
    before = {p.name: p.read_bytes() for p in saved.iterdir()}
    bad = MPENModel(model.config, model.params, model.obs_normalizer, meta={"x": object()})
    with pytest.raises(TypeError):
        save_model(saved, bad)
    assert {p.name: p.read_bytes() for p in saved.iterdir()} == before
    assert leftovers(saved.parent, {saved.name}) == []


def test_failed_final_rename_keeps_old_content(saved, model, monkeypatch):
    before = {p.name: p.read_bytes() for p in saved.iterdir()}
    real = os.rename
    calls = []

    def flaky(src, dst):
        calls.append((src, dst))
        if Path(dst) == saved and len(calls) == 2:  # the new directory's move into place (after the old's)
            raise OSError("rename failed")
        return real(src, dst)

    monkeypatch.setattr(files.os, "rename", flaky)
    with pytest.raises(OSError, match="rename failed"):
        save_model(saved, MPENModel(model.config, model.params, model.obs_normalizer, meta={"v": 2}))
    monkeypatch.setattr(files.os, "rename", real)
    assert saved.is_dir() and {p.name: p.read_bytes() for p in saved.iterdir()} == before
    assert leftovers(saved.parent, {saved.name}) == []


def test_flatten_unflatten_round_trip(model):
    flat = ck.flatten(model.params)
    assert "past.hid.w" in flat and "bridge.out.b" in flat
    assert all(v.dtype == np.float32 and v.flags["C_CONTIGUOUS"] for v in flat.values())
    back = ck.unflatten(flat)
    assert jax.tree.structure(back) == jax.tree.structure(model.params)
