"""Model and policy directories are untrusted input: tampered sizes, special files, deep JSON, NaN weights and
mismatched labels are refused with one line (library: ModelFileError / PolicyFileError; CLI: exit 2), in
bounded memory and without hanging (a FIFO would block a plain reader forever; an alarm turns that into a
failure instead of a stuck suite)."""

from __future__ import annotations

import json
import os
import shutil
import signal
import tracemalloc
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
from conftest import assert_refused, invoke
from safetensors.numpy import load_file, save_file

import mpen
from mpen.deploy.files import ModelFileError
from mpen.deploy.limits import MAX_JSON_BYTES, MAX_LAGS, MAX_TABLE_STATES
from mpen.deploy.policy import PolicyFileError, load_policy, save_policy
from mpen.models.checkpoint import load_model

MEMORY_BOUND = 32 * 2**20  # bytes a refusal may allocate (the files here are a few kB)


@contextmanager
def bounded(seconds: int = 30, memory: int = MEMORY_BOUND):
    """Fail (not hang) if the block blocks for ``seconds``; fail if it allocates more than ``memory``."""

    def hung(signum, frame):
        raise TimeoutError(f"still running after {seconds} s: the reader blocked")

    old = signal.signal(signal.SIGALRM, hung)
    signal.alarm(seconds)
    tracemalloc.start()
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
    assert peak < memory, f"allocated {peak:,} bytes"


def edit_json(path: Path, edit) -> None:
    doc = json.loads(path.read_text())
    edit(doc)
    path.write_text(json.dumps(doc))


def edit_tensors(path: Path, edit) -> None:
    t = load_file(str(path))
    edit(t)
    save_file(t, str(path))


def _set(*keys_value):
    *keys, value = keys_value

    def edit(doc):
        node = doc
        for k in keys[:-1]:
            node = node[k]
        node[keys[-1]] = value

    return edit


def _deep(n: int) -> str:
    return "[" * n + "]" * n


# --------------------------------------------------------------------------------------------------------
# model directories

MODEL_CASES = {
    "past-1e9": (
        lambda m: edit_json(m / "config.json", _set("mpen", "past", 10**9)),
        r"past must be at most 1,000",
    ),
    "future-1e7": (
        lambda m: edit_json(m / "config.json", _set("mpen", "future", 10**7)),
        r"future must be at most 1,000",
    ),
    "hidden-1e9": (
        lambda m: edit_json(m / "config.json", _set("mpen", "hidden_dim", 10**9)),
        r"weights; the limit is 10,000,000",
    ),
    "obs-dim-mismatch": (
        lambda m: edit_json(m / "config.json", _set("mpen", "reward_hidden", 17)),
        r"do not match the architecture",
    ),
    "labels-5-for-3": (
        lambda m: edit_json(m / "config.json", _set("action_labels", [0, 1, 2, 3, 4])),
        r"5 action_labels for 3 action inputs",
    ),
    "labels-duplicate": (
        lambda m: edit_json(m / "config.json", _set("action_labels", [0, 1, 1])),
        r"action_labels must be distinct",
    ),
    "reward-scale-infinity": (
        lambda m: (m / "config.json").write_text(
            (m / "config.json").read_text().replace('"reward_scale": [', '"reward_scale": [Infinity, ')
        ),
        r"not valid JSON \(Infinity is not allowed\)",
    ),
    "std-huge": (
        lambda m: edit_json(m / "config.json", _set("obs_normalizer", "std", [1e309, 1.0, 1.0])),
        r"not valid JSON|normalization must be finite",
    ),
    "deep-json-200000": (lambda m: (m / "config.json").write_text(_deep(200_000)), r"nested too deeply"),
    "deep-json-in-meta": (
        lambda m: edit_json(m / "config.json", _set("meta", "x", json.loads(_deep(100)))),
        r"nested too deeply \(limit 32\)",
    ),
    "config-fifo": (lambda m: ((m / "config.json").unlink(), os.mkfifo(m / "config.json")), r"is a FIFO"),
    "config-dev-zero": (
        lambda m: ((m / "config.json").unlink(), (m / "config.json").symlink_to("/dev/zero")),
        r"symbolic link to /dev/zero, outside",
    ),
    "config-directory": (
        lambda m: ((m / "config.json").unlink(), (m / "config.json").mkdir()),
        r"is a directory",
    ),
    "config-too-large": (
        lambda m: os.truncate(m / "config.json", MAX_JSON_BYTES + 1),
        r"config\.json has 67,108,865 bytes; the limit is",
    ),
    "weights-fifo": (
        lambda m: ((m / "weights.safetensors").unlink(), os.mkfifo(m / "weights.safetensors")),
        r"weights file .* is a FIFO",
    ),
    "weights-outside": (
        lambda m: (
            shutil.move(m / "weights.safetensors", m.parent / "elsewhere.safetensors"),
            (m / "weights.safetensors").symlink_to(m.parent / "elsewhere.safetensors"),
        ),
        r"weights file .* is a symbolic link to .*elsewhere\.safetensors, outside",
    ),
    "weights-nan": (
        lambda m: edit_tensors(m / "weights.safetensors", lambda t: t["past.out.b"].__setitem__(0, np.nan)),
        r"hold NaN, inf or non-float values \(past\.out\.b\)",
    ),
    "weights-inf": (
        lambda m: edit_tensors(m / "weights.safetensors", lambda t: t["reward.out.w"].__setitem__(0, np.inf)),
        r"hold NaN, inf or non-float values",
    ),
    "members-claimed-not-stored": (
        lambda m: edit_json(m / "config.json", _set("forecast_members", 3)),
        r"disagree on the forecast's networks",
    ),
    "members-count-1": (
        lambda m: edit_json(m / "config.json", _set("forecast_members", 1)),
        r"forecast_members must be null or an integer in 2\.\.64",
    ),
    "members-count-true": (
        lambda m: edit_json(m / "config.json", _set("forecast_members", True)),
        r"forecast_members must be null or an integer",
    ),
    "members-stored-not-claimed": (
        lambda m: edit_tensors(m / "weights.safetensors", lambda t: t.update(_members(t, 2))),
        r"disagree on the forecast's networks",
    ),
    "members-count-mismatch": (
        lambda m: (
            edit_tensors(m / "weights.safetensors", lambda t: t.update(_members(t, 2))),
            edit_json(m / "config.json", _set("forecast_members", 3)),
        ),
        r"do not match the architecture",
    ),
    "members-nan": (
        lambda m: (
            edit_tensors(m / "weights.safetensors", lambda t: t.update(_members(t, 2, bad=True))),
            edit_json(m / "config.json", _set("forecast_members", 2)),
        ),
        r"hold NaN, inf or non-float values \(past\.out\.b\)",
    ),
}


def _members(tensors: dict, k: int, bad: bool = False) -> dict:
    """``k`` stacked copies of a model's weights, as ``mpen fit --forecast mean`` stores them."""
    out = {f"forecast_members.{n}": np.stack([v] * k) for n, v in tensors.items()}
    if bad:
        out["forecast_members.past.out.b"][1, 0] = np.nan
    return out


@pytest.fixture
def model_copy(fitted, tmp_path) -> Path:
    m = tmp_path / "m"
    shutil.copytree(fitted["model"], m)
    return m


@pytest.mark.parametrize("case", list(MODEL_CASES))
def test_tampered_model_directories_are_refused_in_bounded_time_and_memory(fitted, model_copy, case):
    tamper, match = MODEL_CASES[case]
    tamper(model_copy)
    with bounded(), pytest.raises(ModelFileError, match=match) as info:
        load_model(model_copy)
    assert "\n" not in str(info.value)


@pytest.mark.parametrize(
    "case", ["past-1e9", "config-fifo", "deep-json-200000", "labels-5-for-3", "weights-nan"]
)
def test_tampered_models_are_one_line_errors_of_every_command(fitted, model_copy, tmp_path, case):
    tamper, match = MODEL_CASES[case]
    tamper(model_copy)
    for cmd, out in (
        ("evaluate", tmp_path / "e.json"),
        ("encode", tmp_path / "s.csv"),
        ("plan", tmp_path / "p"),
    ):
        with bounded(memory=2**40):  # time only: the CLI imports and compiles lazily
            res = invoke(cmd, "--data", fitted["csv"], "--model", model_copy, "--out", out)
        assert_refused(res, match, out)


def test_a_symbolic_link_inside_the_directory_is_followed(model_copy):
    (model_copy / "weights.safetensors").rename(model_copy / "w.bin")
    (model_copy / "weights.safetensors").symlink_to("w.bin")
    assert load_model(model_copy).config.past == 3


# --------------------------------------------------------------------------------------------------------
# policy directories


@pytest.fixture(scope="module")
def policy_dir(fitted, tmp_path_factory) -> Path:
    p = tmp_path_factory.mktemp("policy") / "p"
    res = invoke("plan", "--data", fitted["csv"], "--model", fitted["model"], "--out", p, "--bins", "3")
    assert res.exit_code == 0, res.stderr
    return p


def _policy_grid(t):
    t["grid.edges"] = np.tile(np.linspace(-1, 1, 200), (3, 1))


POLICY_CASES = {
    "recall-past-1e9": (
        lambda p: edit_json(p / "policy.json", _set("recall", "past", 10**9)),
        rf"recall\.past must be an integer in \[0, {MAX_LAGS:,}\]",
    ),
    "recall-obs-dim-1e9": (
        lambda p: edit_json(p / "policy.json", _set("recall", "obs_dim", 10**9)),
        r"recall\.past\.out\.w has shape",
    ),
    "labels-5-for-3": (
        lambda p: edit_json(p / "policy.json", _set("action_labels", [0, 1, 2, 3, 4])),
        r"action_labels must be a list of 3",
    ),
    "deep-json": (lambda p: (p / "policy.json").write_text(_deep(200_000)), r"nested too deeply"),
    "nan-constant": (
        lambda p: (p / "policy.json").write_text(
            (p / "policy.json").read_text().replace('"std": [', '"std": [NaN, ')
        ),
        r"NaN is not allowed",
    ),
    "config-fifo": (lambda p: ((p / "policy.json").unlink(), os.mkfifo(p / "policy.json")), r"is a FIFO"),
    "config-dev-zero": (
        lambda p: ((p / "policy.json").unlink(), (p / "policy.json").symlink_to("/dev/zero")),
        r"outside",
    ),
    "weights-outside": (
        lambda p: (
            shutil.copy(p / "weights.safetensors", p.parent / "w.safetensors"),
            (p / "weights.safetensors").unlink(),
            (p / "weights.safetensors").symlink_to(p.parent / "w.safetensors"),
        ),
        r"policy weights .* is a symbolic link to .*, outside",
    ),
    "grid-too-fine": (
        lambda p: edit_tensors(p / "weights.safetensors", _policy_grid),
        rf"the grid has more than {MAX_TABLE_STATES:,} cells",
    ),
    "weights-nan": (
        lambda p: edit_tensors(p / "weights.safetensors", lambda t: t["table.q"].__setitem__((0, 0), np.nan)),
        r"table\.q holds NaN or inf",
    ),
}


@pytest.mark.parametrize("case", list(POLICY_CASES))
def test_tampered_policy_directories_are_refused_in_bounded_time_and_memory(policy_dir, tmp_path, case):
    p = tmp_path / "p"
    shutil.copytree(policy_dir, p)
    tamper, match = POLICY_CASES[case]
    tamper(p)
    with bounded(), pytest.raises(PolicyFileError, match=match) as info:
        load_policy(p)
    assert "\n" not in str(info.value)


def test_the_untampered_policy_loads_and_acts(policy_dir, fitted):
    policy = mpen.load_policy(policy_dir)
    policy.reset()
    assert policy.act(fitted["df"][["x", "x_dot", "theta"]].to_numpy()[0]) in (0, 1, 2)


def test_saving_never_writes_infinity_into_json(policy_dir, tmp_path):
    policy = load_policy(policy_dir)
    policy.meta["bad"] = float("inf")
    with pytest.raises(ValueError, match="Out of range float values are not JSON compliant"):
        save_policy(tmp_path / "q", policy)
    assert not (tmp_path / "q").exists()
