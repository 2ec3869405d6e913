"""Tests for the deployable policy: NumPy recall equals the JAX recall, act() semantics and input checks,
policy directories (round trip, refusal of corrupt or planted files), no JAX when deployed, the wrapper."""

from __future__ import annotations

import json
import os
import pickle
import subprocess
import sys
from pathlib import Path

import gymnasium
import jax
import numpy as np
import pytest

import mpen
from mpen.data.io import Columns, read_dataset
from mpen.data.simulate import simulate_cartpole, write_dataset
from mpen.data.transitions import Transitions
from mpen.data.windows import Normalizer, make_windows
from mpen.deploy.controllers import TableController
from mpen.deploy.policy import (
    CONFIG,
    WEIGHTS,
    PolicyFileError,
    PolicyInputError,
    RecallNet,
    StateFilter,
    load_policy,
    save_policy,
)
from mpen.models.checkpoint import MPENModel, save_model
from mpen.models.mpen import MPENConfig, init_params
from mpen.models.recall import encode_transitions, encode_windows
from mpen.pipeline import plan
from mpen.rl.discretize import Discretizer, bin_index
from mpen.stages.common import transition_records
from mpen.wrappers import MPENStateWrapper

LABELS = ["left", "none", "right"]
OBS = ("x", "x_dot", "theta")
NORM = Normalizer(np.array([0.0, 0.0, 0.0]), np.array([0.3, 0.4, 0.08]))
CONFIGS = {
    "merged-linear": MPENConfig(obs_dim=3, action_dim=3, past=4, future=3, state_dim=3),
    "mlp-bridge": MPENConfig(
        obs_dim=3, action_dim=3, past=3, future=3, state_dim=2, hidden_dim=5, connector="mlp"
    ),
    "skip-bridge": MPENConfig(
        obs_dim=3, action_dim=3, past=3, future=3, state_dim=2, hidden_dim=5, linear_skip=True
    ),
}


def random_params(cfg: MPENConfig, seed: int) -> dict:
    """Random weights; those of the linear path smaller, so that its recurrence keeps states moderate."""
    shapes = jax.eval_shape(lambda: init_params(jax.random.PRNGKey(0), cfg))
    paths, tree = jax.tree_util.tree_flatten_with_path(shapes)
    rng = np.random.default_rng(seed)
    scale = [0.2 if "lin" in jax.tree_util.keystr(k) else 0.7 for k, _ in paths]
    return jax.tree.unflatten(
        tree,
        [(c * rng.normal(size=x.shape)).astype(np.float32) for c, (_, x) in zip(scale, paths, strict=True)],
    )


def make_model(name: str, seed: int = 0) -> MPENModel:
    cfg = CONFIGS[name]
    cols = Columns(OBS, ("action",), "reward", "episode", "t", "terminal")
    return MPENModel(cfg, random_params(cfg, seed), NORM, LABELS, meta={"columns": cols.to_dict()})


@pytest.fixture(scope="module")
def csv_data(tmp_path_factory):
    """A small cart-pole log with string action labels (random and controller episodes)."""
    df = simulate_cartpole(30, 2, epsilon=0.3, max_steps=80, seed=0)
    df["action"] = np.asarray(LABELS, dtype=object)[df["action"].to_numpy()]
    path = tmp_path_factory.mktemp("data") / "log.csv"
    write_dataset(path, df)
    return read_dataset(path, Columns(OBS, ("action",), "reward", "episode", "t", "terminal"))


@pytest.fixture(scope="module", params=list(CONFIGS))
def planned(request, csv_data):
    model = make_model(request.param)
    return model, plan(model, csv_data)


def run_policy(policy, t: Transitions, labels, pass_actions: bool = True):
    """Act on every row, resetting at episode starts; return the states and the chosen labels."""
    starts = set(t.episode_starts.tolist())
    states, chosen = [], []
    for i in range(t.n):
        if i in starts:
            policy.reset()
            last = None
        else:
            last = labels[t.action[i - 1]] if pass_actions else None
        chosen.append(policy.act(t.obs[i], last_action=last))
        states.append(policy.state.copy())
    return np.array(states), chosen


def test_numpy_recall_equals_jax_on_windows():
    for name in CONFIGS:
        model = make_model(name, seed=3)
        rng = np.random.default_rng(1)
        m, p = 64, model.config.past + 1
        obs = rng.normal(size=(m, p, 3)).astype(np.float32)
        prev = np.eye(3, dtype=np.float32)[rng.integers(0, 3, (m, p))]
        valid = (rng.random((m, p)) < 0.8).astype(np.float32)
        want = encode_windows(model.params, obs, prev, valid)
        got = RecallNet.from_model(model).encode(obs, prev, valid)
        np.testing.assert_allclose(got, want, atol=1e-5)
        assert np.std(got, axis=0).min() > 1e-2  # states really vary


def test_policy_states_agree_with_jax_recall(planned, csv_data):
    model, policy = planned
    t = csv_data.transitions
    states, chosen = run_policy(policy, t, csv_data.action_labels)
    jax_states = encode_transitions(model, t)
    np.testing.assert_allclose(states, jax_states, atol=1e-5)
    # the actions are the table's entries for the cells of the JAX states (up to float32 ties at edges)
    grid = Discretizer(policy.controller.edges, policy.controller.center, policy.controller.rotation)
    want = [policy.action_labels[a] for a in policy.controller.table[grid.transform(jax_states)]]
    assert np.mean(np.array(chosen) == np.array(want)) > 0.995
    assert set(chosen) <= set(LABELS) and all(isinstance(c, str) for c in chosen)


def test_plan_uses_the_data_and_a_nontrivial_policy(planned, csv_data):
    _, policy = planned
    meta, t = policy.meta, csv_data.transitions
    last_rows = np.r_[t.episode_starts[1:], t.n] - 1
    truncated = int((~t.terminal[last_rows]).sum())
    assert meta["transitions"] == t.n - truncated  # every row but a truncated episode's last
    assert (
        1 < meta["visited_cells"] <= meta["cells"] == len(policy.controller.table) == 8**policy.net.state_dim
    )
    assert policy.controller.q.shape == (len(policy.controller.table), 3)
    # greedy in its own Q values (policy iteration's fixed point), and not a constant table
    q_chosen = policy.controller.q[np.arange(len(policy.controller.table)), policy.controller.table]
    assert np.all(q_chosen >= policy.controller.q.max(1) - 1e-9)
    assert len(np.unique(policy.controller.table)) >= 2


def test_transition_records_drop_truncated_ends():
    t = Transitions(
        obs=np.zeros((6, 1)),
        action=np.array([0, 1, 0, 1, 1, 0]),
        reward=np.array([0.0, 0.0, -1.0, 0.0, 0.0, 0.0]),
        terminal=np.array([False, False, True, False, False, False]),
        episode=np.array([0, 0, 0, 1, 1, 1]),
    )
    tr = transition_records(t, np.array([10, 11, 12, 13, 14, 15]))
    np.testing.assert_array_equal(tr["x"], [10, 11, 12, 13, 14])  # the truncated last row (15): no successor
    np.testing.assert_array_equal(tr["x_next"], [11, 12, 12, 14, 15])  # after the failure: its own x
    np.testing.assert_array_equal(tr["action"], [0, 1, 0, 1, 1])
    np.testing.assert_array_equal(tr["terminal"], [False, False, True, False, False])


def test_bin_index_matches_discretizer():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(500, 3)) @ rng.normal(size=(3, 3))
    for rotate in ("none", "pca", "whiten"):
        g = Discretizer.fit(x, bins=5, method="quantile", rotate=rotate)
        center = np.zeros(3) if g.center is None else g.center
        rotation = np.eye(3) if g.rotation is None else g.rotation
        np.testing.assert_array_equal(bin_index(x, g.edges, center, rotation), g.transform(x))


def test_act_remembers_its_action_and_last_action_overrides(planned, csv_data):
    model, policy = planned
    t = csv_data.transitions
    ep = t.obs[t.episode == np.argmax(np.bincount(t.episode))][:25]
    policy.reset()
    remembered = []
    for z in ep:
        policy.act(z)
        remembered.append(policy.state.copy())
    # the same episode with the returned actions passed explicitly
    policy.reset()
    explicit, last = [], None
    for z in ep:
        last = policy.act(z, last_action=last)
        explicit.append(policy.state.copy())
    np.testing.assert_allclose(remembered, explicit, atol=0)
    # and against JAX recall of the (observation, returned action) history
    policy.reset()
    acts = [policy.act(z) for z in ep]
    idx = np.array([LABELS.index(a) for a in acts])
    hist = Transitions(ep, idx, np.zeros(len(ep)), np.zeros(len(ep), bool), np.zeros(len(ep), int))
    np.testing.assert_allclose(remembered, encode_transitions(model, hist), atol=1e-5)
    # overriding with another applied action changes the next state
    policy.reset()
    first = policy.act(ep[0])
    other = next(a for a in LABELS if a != first)
    policy.act(ep[1], last_action=other)
    assert not np.allclose(policy.state, remembered[1], atol=1e-4)


def test_last_action_at_an_episode_start_is_ignored(planned, csv_data):
    """The padding rule: the action before an episode's first observation is the zero vector."""
    _, policy = planned
    t = csv_data.transitions
    states, _ = run_policy(policy, t, csv_data.action_labels)
    starts = set(t.episode_starts.tolist())
    stale = []
    for i in range(t.n):
        if i in starts:
            policy.reset()
        policy.act(t.obs[i], last_action=csv_data.action_labels[t.action[i - 1]] if i > 0 else None)
        stale.append(policy.state.copy())
    np.testing.assert_allclose(stale, states, atol=0)


def test_act_rejects_bad_input(planned):
    _, policy = planned
    policy.reset()
    with pytest.raises(
        PolicyInputError, match=r"^observation has 2 values; this policy expects 3 \(x, x_dot, theta\)$"
    ):
        policy.act([0.1, 0.2])
    with pytest.raises(PolicyInputError, match=r"observation has 4 values"):
        policy.act(np.zeros(4))
    with pytest.raises(PolicyInputError, match=r"observation has shape \(1, 3\)"):
        policy.act(np.zeros((1, 3)))
    with pytest.raises(PolicyInputError, match=r"NaN or inf"):
        policy.act([0.0, np.nan, 0.0])
    with pytest.raises(PolicyInputError, match=r"must be 3 numbers"):
        policy.act(["a", "b", "c"])
    with pytest.raises(PolicyInputError, match=r"unknown action 'jump'; this model knows the labels 'left'"):
        policy.act([0.0, 0.0, 0.0], last_action="jump")
    assert policy.state is None  # nothing was taken in
    assert policy.act((0.0, 0.0, 0.0)) in LABELS  # a tuple is fine


def test_save_load_round_trip(tmp_path, planned, csv_data):
    _, policy = planned
    save_policy(tmp_path / "p", policy)
    assert sorted(p.name for p in (tmp_path / "p").iterdir()) == [CONFIG, WEIGHTS]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["p"]  # no temporary leftovers
    back = mpen.load_policy(tmp_path / "p")
    assert back.action_labels == LABELS and back.obs_names == list(OBS)
    assert back.meta == json.loads(json.dumps(policy.meta))
    np.testing.assert_array_equal(back.controller.table, policy.controller.table)
    t = csv_data.transitions
    s1, a1 = run_policy(policy, t, csv_data.action_labels)
    s2, a2 = run_policy(back, t, csv_data.action_labels)
    np.testing.assert_array_equal(s1, s2)
    assert a1 == a2
    # saving again replaces the directory atomically
    save_policy(tmp_path / "p", back)
    assert load_policy(tmp_path / "p").action_labels == LABELS


def test_integer_labels_come_back_as_integers(tmp_path, planned):
    _, policy = planned
    c = policy.controller
    policy2 = type(policy)(
        policy.net, [0, 1, 2], policy.obs_names, TableController(c.edges, c.center, c.rotation, c.table)
    )
    save_policy(tmp_path / "p", policy2)
    back = load_policy(tmp_path / "p")
    a = back.act([0.0, 0.0, 0.0])
    assert type(a) is int and a in (0, 1, 2)
    assert back.controller.q is None
    back.act([0.0, 0.0, 0.0], last_action=np.int64(2))  # NumPy integers name the same labels


class Planted:
    def __reduce__(self):
        return (os.makedirs, (os.environ["MPEN_TEST_MARKER"],))


def _corrupt(kind: str, path: Path) -> None:
    cfg = path / CONFIG
    doc = json.loads(cfg.read_text())
    if kind == "no-dir":
        import shutil

        shutil.rmtree(path)
    elif kind == "no-config":
        cfg.unlink()
    elif kind == "bad-json":
        cfg.write_text("{not json")
    elif kind == "json-list":
        cfg.write_text("[1, 2]")
    elif kind == "other-format":
        cfg.write_text(json.dumps({**doc, "format": "mpen-model"}))
    elif kind == "version-4":
        cfg.write_text(json.dumps({**doc, "format_version": 4}))
    elif kind == "planted-pickle":
        (path / WEIGHTS).write_bytes(pickle.dumps(Planted()))
    elif kind == "truncated":
        data = (path / WEIGHTS).read_bytes()
        (path / WEIGHTS).write_bytes(data[: len(data) // 2])
    elif kind == "no-weights":
        (path / WEIGHTS).unlink()
    elif kind == "labels-short":
        cfg.write_text(json.dumps({**doc, "action_labels": ["left", "right"]}))
    elif kind == "obs-names":
        cfg.write_text(json.dumps({**doc, "obs_names": ["x"]}))
    elif kind == "no-recall":
        cfg.write_text(json.dumps({k: v for k, v in doc.items() if k != "recall"}))
    elif kind == "recall-key":  # a feature of a later version that this one would ignore
        cfg.write_text(json.dumps({**doc, "recall": {**doc["recall"], "future_feature": True}}))
    elif kind == "v1-network":
        cfg.write_text(json.dumps({**doc, "format_version": 1, "controller": "network"}))
    elif kind in ("table-range", "wrong-shape", "nan-weights", "missing-tensor", "unread", "grid-extra"):
        from safetensors.numpy import load_file, save_file

        t = load_file(str(path / WEIGHTS))
        if kind == "table-range":
            t["table.policy"] = t["table.policy"] + 3
        elif kind == "wrong-shape":
            t["recall.past.out.w"] = t["recall.past.out.w"][:-1]
        elif kind == "nan-weights":
            t["recall.past.out.b"] = np.full_like(t["recall.past.out.b"], np.nan)
        elif kind == "unread":
            t["head.layers.l0.w"] = np.zeros((2, 2))  # a network's tensor in a table policy
        elif kind == "grid-extra":
            t["grid.scale"] = np.ones(2)
        else:
            del t["grid.center"]
        save_file(t, str(path / WEIGHTS))


CORRUPTIONS = {
    "no-dir": "policy directory .* not found",
    "no-config": "policy config .* not found",
    "bad-json": "is not valid JSON",
    "json-list": "does not hold a JSON object",
    "other-format": "is not an mpen-policy file",
    "version-4": "has format version 4; this mpen reads versions 1, 2, 3",
    "planted-pickle": "are corrupt or not safetensors",
    "truncated": "are corrupt or not safetensors",
    "no-weights": "policy weights .* not found",
    "labels-short": "action_labels must be a list of 3",
    "obs-names": "obs_names must be a list of 3 strings",
    "no-recall": "incomplete or invalid",
    "table-range": "table.policy must hold action indices",
    "wrong-shape": "recall.past.out.w has shape",
    "nan-weights": "holds NaN or inf",
    "missing-tensor": "weights lack 'grid.center'",
    "recall-key": "recall has keys this mpen does not read: 'future_feature'",
    "v1-network": "a version 1 policy is a table",
    "unread": "weights this table policy does not read: head.layers.l0.w",
    "grid-extra": r"unexpected grid weights \['grid.scale'\]",
}


def test_a_version_2_directory_with_an_unread_tensor_still_loads(tmp_path, planned):
    """Version 2 files were written while the reader ignored what it did not know: they load as they did."""
    from safetensors.numpy import load_file, save_file

    _, policy = planned
    path = tmp_path / "v2"
    save_policy(path, policy)
    doc = json.loads((path / CONFIG).read_text())
    (path / CONFIG).write_text(json.dumps({**doc, "format_version": 2}))
    t = load_file(str(path / WEIGHTS))
    save_file({**t, "zzz.unread": np.zeros(1)}, str(path / WEIGHTS))
    assert load_policy(path).kind == "table"


@pytest.mark.parametrize("kind", list(CORRUPTIONS))
def test_bad_policy_directories_are_refused(tmp_path, monkeypatch, planned, kind):
    marker = tmp_path / "pwned"
    monkeypatch.setenv("MPEN_TEST_MARKER", str(marker))
    _, policy = planned
    save_policy(tmp_path / "p", policy)
    _corrupt(kind, tmp_path / "p")
    with pytest.raises(PolicyFileError, match=CORRUPTIONS[kind]) as info:
        load_policy(tmp_path / "p")
    assert "\n" not in str(info.value)
    assert not marker.exists()


def test_a_planted_pickle_beside_the_policy_is_never_read(tmp_path, monkeypatch, planned):
    marker = tmp_path / "pwned"
    monkeypatch.setenv("MPEN_TEST_MARKER", str(marker))
    _, policy = planned
    save_policy(tmp_path / "p", policy)
    for name in ("policy.pkl", "weights.npz", "q.npy"):
        (tmp_path / "p" / name).write_bytes(pickle.dumps(Planted()))
    load_policy(tmp_path / "p").act([0.0, 0.0, 0.0])
    assert not marker.exists()


def test_deployment_needs_no_jax(tmp_path, planned):
    """In a fresh interpreter: import mpen, load the policy, act and save it again; JAX (and SciPy, pandas)
    never load."""
    _, policy = planned
    save_policy(tmp_path / "p", policy)
    code = (
        "import sys, mpen\n"
        "from mpen.deploy.policy import save_policy\n"
        f"p = mpen.load_policy({str(tmp_path / 'p')!r})\n"
        "p.reset(); a = p.act([0.01, -0.02, 0.03]); b = p.act([0.02, -0.01, 0.02])\n"
        f"save_policy({str(tmp_path / 'again')!r}, p)\n"
        "mods = ('jax', 'jaxlib', 'scipy', 'pandas', 'torch', 'optax')\n"
        "heavy = sorted(m for m in mods if m in sys.modules)\n"
        "print(a, b, heavy)\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=120
    )
    first, second, heavy = out.stdout.split(maxsplit=2)
    assert heavy.strip() == "[]", out.stdout
    assert first in LABELS and second in LABELS


def test_state_filter_continuous_actions():
    cfg = MPENConfig(obs_dim=3, action_dim=2, past=3, future=2, state_dim=3)
    model = MPENModel(cfg, random_params(cfg, 5), NORM, action_labels=None)
    rng = np.random.default_rng(2)
    n = 30
    t = Transitions(
        rng.normal(size=(n, 3)) * 0.1,
        rng.normal(size=(n, 2)),
        np.zeros(n),
        np.zeros(n, bool),
        np.repeat([0, 1], [12, 18]),
    )
    f = StateFilter(RecallNet.from_model(model), None)
    got = []
    for i in range(n):
        if i in (0, 12):
            f.reset()
        got.append(f.update(t.obs[i], None if i in (0, 12) else t.action[i - 1]))
    np.testing.assert_allclose(got, encode_transitions(model, t), atol=1e-5)
    with pytest.raises(PolicyInputError, match="action has 3 values; this policy expects 2"):
        f.update(t.obs[0], np.zeros(3))


def test_wrapper_observation_is_the_mpen_state(tmp_path):
    cfg = CONFIGS["merged-linear"]
    model = MPENModel(cfg, random_params(cfg, 7), NORM, [0, 1, 2])
    save_model(tmp_path / "m", model)
    for source in (model, tmp_path / "m"):
        env = MPENStateWrapper(gymnasium.make("mpen/CartPolePO-v0"), source)
        assert env.observation_space.shape == (cfg.state_dim,)
        rng = np.random.default_rng(0)
        state, info = env.reset(seed=3)
        raw, acts, states, ep = [info["observation"]], [], [state], [0]
        episode = 0
        for _ in range(80):
            a = int(rng.integers(0, 3))
            state, _, term, trunc, info = env.step(a)
            acts.append(a)
            if term or trunc:
                episode += 1
                state, info = env.reset()
            raw.append(info["observation"])
            states.append(state)
            ep.append(episode)
            assert env.observation_space.contains(state)
        assert episode >= 2
        n = len(raw)
        # the action before each row: the one stepped into it (ignored at episode starts by the padding rule)
        # row i: the observation after reset/step i and the action applied next (the last row's is unused)
        action = np.r_[acts, 0][:n]
        t = Transitions(np.array(raw, np.float64), action, np.zeros(n), np.zeros(n, bool), np.array(ep))
        np.testing.assert_allclose(np.array(states), encode_transitions(model, t), atol=1e-5)


def test_wrapper_rejects_a_mismatched_env():
    cfg = CONFIGS["merged-linear"]
    model = MPENModel(cfg, random_params(cfg, 7), NORM, [0, 1, 2])
    with pytest.raises(ValueError, match=r"shape \(4,\); the model takes 3 values"):
        MPENStateWrapper(gymnasium.make("mpen/CartPole-v0"), model)


def test_windows_padding_rule_is_the_filter_rule():
    """make_windows and the NumPy filter build the same inputs (independent of the network)."""
    cfg = CONFIGS["merged-linear"]
    model = make_model("merged-linear", seed=9)
    t = Transitions(
        np.arange(21.0).reshape(7, 3),
        np.array([0, 1, 2, 0, 1, 2, 0]),
        np.zeros(7),
        np.zeros(7, bool),
        np.array([0, 0, 0, 1, 1, 1, 1]),
    )
    w = make_windows(t, cfg.past, 0, NORM, 3)
    f = StateFilter(RecallNet.from_model(model), [0, 1, 2])
    for i in range(7):
        if i in (0, 3):
            f.reset()
        f.update(t.obs[i], None if i in (0, 3) else int(t.action[i - 1]))
        np.testing.assert_allclose(f._obs, w.obs[i], atol=1e-6)
        np.testing.assert_array_equal(f._prev, w.prev_action[i])
        np.testing.assert_array_equal(f._valid, w.valid[i])


def test_a_failed_save_leaves_nothing(tmp_path, monkeypatch, planned):
    import safetensors.numpy

    _, policy = planned

    def broken(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(safetensors.numpy, "save_file", broken)
    with pytest.raises(OSError, match="disk full"):
        save_policy(tmp_path / "p", policy)
    assert list(tmp_path.iterdir()) == []


def test_import_mpen_stays_light():
    """`import mpen` loads neither JAX nor the policy module; mpen.load_policy imports it on first use."""
    code = (
        "import sys, mpen\n"
        "light = 'jax' not in sys.modules and 'mpen.deploy.policy' not in sys.modules\n"
        "f = mpen.load_policy\n"
        "print(light, 'mpen.deploy.policy' in sys.modules, f.__module__, 'jax' in sys.modules)\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=120
    )
    assert out.stdout.split() == ["True", "True", "mpen.deploy.policy", "False"]
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        _ = mpen.nope


def test_wrapper_passes_the_gymnasium_env_checker():
    import warnings

    from gymnasium.utils.env_checker import check_env

    cfg = CONFIGS["mlp-bridge"]
    model = MPENModel(cfg, random_params(cfg, 1), NORM, [0, 1, 2])
    env = MPENStateWrapper(gymnasium.make("mpen/CartPolePO-v0"), model)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env, skip_render_check=True)
    assert [str(w.message) for w in caught if "different from the unwrapped" not in str(w.message)] == []


# --------------------------------------------------------------------------------------------------------
# network controllers (plan --method nfq / rcnn)


@pytest.fixture(scope="module", params=["nfq", "nfq-ensemble", "rcnn", "rcnn-skip"])
def network_planned(request, csv_data):
    from mpen.models.rcnn import ControlConfig
    from mpen.rl.nfq import NFQConfig

    name = {"rcnn": "mlp-bridge", "rcnn-skip": "skip-bridge"}.get(request.param, "merged-linear")
    model = make_model(name)
    if request.param == "nfq":
        return model, plan(model, csv_data, "nfq", NFQConfig(iterations=2, steps=5, hidden=(6, 5)))
    if request.param == "nfq-ensemble":  # whitened input folded into the first layer, a pessimistic ensemble
        cfg = NFQConfig(iterations=2, steps=5, hidden=(6, 5), ensemble=3, pessimism=1.0, scaling="whiten")
        return model, plan(model, csv_data, "nfq", cfg)
    return model, plan(model, csv_data, "rcnn", ControlConfig(hidden=7, steps=5, batch_size=16))


def test_network_policy_acts_like_its_jax_controller(network_planned, csv_data):
    from mpen.models.rcnn import greedy_action as rcnn_greedy
    from mpen.rl.nfq import greedy_action as q_greedy

    model, policy = network_planned
    assert policy.kind == "network" and policy.n_states is None
    states, chosen = run_policy(policy, csv_data.transitions, LABELS)
    np.testing.assert_allclose(states, encode_transitions(model, csv_data.transitions), atol=1e-5)
    head = policy.controller.head
    if policy.meta["method"] == "nfq":
        want = q_greedy(jax.tree.map(np.float32, head), states.astype(np.float32))
    else:
        pi = {"hid": head["layers"]["l0"], "out": head["layers"]["l1"]}
        want = rcnn_greedy(model.params, jax.tree.map(np.float32, pi), states.astype(np.float32))
    assert chosen == [LABELS[i] for i in np.asarray(want)]
    assert len(set(chosen)) >= 1


def test_network_policy_round_trip_and_refusals(tmp_path, network_planned, csv_data):
    from safetensors.numpy import load_file, save_file

    _, policy = network_planned
    save_policy(tmp_path / "p", policy)
    back = load_policy(tmp_path / "p")
    assert back.kind == "network" and back.meta["method"] == policy.meta["method"]
    obs = csv_data.transitions.obs
    policy.reset()
    back.reset()
    assert [policy.act(z) for z in obs[:30]] == [back.act(z) for z in obs[:30]]
    tensors = load_file(str(tmp_path / "p" / WEIGHTS))
    last = max(k for k in tensors if k.startswith("head.layers.") and k.endswith(".b"))
    for name, change in [
        ("wrong output width", lambda t: t.__setitem__(last, np.zeros(5))),
        ("missing layer", lambda t: t.pop("head.layers.l0.w")),
        ("NaN weight", lambda t: t["head.layers.l0.w"].__setitem__((0, 0), np.nan)),
        ("extra tensor", lambda t: t.__setitem__("head.evil", np.zeros(1))),
    ]:
        bad = {k: v.copy() for k, v in tensors.items()}
        change(bad)
        (tmp_path / name).mkdir()
        save_file(bad, str(tmp_path / name / WEIGHTS))
        (tmp_path / name / CONFIG).write_text((tmp_path / "p" / CONFIG).read_text())
        with pytest.raises(PolicyFileError):
            load_policy(tmp_path / name)
