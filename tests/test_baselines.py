"""Tests for the baselines of issue 4: observation targets (windows, loss, training, model files, cache keys),
the stack baseline's PCA and its online features against the offline ones, and both as `mpen reproduce`
conditions on a plant with distractors."""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from typer.testing import CliRunner

from mpen.cli import app
from mpen.data.transitions import Transitions
from mpen.data.windows import Normalizer, make_windows
from mpen.experiments import agent as ag
from mpen.experiments.conditions.mpen_state import MPENSettings, network_key
from mpen.experiments.conditions.stacking import fit_pca, stack_features, stacked_inputs
from mpen.experiments.config import ExperimentConfig
from mpen.experiments.protocol import random_transitions, stack_agents
from mpen.models import mpen as net
from mpen.models.checkpoint import MPENModel, load_model, save_model
from mpen.models.mpen import MPENConfig
from mpen.models.training import TrainConfig, train_mpens
from mpen.rl.discretize import Discretizer
from mpen.rl.table import grid_arrays

PAST, FUTURE, Z = 2, 3, 3
OBS_CFG = MPENConfig(obs_dim=Z, action_dim=2, past=PAST, future=FUTURE, state_dim=3, target="observation")


def toy(seed: int, n_eps: int = 8, length: int = 30) -> Transitions:
    """Three observables: a driven one (z0' = a - 0.5), a slow sine, and noise; binary actions."""
    rng = np.random.default_rng(seed)
    obs, act, ep = [], [], []
    for e in range(n_eps):
        a = rng.integers(0, 2, length)
        z = np.zeros((length, Z))
        z[1:, 0] = a[:-1] - 0.5 + 0.05 * rng.normal(size=length - 1)
        z[:, 1] = np.sin(0.3 * np.arange(length) + rng.uniform(0, 6))
        z[:, 2] = rng.normal(size=length)
        obs.append(z)
        act.append(a)
        ep.append(np.full(length, e))
    n = n_eps * length
    return Transitions(
        np.concatenate(obs), np.concatenate(act), np.zeros(n), np.zeros(n, bool), np.concatenate(ep)
    )


def test_observation_windows_hold_the_future_observations():
    d = toy(0)
    d = Transitions(d.obs, d.action, d.reward, np.r_[np.zeros(d.n - 1, bool), True], d.episode)
    norm = Normalizer.fit(d.obs)
    w = make_windows(d, PAST, FUTURE, norm, 2, target="observation")
    wr = make_windows(d, PAST, FUTURE, norm, 2)
    assert w.reward.shape == (d.n, FUTURE + 1, Z)
    np.testing.assert_array_equal(w.mask, wr.mask)
    z = norm(d.obs)
    for t in (0, 29, 30, d.n - 2):
        for j in range(FUTURE + 1):
            want = z[t + j] if w.mask[t, j] else np.zeros(Z)
            np.testing.assert_allclose(w.reward[t, j], want, rtol=1e-6)
    assert w.mask[28, 1] == 1 and w.mask[28, 2] == 0  # never across an episode boundary
    with pytest.raises(ValueError, match="target"):
        make_windows(d, PAST, FUTURE, norm, 2, target="rewards")


def test_observation_loss_is_the_mean_over_observables():
    d = toy(1)
    w = make_windows(d, PAST, FUTURE, Normalizer.fit(d.obs), 2, target="observation")
    params = net.init_params(jax.random.PRNGKey(0), OBS_CFG)
    assert params["observation"]["out"]["w"].shape == (16, Z) and "reward" not in params
    batch = {k: jnp.asarray(getattr(w, k)[:50]) for k in ("obs", "prev_action", "valid", "future_action")}
    batch |= {"reward": jnp.asarray(w.reward[:50]), "mask": jnp.asarray(w.mask[:50])}
    se, wsum = net.masked_sq_error(params, batch, jnp.ones(50))
    predict = jax.jit(net.predict)
    pred = np.stack([np.asarray(predict(params, *(batch[k][i] for k in list(batch)[:4]))) for i in range(50)])
    want = ((pred - w.reward[:50]) ** 2).mean(-1) * w.mask[:50]
    np.testing.assert_allclose(float(se), want.sum(), rtol=1e-4)
    assert float(wsum) == w.mask[:50].sum()


def test_observation_network_trains_through_train_mpens_and_saves():
    d = toy(2)
    norm = Normalizer.fit(d.obs)
    w = make_windows(d, PAST, FUTURE, norm, 2, target="observation")
    tcfg = TrainConfig(learning_rate=1e-2, batch_size=64, max_epochs=8, patience=8)
    (r,) = train_mpens([w], OBS_CFG, tcfg, seeds=[0])
    assert r.train_loss[-1] < 0.8 * r.train_loss[0]
    assert r.val_loss[r.best_epoch] < 0.9  # normalized observations: predicting zero costs about 1


def test_target_field_keeps_reward_models_and_cache_keys(tmp_path):
    assert "target" not in MPENConfig(obs_dim=3, action_dim=3).to_dict()
    assert OBS_CFG.to_dict()["target"] == "observation"
    assert MPENConfig.from_dict(OBS_CFG.to_dict()) == OBS_CFG
    with pytest.raises(ValueError, match="target"):
        MPENConfig(obs_dim=3, action_dim=3, target="reward+obs")
    assert network_key(MPENSettings(), 0, distractors=4) != network_key(MPENSettings(), 0)
    params = net.init_params(jax.random.PRNGKey(1), OBS_CFG)
    d = toy(3)
    save_model(tmp_path / "m", MPENModel(OBS_CFG, params, Normalizer.fit(d.obs), [0, 1]))
    m = load_model(tmp_path / "m")
    assert m.config == OBS_CFG and m.params["observation"]["out"]["w"].shape == (16, Z)


def test_experiment_defaults_stay_the_papers():
    assert ExperimentConfig().conditions == ("full", "observed", "mpen")
    assert ExperimentConfig().protocol.distractors == 0


def test_pca_axes_match_svd():
    x = np.random.default_rng(0).normal(size=(500, 6)) @ np.diag([5, 4, 3, 2, 1, 0.5])
    _, axes = fit_pca(x, 3)
    _, _, vt = np.linalg.svd(x - x.mean(0), full_matrices=False)
    np.testing.assert_allclose(np.abs(axes.T @ vt[:3].T), np.eye(3), atol=1e-6)
    assert np.all(axes[np.argmax(np.abs(axes), 0), np.arange(3)] > 0)


def test_stack_features_online_equal_offline():
    """The agent's stacked-and-projected features while exploring equal the offline ones on its records."""
    k, dist = 3, 4
    (data,) = random_transitions([5], 300, "partial", dist)
    norm, mean, axes, _ = stack_features(data, k, 4)
    spec = ag.AgentSpec("partial", k - 1, False, distractors=dist, stack=k)
    agent = {"mean": norm.mean, "std": norm.std, "mpen": {}, "stack_mean": mean, "stack_proj": axes}
    agent |= grid_arrays(Discretizer.from_ranges(-np.ones(4), np.ones(4), 2)) | {
        "policy": np.zeros(16, np.int32)
    }
    agents = stack_agents([agent])
    keys = jax.random.split(jax.random.PRNGKey(9), 2)
    state, buf = ag.start_batch(spec, agents, keys[:1])
    rec = ag.explore(spec, agents, state, buf, keys[1:], 120, 1.0)[3]
    rec = jax.tree.map(lambda v: np.asarray(v)[0], rec)
    term = rec["terminal"]
    tr = Transitions(
        rec["obs"].astype(np.float64), rec["action"], rec["reward"], term, np.r_[0, np.cumsum(term)[:-1]]
    )
    assert term.sum() >= 2
    offline = (stacked_inputs(make_windows(tr, k - 1, 0, norm, 3)) - mean) @ axes
    np.testing.assert_allclose(rec["x"], offline, rtol=1e-4, atol=1e-4)


def test_dcrnn_is_the_mpen_path_with_observation_targets(monkeypatch):
    from mpen.experiments.conditions import mpen_state, run_condition
    from mpen.experiments.protocol import ProtocolConfig

    seen = {}

    def fake_train(seeds, mpen, progress, cache_dir, workers, distractors, *_):
        seen.update(network=mpen.network, distractors=distractors)
        raise RuntimeError("stop here")

    monkeypatch.setattr(mpen_state, "train_condition_mpens", fake_train)
    with pytest.raises(RuntimeError, match="stop here"):
        run_condition("dcrnn", [0], ExperimentConfig(protocol=ProtocolConfig(distractors=4)))
    assert seen["network"].target == "observation" and seen["network"].obs_dim == 7
    assert seen["network"].state_dim == MPENSettings().network.state_dim and seen["distractors"] == 4


@pytest.mark.slow
def test_reproduce_runs_the_stack_baseline_with_distractors(tmp_path):
    args = ["reproduce", "--conditions", "stack", "--distractors", "4", "--trials", "1", "--eval-runs", "2"]
    args += ["--out", str(tmp_path / "out")]
    for s in ("protocol.random_steps=300", "protocol.budget=600", "protocol.replan_every=300"):
        args += ["--set", s]
    args += ["--set", "protocol.eval_cap=200", "--set", "mpen.transitions=600"]
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 0, (res.stdout, res.stderr, res.exception)
    doc = json.loads((tmp_path / "out" / "results.json").read_text())
    assert doc["config"]["protocol"]["distractors"] == 4
    assert list(doc["conditions"]) == ["stack"]
    assert [p["transitions"] for p in doc["conditions"]["stack"]["trials"][0]["curve"]] == [300, 600]
    bad = CliRunner().invoke(app, ["reproduce", "--distractors", "-1", "--out", str(tmp_path / "x")])
    assert bad.exit_code == 2 and "distractors" in bad.stderr


def test_reward_readout_finds_a_quadratic_reward_and_not_noise():
    from mpen.data.windows import Windows
    from mpen.experiments.analysis import reward_readout_r2

    rng = np.random.default_rng(0)
    n = 2000
    x, a = rng.normal(size=(n, 3)), rng.integers(0, 3, n)
    signal = x[:, 0] * x[:, 1] + (a == 2) * x[:, 2]
    reward = np.stack([signal, rng.normal(size=n)], axis=1).astype(np.float32)
    w = Windows(*(np.zeros((n, 1)),) * 4, reward, np.ones((n, 2), np.float32), np.arange(n))
    r2 = reward_readout_r2(x, a, w, np.arange(n) % 5 == 0, 3)
    assert r2[0] > 0.99 and abs(r2[1]) < 0.05
