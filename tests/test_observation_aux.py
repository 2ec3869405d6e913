"""The MPEN's auxiliary observation head (``MPENConfig.observation_weight``): shapes, the loss against a
float64 NumPy loop, its windows, training end to end and model files."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd
import pytest
from conftest import invoke
from test_mpen_model import (
    CONFIGS,
    FUTURE,
    Z,
    _shapes,
    init_shapes,
    np_connector,
    np_encode,
    np_params,
    random_batch,
    random_params,
)

from mpen.data.io import Columns, read_dataset
from mpen.data.simulate import simulate_cartpole, write_dataset
from mpen.data.windows import Normalizer
from mpen.models import mpen as net
from mpen.models.checkpoint import load_model, save_model
from mpen.models.mpen import MPENConfig
from mpen.models.training import TrainConfig
from mpen.pipeline import fit

AUX = {
    name: dataclasses.replace(CONFIGS[name], observation_weight=0.5)
    for name in ("merged-linear", "bridge-mlp-skip")
}


def test_aux_head_shapes_count_and_the_other_weights_unchanged():
    for name, cfg in AUX.items():
        plain, aux = _shapes(init_shapes(CONFIGS[name])), _shapes(init_shapes(cfg))
        extra = {k: v for k, v in aux.items() if k not in plain}
        h = cfg.width
        want = {"observation.hid.w": (h + 3, cfg.reward_hidden), "observation.hid.b": (cfg.reward_hidden,)}
        want |= {"observation.out.w": (cfg.reward_hidden, Z), "observation.out.b": (Z,)}
        if cfg.linear_skip:
            want["observation.lin.w"] = (h + 3, Z)
        assert extra == want
        assert cfg.n_params == sum(int(np.prod(v)) for v in aux.values())
    init = jax.jit(net.init_params, static_argnums=1)
    cfg = AUX["bridge-mlp-skip"]
    a, b = init(jax.random.PRNGKey(2), CONFIGS["bridge-mlp-skip"]), init(jax.random.PRNGKey(2), cfg)
    jax.tree.map(np.testing.assert_array_equal, a, {k: v for k, v in b.items() if k != "observation"})


def test_observation_columns_are_checked_and_stored_only_when_given():
    base = CONFIGS["merged-linear"]
    for bad, match in (((Z,), "must be indices"), ((-1,), "must be indices"), ((0, 0), "twice")):
        with pytest.raises(ValueError, match=match):
            dataclasses.replace(base, observation_weight=1.0, observation_columns=bad)
    with pytest.raises(ValueError, match="needs observation_weight > 0"):
        dataclasses.replace(base, observation_columns=(0,))
    cfg = dataclasses.replace(base, observation_weight=1.0, observation_columns=["1", 0])  # --set, a file
    assert cfg.observation_columns == (1, 0) and MPENConfig.from_dict(cfg.to_dict()) == cfg
    assert "observation_columns" not in dataclasses.replace(base, observation_weight=1.0).to_dict()


def test_bad_observation_weight_is_refused():
    with pytest.raises(ValueError, match="observation_weight must be a finite number >= 0"):
        dataclasses.replace(CONFIGS["merged-linear"], observation_weight=-1.0)
    with pytest.raises(ValueError, match="for target='reward'"):
        dataclasses.replace(CONFIGS["merged-linear"], target="observation", observation_weight=0.5)


def np_head(p: dict, s, a) -> np.ndarray:
    x = np.concatenate([s, a])
    out = np.tanh(x @ p["hid"]["w"] + p["hid"]["b"]) @ p["out"]["w"] + p["out"]["b"]
    return out + x @ p["lin"]["w"] if "lin" in p else out


@pytest.mark.parametrize(
    ("name", "columns"), [(n, ()) for n in AUX] + [("merged-linear", (2, 0)), ("bridge-mlp-skip", (1,))]
)
def test_loss_with_the_aux_head_against_numpy(name, columns):
    """The loss of a network with the head against a NumPy loop; with ``observation_columns`` only those
    observables' errors count (their mean)."""
    cfg = dataclasses.replace(AUX[name], observation_columns=columns)
    params = random_params(cfg, 3)
    batch = random_batch(5, 7)
    rng = np.random.default_rng(1)
    batch["observation"] = (rng.normal(size=(5, FUTURE + 1, Z)) * batch["mask"][..., None]).astype(np.float32)
    weight = np.array([1.0, 0.5, 2.0, 0.0, 1.0], np.float32)
    se, wsum = net.masked_sq_error(
        params, batch, jnp.asarray(weight), None, cfg.observation_weight, cfg.observation_columns
    )

    p = np_params(params)
    keep = list(columns) or list(range(Z))
    want = 0.0
    for i in range(5):
        u = np_encode(p, batch["obs"][i], batch["prev_action"][i], batch["valid"][i])
        u = np_connector(p["expand"], u) if "expand" in p else u
        for k, a in enumerate(batch["future_action"][i]):
            r = np_head(p["reward"], u, a)[0]
            z = np_head(p["observation"], u, a)
            err = (r - batch["reward"][i, k]) ** 2 + cfg.observation_weight * np.mean(
                (z[keep] - batch["observation"][i, k][keep]) ** 2
            )
            want += weight[i] * batch["mask"][i, k] * err
            u = np_connector(p["present" if k == 0 else "future"], np.concatenate([u, a]))
    np.testing.assert_allclose(float(se), want, rtol=2e-5)
    assert float(wsum) == pytest.approx(float((batch["mask"] * weight[:, None]).sum()))
    # at weight 0 the same network's loss is the reward loss alone (the head is ignored)
    se0, _ = net.masked_sq_error(params, batch, jnp.asarray(weight))
    assert float(se0) < float(se)


@pytest.fixture(scope="module")
def log(tmp_path_factory):
    df: pd.DataFrame = simulate_cartpole(30, 0, max_steps=80, seed=2)
    path = tmp_path_factory.mktemp("aux") / "log.csv"
    write_dataset(path, df)
    return read_dataset(
        path, Columns(("x", "x_dot", "theta"), ("action",), "reward", "episode", terminal="terminal")
    )


def test_windows_carry_the_observation_targets(log):
    cfg = MPENConfig(3, 3, past=2, future=3, state_dim=2, observation_weight=1.0)
    t = log.transitions
    norm = Normalizer.fit(t.obs)
    w = net.windows_for(cfg, t, norm, 3)
    obs_net = net.windows_for(
        dataclasses.replace(cfg, observation_weight=0.0), t, norm, 3, target="observation"
    )
    plain = net.windows_for(dataclasses.replace(cfg, observation_weight=0.0), t, norm, 3)
    np.testing.assert_array_equal(w.observation, obs_net.reward)
    np.testing.assert_array_equal(w.reward, plain.reward)
    assert plain.observation is None
    assert w.take(np.array([0, 2])).observation.shape == (2, 4, 3)


TC = TrainConfig(max_epochs=8, batch_size=64, patience=8)
NET = {"past": 2, "future": 3, "state_dim": 2, "observation_weight": 1.0}


@pytest.fixture(scope="module")
def fitted(log):
    return fit(log, NET, TC, seed=0)


def test_training_with_the_aux_head_end_to_end(log, fitted, tmp_path):
    model = fitted
    assert model.config.observation_weight == 1.0 and "observation" in model.params
    # the head learned: its error on the data is below the fresh network's
    cfg = model.config
    w = net.windows_for(cfg, log.transitions, model.obs_normalizer, 3)
    batch = {f: jnp.asarray(getattr(w, f)) for f in ("obs", "prev_action", "valid", "future_action", "mask")}
    batch["reward"], batch["observation"] = jnp.zeros_like(batch["mask"]), jnp.asarray(w.observation)
    ones = jnp.ones(len(w))
    head_only = {**model.params, "reward": jax.tree.map(jnp.zeros_like, model.params["reward"])}
    fresh = net.init_params(jax.random.PRNGKey(0), cfg)
    fresh = {**fresh, "reward": head_only["reward"]}
    trained_err = float(net.masked_sq_error(head_only, batch, ones, None, 1.0)[0])
    fresh_err = float(net.masked_sq_error(fresh, batch, ones, None, 1.0)[0])
    assert trained_err < 0.8 * fresh_err
    # model files: the head and the weight travel; weights without the head do not load
    save_model(tmp_path / "m", model)
    loaded = load_model(tmp_path / "m")
    assert loaded.config == model.config
    jax.tree.map(np.testing.assert_array_equal, loaded.params, model.params)
    broken = dataclasses.replace(model, params={k: v for k, v in model.params.items() if k != "observation"})
    save_model(tmp_path / "broken", broken)
    with pytest.raises(ValueError):
        load_model(tmp_path / "broken")


def test_fit_command_trains_the_same_network(log, fitted, tmp_path):
    """`mpen fit --observation-weight` gives the network of the library call with the same settings and
    seed (so also: same seed, same network)."""
    cols = ["--obs", "x,x_dot,theta", "--action", "action", "--reward", "reward", "--episode", "episode"]
    small = ["--past", "2", "--future", "3", "--state-dim", "2", "--max-epochs", "8", "--patience", "8"]
    res = invoke(
        "fit",
        "--data",
        log.path,
        *cols,
        "--terminal",
        "terminal",
        *small,
        "--batch-size",
        "64",
        "--observation-weight",
        "1",
        "--preset",
        "default",
        "--out",
        tmp_path / "m",
    )
    assert res.exit_code == 0, res.stderr
    model = load_model(tmp_path / "m")
    assert model.config == fitted.config
    jax.tree.map(np.testing.assert_array_equal, model.params, fitted.params)


def test_fit_command_names_the_head_columns(log, tmp_path):
    """`mpen fit --observation-columns` stores their indices among --obs; a column not among them, or the
    option without the head, is refused in one line."""
    cols = ["--obs", "x,x_dot,theta", "--action", "action", "--reward", "reward", "--episode", "episode"]
    small = ["--past", "2", "--future", "3", "--state-dim", "2", "--max-epochs", "2"]
    res = invoke(
        "fit", "--data", log.path, *cols, *small, "--observation-weight", "1",
        "--observation-columns", "theta,x", "--out", tmp_path / "m",
    )  # fmt: skip
    assert res.exit_code == 0, res.stderr
    assert load_model(tmp_path / "m").config.observation_columns == (2, 0)
    for extra, match in (
        (["--observation-weight", "1", "--observation-columns", "x,d0"], "'d0' is not an --obs column"),
        (["--observation-columns", "x"], "observation_columns needs observation_weight > 0"),
    ):
        res = invoke("fit", "--data", log.path, *cols, *small, *extra, "--out", tmp_path / "bad")
        assert res.exit_code == 2 and not (tmp_path / "bad").exists()
        lines = res.stderr.strip().splitlines()
        assert match in lines[-1] and "Traceback" not in res.stderr, res.stderr
