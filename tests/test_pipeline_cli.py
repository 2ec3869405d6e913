"""Tests for `mpen fit / evaluate / encode / plan / simulate` and the pipeline behind them: outputs against
independent references, reward-scale invariance, determinism, and one-line refusals (exit 2) of bad input."""

from __future__ import annotations

import json
import os
import pickle
import re
from pathlib import Path

import jax
import numpy as np
import pandas as pd
import pytest
from conftest import FUTURE, MAPPING, OBS, PAPER_NET, PAST, SMALL_NET, STATE, invoke

import mpen
from mpen.data.io import Columns, read_dataset, read_table
from mpen.data.simulate import simulate_cartpole, write_dataset
from mpen.deploy.files import flatten_tree
from mpen.models.checkpoint import MPENModel, load_model
from mpen.models.rcnn import ControlConfig
from mpen.models.recall import encode_transitions
from mpen.models.training import TrainConfig
from mpen.pipeline import evaluate, fit, plan


def log_frame() -> pd.DataFrame:
    """A small cart-pole log plus one 2-row episode (shorter than the past window)."""
    df = simulate_cartpole(50, 2, epsilon=0.3, max_steps=100, seed=0)
    short = df.iloc[:2].copy()
    short["episode"] = 999
    return pd.concat([df, short], ignore_index=True)


@pytest.fixture(scope="module")
def work(tmp_path_factory):
    base = tmp_path_factory.mktemp("pipeline")
    df = log_frame()
    write_dataset(base / "log.csv", df)
    res = invoke("fit", "--data", base / "log.csv", *MAPPING, *SMALL_NET, "--out", base / "model")
    assert res.exit_code == 0, (res.stdout, res.stderr, res.exception)
    return {"base": base, "df": df, "csv": base / "log.csv", "model": base / "model", "fit": res}


def assert_refused(res, match: str, *absent: Path) -> None:
    """Exit code 2, one line on stderr naming the problem, no traceback, nothing written."""
    assert res.exit_code == 2, (res.stdout, res.stderr, res.exception)
    assert isinstance(res.exception, SystemExit)
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("mpen: error: "), res.stderr
    assert "Traceback" not in res.stdout + res.stderr
    assert re.search(match, lines[0]), lines[0]
    for p in absent:
        assert not p.exists(), p
        assert not [q for q in p.parent.iterdir() if q.name.startswith(f".{p.name}.")], "temporary leftovers"


# --------------------------------------------------------------------------------------------------------
# fit


def test_fit_writes_a_model_with_its_columns(work):
    model = load_model(work["model"])
    assert model.config.past == PAST and model.config.future == FUTURE and model.config.state_dim == STATE
    assert model.action_labels == [0, 1, 2]
    assert model.meta["columns"]["obs"] == OBS and model.meta["columns"]["terminal"] == "terminal"
    assert 1 <= len(model.meta["val_loss"]) <= 3
    # the short episode was skipped with a warning; the reward targets are standardized on the used rows
    assert (
        "mpen: warning:" in work["fit"].stderr
        and "skipped 1 of 53 episodes shorter than 4 rows" in work["fit"].stderr
    )
    used = work["df"][work["df"].episode != 999]
    assert model.meta["data"]["rows"] == len(used) and model.meta["data"]["skipped_episodes"] == 1
    np.testing.assert_allclose(model.reward_scale, [used.reward.mean(), used.reward.std(ddof=0)], rtol=1e-12)
    assert "training" in work["fit"].stderr  # the rich progress bar


def test_reward_scale_does_not_matter_and_same_seed_same_model(work, tmp_path):
    """Plant costs in the thousands: rewards * 1000 + 5000 train the same network (standardized targets)."""
    df = work["df"].copy()
    df["reward"] = df["reward"] * 1000.0 + 5000.0
    write_dataset(tmp_path / "scaled.parquet", df)
    res = invoke("fit", "--data", tmp_path / "scaled.parquet", *MAPPING, *SMALL_NET, "--out", tmp_path / "m")
    assert res.exit_code == 0, res.stderr
    a, b = load_model(work["model"]), load_model(tmp_path / "m")
    np.testing.assert_allclose(b.meta["val_loss"], a.meta["val_loss"], rtol=1e-4)
    for x, y in zip(jax.tree.leaves(a.params), jax.tree.leaves(b.params), strict=True):
        np.testing.assert_allclose(x, y, atol=1e-4)
    # and the reported errors are in the reward's own units
    ra = evaluate(a, read_dataset(work["csv"], Columns.from_dict(a.meta["columns"]), a.action_labels))
    rb = evaluate(
        b, read_dataset(tmp_path / "scaled.parquet", Columns.from_dict(b.meta["columns"]), b.action_labels)
    )
    for ha, hb in zip(ra["horizons"], rb["horizons"], strict=True):
        np.testing.assert_allclose(hb["mse"], 1e6 * ha["mse"], rtol=1e-3)
        np.testing.assert_allclose(hb["mse_mean"], 1e6 * ha["mse_mean"], rtol=1e-6)
        np.testing.assert_allclose(hb["r2"], ha["r2"], atol=1e-3)


def test_restarts_keep_the_best_of_independent_trainings_on_one_split(work, tmp_path):
    """--restarts 3: three networks on the same validation episodes; each equals its own single training
    (train_mpens with that seed and the fit's split), and the one of lowest validation loss is the model."""
    from mpen.models.training import split_by_episode, train_mpens
    from mpen.pipeline import prepare_fit, restart_seeds, windows_for

    res = invoke(
        "fit",
        "--data",
        work["csv"],
        *MAPPING,
        *SMALL_NET,
        *PAPER_NET,
        "--seed",
        "5",
        "--restarts",
        "3",
        "--out",
        tmp_path / "m",
    )
    assert res.exit_code == 0, res.stderr
    model = load_model(tmp_path / "m")
    meta = model.meta
    r = meta["restarts"]
    assert r["seeds"] == restart_seeds(5, 3) and r["seeds"][0] == 5 and len(set(r["seeds"])) == 3
    assert (
        r["chosen"] == int(np.argmin(r["best_val_loss"]))
        and f"kept restart {r['chosen'] + 1} of 3; validation losses" in res.stderr
    )
    assert meta["val_loss"][meta["best_epoch"]] == min(r["best_val_loss"])
    data = read_dataset(work["csv"], Columns.from_dict(meta["columns"]), model.action_labels)
    setup = prepare_fit(
        data, {"past": PAST, "future": FUTURE, "state_dim": STATE}, TrainConfig(max_epochs=3, batch_size=64)
    )
    t = setup.data.transitions
    windows = windows_for(
        setup.config, t, model.obs_normalizer, len(model.action_labels), reward_scale=model.reward_scale
    )
    for k, s in enumerate(r["seeds"]):
        (one,) = train_mpens([windows], setup.config, setup.training, [s], split_seeds=[5])
        np.testing.assert_allclose(one.val_loss[one.best_epoch], r["best_val_loss"][k], rtol=1e-4)
        if k == r["chosen"]:
            for x, y in zip(jax.tree.leaves(one.params), jax.tree.leaves(model.params), strict=True):
                np.testing.assert_allclose(x, y, atol=1e-5)
    held = np.unique(windows.episode[split_by_episode(windows.episode, setup.training.val_fraction, 5)])
    assert meta["validation_episodes"] == [setup.data.episode_ids[i] for i in held]  # the plain fit's split
    assert "restarts" not in load_model(work["model"]).meta  # one restart records nothing extra


def test_restarts_on_folds_hold_out_different_episodes_and_record_what_is_unseen(work, tmp_path):
    """--val-split folds: restart k is the single training on fold k of the fit's split; the first restart is
    kept (losses on different episodes do not compare); validation_episodes lists the episodes that no
    network of the forecast trained on (the kept one's with the kept forecast, none left for a mean)."""
    from mpen.models.training import split_by_episode, train_mpens
    from mpen.pipeline import prepare_fit, windows_for

    common = ["--data", work["csv"], *MAPPING, *SMALL_NET, *PAPER_NET, "--seed", "5", "--restarts", "3"]
    res = invoke("fit", *common, "--val-split", "folds", "--out", tmp_path / "kept")
    assert res.exit_code == 0, res.stderr
    kept = load_model(tmp_path / "kept")
    r = kept.meta["restarts"]
    assert r["chosen"] == 0 and kept.meta["training"]["val_split"] == "folds"
    data = read_dataset(work["csv"], Columns.from_dict(kept.meta["columns"]), kept.action_labels)
    setup = prepare_fit(
        data, {"past": PAST, "future": FUTURE, "state_dim": STATE}, TrainConfig(max_epochs=3, batch_size=64)
    )
    windows = windows_for(
        setup.config,
        setup.data.transitions,
        kept.obs_normalizer,
        len(kept.action_labels),
        reward_scale=kept.reward_scale,
    )
    ids = setup.data.episode_ids
    for k, s in enumerate(r["seeds"]):
        (one,) = train_mpens([windows], setup.config, setup.training, [s], split_seeds=[5], split_folds=[k])
        np.testing.assert_allclose(one.val_loss[one.best_epoch], r["best_val_loss"][k], rtol=1e-4)
        held = np.unique(windows.episode[split_by_episode(windows.episode, 0.2, 5, fold=k)])
        assert r["validation_episodes"][k] == [ids[i] for i in held]
    assert len({tuple(v) for v in r["validation_episodes"]}) == 3  # three different held-out sets
    assert kept.meta["validation_episodes"] == r["validation_episodes"][0]
    res = invoke("fit", *common, "--val-split", "folds", "--forecast", "mean", "--out", tmp_path / "mean")
    assert res.exit_code == 0, res.stderr
    mean = load_model(tmp_path / "mean").meta
    unseen = set.intersection(*[set(v) for v in mean["restarts"]["validation_episodes"]])
    assert mean["validation_episodes"] == sorted(unseen)
    bad = invoke("fit", *common, "--val-split", "rotate", "--out", tmp_path / "bad")
    assert bad.exit_code == 2 and not (tmp_path / "bad").exists()
    none = invoke("fit", *common, "--val-split", "folds", "--val-fraction", "0", "--out", tmp_path / "bad")
    assert none.exit_code == 2 and "folds needs val_fraction > 0" in none.stderr
    assert not (tmp_path / "bad").exists()


def test_fit_on_every_episode_records_none_held_out(work, tmp_path):
    """--val-fraction 0: no episode is held out (the training loss picks the epoch); the model says so, and
    evaluating it on its validation episodes is refused with exit 2 while --split auto falls back to all."""
    res = invoke(
        "fit", "--data", work["csv"], *MAPPING, *SMALL_NET, "--val-fraction", "0", "--out", tmp_path / "m"
    )
    assert res.exit_code == 0, res.stderr
    meta = load_model(tmp_path / "m").meta
    assert meta["validation_episodes"] == [] and meta["training"]["val_fraction"] == 0.0
    assert meta["best_epoch"] == int(np.argmin(meta["val_loss"]))
    assert "training loss" in res.stderr and "validation loss" not in res.stderr
    base = ["evaluate", "--data", work["csv"], "--model", tmp_path / "m"]
    bad = invoke(*base, "--split", "validation")
    assert bad.exit_code == 2 and "no validation episodes" in bad.stderr
    auto = invoke(*base)
    assert auto.exit_code == 0, auto.stderr
    assert "the model has no validation episodes" in auto.stderr + auto.stdout


def test_input_noise_is_a_training_setting_of_fit(work, tmp_path):
    """--input-noise: recorded in the model's training settings and changes the network (against the same
    fit without it); a negative sd is refused with exit 2 and nothing written."""
    common = ["--data", work["csv"], *MAPPING, *SMALL_NET]
    res = invoke("fit", *common, "--input-noise", "0.3", "--out", tmp_path / "noisy")
    assert res.exit_code == 0, res.stderr
    noisy, plain = load_model(tmp_path / "noisy"), load_model(work["model"])
    assert noisy.meta["training"]["input_noise"] == 0.3 and "input_noise" not in plain.meta["training"]
    assert any(
        not np.array_equal(a, b)
        for a, b in zip(jax.tree.leaves(noisy.params), jax.tree.leaves(plain.params), strict=True)
    )
    assert_refused(
        invoke("fit", *common, "--input-noise", "-1", "--out", tmp_path / "bad"),
        "input_noise",
        tmp_path / "bad",
    )


def test_noise_window_weighs_the_targets_of_fit(work, tmp_path):
    """--noise-window: recorded with the weights' spread in the model, changes the network (against the
    same fit without it), and the model loads and evaluates; a window of 1 is refused with exit 2."""
    common = ["--data", work["csv"], *MAPPING, *SMALL_NET]
    res = invoke("fit", *common, "--noise-window", "9", "--out", tmp_path / "weighted")
    assert res.exit_code == 0, res.stderr
    weighted, plain = load_model(tmp_path / "weighted"), load_model(work["model"])
    assert weighted.meta["training"]["noise_window"] == 9 and "noise_window" not in plain.meta["training"]
    spread = weighted.meta["noise_weights"]
    assert spread["ridge_lags"] == PAST + 1 and spread["min"] < spread["median"] < spread["max"]
    assert "noise_weights" not in plain.meta
    assert any(
        not np.array_equal(a, b)
        for a, b in zip(jax.tree.leaves(weighted.params), jax.tree.leaves(plain.params), strict=True)
    )
    assert invoke("evaluate", "--data", work["csv"], "--model", tmp_path / "weighted").exit_code == 0
    assert_refused(
        invoke("fit", *common, "--noise-window", "1", "--out", tmp_path / "bad"),
        "noise_window",
        tmp_path / "bad",
    )


def test_a_mean_forecast_averages_the_restarts_and_keeps_the_kept_ones_state(work, tmp_path):
    """--forecast mean: every restart's network is stored; the forecast is their mean (checked against each
    network's own forecast), the state (encode) and the model's own network are the kept restart's."""
    from mpen.pipeline import predict_rewards, windows_for

    common = ["--data", work["csv"], *MAPPING, *SMALL_NET, "--seed", "5", "--restarts", "3"]
    res = invoke("fit", *common, "--forecast", "mean", "--out", tmp_path / "mean")
    assert res.exit_code == 0, res.stderr
    assert "reward forecast: the mean of 3 networks" in " ".join(res.stderr.split())
    assert invoke("fit", *common, "--out", tmp_path / "kept").exit_code == 0
    mean, kept = load_model(tmp_path / "mean"), load_model(tmp_path / "kept")
    assert mean.n_forecast_members == 3 and kept.forecast_members is None and kept.n_forecast_members == 1
    assert mean.meta["forecast"] == {"method": "mean", "restarts": [0, 1, 2]}
    chosen = mean.meta["restarts"]["chosen"]
    for a, b in zip(jax.tree.leaves(mean.params), jax.tree.leaves(kept.params), strict=True):
        np.testing.assert_array_equal(a, b)  # the model's own network: the kept restart, as without
    t = read_dataset(work["csv"], Columns.from_dict(mean.meta["columns"]), mean.action_labels).transitions
    w = windows_for(mean.config, t, mean.obs_normalizer, len(mean.action_labels), target="reward")
    each = [
        predict_rewards(
            MPENModel(**{**vars(kept), "params": jax.tree.map(lambda v, k=k: v[k], mean.forecast_members)}), w
        )
        for k in range(3)
    ]
    np.testing.assert_allclose(predict_rewards(mean, w), np.mean(each, axis=0), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(each[chosen], predict_rewards(kept, w), rtol=1e-6)
    np.testing.assert_allclose(predict_rewards(mean, w, members=False), each[chosen], rtol=1e-6)
    report, plain = evaluate(mean, work["csv"]), evaluate(kept, work["csv"])
    for h, p in zip(report["horizons"], plain["horizons"], strict=True):
        assert h["mse_state_network"] == pytest.approx(p["mse"], rel=1e-5)
        assert "mse_state_network" not in p
    enc = [
        invoke("encode", "--data", work["csv"], "--model", tmp_path / m, "--out", tmp_path / f"{m}.csv")
        for m in ("mean", "kept")
    ]
    assert all(r.exit_code == 0 for r in enc)
    pd.testing.assert_frame_equal(pd.read_csv(tmp_path / "mean.csv"), pd.read_csv(tmp_path / "kept.csv"))
    planned = invoke("plan", "--data", work["csv"], "--model", tmp_path / "mean", "--out", tmp_path / "pol")
    assert planned.exit_code == 0, planned.stderr
    assert mpen.load_policy(tmp_path / "pol") is not None
    bad = invoke("fit", *common, "--forecast", "median", "--out", tmp_path / "bad")
    assert bad.exit_code == 2 and "'median' is not one of 'kept', 'mean'" in bad.stderr
    assert not (tmp_path / "bad").exists()
    bad = invoke("fit", *common, "--set", "forecast=median", "--out", tmp_path / "bad")
    assert bad.exit_code == 2 and "forecast must be one of kept, mean" in bad.stderr
    assert not (tmp_path / "bad").exists()


# --------------------------------------------------------------------------------------------------------
# evaluate


def test_evaluate_against_independent_references(work, tmp_path):
    res = invoke("evaluate", "--data", work["csv"], "--model", work["model"], "--split", "all")
    assert res.exit_code == 0, res.stderr
    doc = json.loads(res.stdout)
    df = work["df"]
    assert doc["split"] == "all" and "scoring all 1,356 rows (53 episodes)" in res.stderr
    assert doc["rows"] == len(df) and [h["horizon"] for h in doc["horizons"]] == list(range(FUTURE + 1))
    lengths = df.groupby("episode").size().to_numpy()
    for h in doc["horizons"]:
        k = h["horizon"]
        # targets r_{t+k} exist for rows with k more rows in their episode (failures only end episodes)
        target = df.groupby("episode")["reward"].shift(-k).dropna().to_numpy()
        assert h["rows"] == np.maximum(lengths - k, 0).sum() == len(target)
        np.testing.assert_allclose(h["mse_mean"], target.var(), rtol=1e-10)
        np.testing.assert_allclose(h["r2"], 1 - h["mse"] / h["mse_mean"], rtol=1e-10)
        assert (
            0 < h["mse_ridge"] <= h["mse_mean"] * (1 + 1e-9)
        )  # in-sample ridge with intercept beats the mean
        assert h["mse"] > 0
    # --out writes the same document
    res = invoke(
        "evaluate",
        "--data",
        work["csv"],
        "--model",
        work["model"],
        "--split",
        "all",
        "--out",
        tmp_path / "e.json",
    )
    assert res.exit_code == 0 and res.stdout == ""
    assert json.loads((tmp_path / "e.json").read_text()) == doc


def test_ridge_reference_matches_a_hand_built_regression(work):
    """Horizon 0 with one lag: ridge on (normalized z_t, one-hot a_{t-1}, valid, one-hot a_t), built here."""
    model = load_model(work["model"])
    df = work["df"]
    data = read_dataset(work["csv"], Columns.from_dict(model.meta["columns"]), model.action_labels)
    report = evaluate(model, data, ridge_lags=1, ridge_alpha=0.5)
    z = (df[OBS].to_numpy() - model.obs_normalizer.mean) / model.obs_normalizer.std
    onehot = np.eye(3)[df.action.to_numpy()]
    prev = df.groupby("episode")["action"].shift(1)
    prev_hot = np.where(prev.notna().to_numpy()[:, None], np.eye(3)[prev.fillna(0).astype(int)], 0.0)
    x = np.concatenate([z, prev_hot, np.ones((len(df), 1)), onehot], axis=1)
    y = df.reward.to_numpy()
    xc, yc = x - x.mean(0), y - y.mean()
    coef = np.linalg.solve(xc.T @ xc + 0.5 * np.eye(x.shape[1]), xc.T @ yc)
    np.testing.assert_allclose(report["horizons"][0]["mse_ridge"], np.mean((yc - xc @ coef) ** 2), rtol=1e-5)


def test_ridge_fitted_on_other_rows_matches_a_hand_built_regression(work, tmp_path):
    """--ridge-train: the same ridge (one lag, horizon 0 and 2) fitted on one file and scored on another."""
    model = load_model(work["model"])
    df = work["df"]
    cols = Columns.from_dict(model.meta["columns"])
    fit_df, score_df = df[df.episode % 2 == 0], df[df.episode % 2 == 1]
    write_dataset(tmp_path / "fit.csv", fit_df)
    write_dataset(tmp_path / "score.csv", score_df)
    fit_on = read_dataset(tmp_path / "fit.csv", cols, model.action_labels)
    score = read_dataset(tmp_path / "score.csv", cols, model.action_labels)
    report = evaluate(model, score, ridge_lags=1, ridge_alpha=0.5, ridge_train=fit_on)

    def design(d: pd.DataFrame, h: int):
        z = (d[OBS].to_numpy() - model.obs_normalizer.mean) / model.obs_normalizer.std
        prev = d.groupby("episode")["action"].shift(1)
        prev_hot = np.where(prev.notna().to_numpy()[:, None], np.eye(3)[prev.fillna(0).astype(int)], 0.0)
        future = [
            np.eye(3)[d.groupby("episode")["action"].shift(-j).fillna(0).astype(int)] for j in range(h + 1)
        ]
        y = d.groupby("episode")["reward"].shift(-h)
        x = np.concatenate([z, prev_hot, np.ones((len(d), 1)), *future], axis=1)
        keep = y.notna().to_numpy()
        return x[keep], y.to_numpy()[keep]

    for h in (0, 2):
        (xf, yf), (xs, ys) = design(fit_df, h), design(score_df, h)
        xm, ym = xf.mean(0), yf.mean()
        coef = np.linalg.solve((xf - xm).T @ (xf - xm) + 0.5 * np.eye(xf.shape[1]), (xf - xm).T @ (yf - ym))
        want = np.mean((ys - ym - (xs - xm) @ coef) ** 2)
        got = report["horizons"][h]
        np.testing.assert_allclose(got["mse_ridge_train"], want, rtol=1e-5)
        assert got["mse_ridge_train"] > got["mse_ridge"]  # out of sample: worse than fitted on itself
    # the CLI: JSON and CSV carry it; without --ridge-train nothing changes
    res = invoke(
        "evaluate",
        "--data",
        tmp_path / "score.csv",
        "--model",
        work["model"],
        "--ridge-lags",
        "1",
        "--ridge-alpha",
        "0.5",
        "--ridge-train",
        tmp_path / "fit.csv",
        "--out",
        tmp_path / "e.csv",
    )
    assert res.exit_code == 0, res.stderr
    table = pd.read_csv(tmp_path / "e.csv")
    np.testing.assert_allclose(
        table["mse_ridge_train"][:3], [h["mse_ridge_train"] for h in report["horizons"][:3]]
    )
    res = invoke("evaluate", "--data", tmp_path / "score.csv", "--model", work["model"])
    assert "mse_ridge_train" not in res.stdout
    res = invoke(
        "evaluate",
        "--data",
        tmp_path / "score.csv",
        "--model",
        work["model"],
        "--ridge-train",
        tmp_path / "fit.csv",
        "--out",
        tmp_path / "fit.csv",
    )
    assert_refused(res, "--out")


# --------------------------------------------------------------------------------------------------------
# encode


@pytest.mark.parametrize("ext", ["csv", "parquet", "npz"])
def test_encode_gives_every_row_in_file_order(work, tmp_path, ext):
    df = work["df"]
    # interleave two episodes' rows in the file: each episode's rows stay in time order
    first, second = df[df.episode == 0], df[df.episode == 1]
    mixed = pd.concat([first, second]).sort_values("t", kind="stable")
    mixed = pd.concat([mixed, df[df.episode > 1]], ignore_index=True)
    write_dataset(tmp_path / "mixed.csv", mixed)
    res = invoke(
        "encode", "--data", tmp_path / "mixed.csv", "--model", work["model"], "--out", tmp_path / f"s.{ext}"
    )
    assert res.exit_code == 0, res.stderr
    out = read_table(tmp_path / f"s.{ext}")
    assert list(out.columns) == ["row", "episode", "t", *[f"state_{j}" for j in range(STATE)]]
    np.testing.assert_array_equal(out["row"], np.arange(len(mixed)))
    np.testing.assert_array_equal(out["episode"].astype(int), mixed.episode)
    np.testing.assert_array_equal(out["t"].astype(int), mixed.t)
    # states equal the JAX recall of the sorted file
    model = load_model(work["model"])
    data = read_dataset(work["csv"], Columns.from_dict(model.meta["columns"]), model.action_labels)
    want = pd.DataFrame(encode_transitions(model, data.transitions), columns=out.columns[3:])
    want["key"] = list(zip(df.episode.to_numpy()[data.rows], df.t.to_numpy()[data.rows], strict=True))
    got = out.assign(key=list(zip(out.episode.astype(int), out.t.astype(int), strict=True)))
    merged = got.merge(want, on="key", suffixes=("", "_want"))
    assert len(merged) == len(df)
    for j in range(STATE):
        np.testing.assert_allclose(merged[f"state_{j}"], merged[f"state_{j}_want"], atol=1e-6)


# --------------------------------------------------------------------------------------------------------
# plan


def test_plan_writes_a_loadable_policy(work, tmp_path):
    res = invoke(
        "plan", "--data", work["csv"], "--model", work["model"], "--out", tmp_path / "p", "--bins", "4"
    )
    assert res.exit_code == 0, res.stderr
    assert "policy in" in res.stderr
    policy = mpen.load_policy(tmp_path / "p")
    assert policy.obs_names == OBS and policy.action_labels == [0, 1, 2]
    assert policy.n_states == 4**STATE and policy.meta["table"]["gamma"] == 0.9
    policy.reset()
    assert all(policy.act(z) in (0, 1, 2) for z in work["df"][OBS].to_numpy()[:20])
    # same inputs, same policy
    res = invoke(
        "plan", "--data", work["csv"], "--model", work["model"], "--out", tmp_path / "q", "--bins", "4"
    )
    np.testing.assert_array_equal(mpen.load_policy(tmp_path / "q").controller.table, policy.controller.table)
    # and replanning into the same directory replaces it
    res = invoke(
        "plan", "--data", work["csv"], "--model", work["model"], "--out", tmp_path / "p", "--gamma", "0.5"
    )
    assert res.exit_code == 0 and mpen.load_policy(tmp_path / "p").meta["table"]["gamma"] == 0.5


@pytest.mark.parametrize("method", ["nfq", "rcnn"])
def test_plan_with_a_network_controller(work, tmp_path, method):
    args = ["plan", "--data", work["csv"], "--model", work["model"], "--method", method, "--steps", "5"]
    args += ["--iterations", "2"] if method == "nfq" else ["--horizon", "4"]
    res = invoke(*args, "--out", tmp_path / "p")
    assert res.exit_code == 0, res.stderr
    assert f"{method} policy in" in res.stderr
    policy = mpen.load_policy(tmp_path / "p")
    assert policy.kind == "network" and policy.meta["method"] == method
    policy.reset()
    assert all(policy.act(z) in (0, 1, 2) for z in work["df"][OBS].to_numpy()[:20])
    again = invoke(*args, "--out", tmp_path / "q")
    assert again.exit_code == 0
    for k, v in flatten_tree(policy.controller.head).items():
        np.testing.assert_array_equal(flatten_tree(mpen.load_policy(tmp_path / "q").controller.head)[k], v)
    # table settings do not apply, and nothing is written
    res = invoke(*args, "--bins", "4", "--out", tmp_path / "r")
    assert_refused(res, f"--bins: not an option of --method {method}", tmp_path / "r")


def test_plan_refuses_network_options_for_a_grid(work, tmp_path):
    res = invoke(
        "plan", "--data", work["csv"], "--model", work["model"], "--iterations", "3", "--out", tmp_path / "p"
    )
    assert_refused(res, "--iterations: not an option of --method fixed", tmp_path / "p")


def test_plan_refuses_an_unknown_action_label(work, tmp_path):
    df = work["df"].copy()
    df.loc[17, "action"] = 7
    write_dataset(tmp_path / "d.csv", df)
    res = invoke("plan", "--data", tmp_path / "d.csv", "--model", work["model"], "--out", tmp_path / "p")
    assert_refused(
        res, r"action label 7 at row 17 \(line 19\) was not in the model's training data", tmp_path / "p"
    )


def test_continuous_actions_fit_evaluate_and_plan_on_an_action_set(tmp_path):
    rng = np.random.default_rng(0)
    n = 300
    df = pd.DataFrame({"u": rng.normal(size=n), "v": rng.normal(size=n), "ep": np.repeat(np.arange(6), 50)})
    df["y"] = np.r_[0.0, np.cumsum(df.u.to_numpy())[:-1]] * 0.1
    df["r"] = -(df.y**2) * 1000  # a cost in the thousands
    path = tmp_path / "c.parquet"
    write_dataset(path, df)
    data = read_dataset(path, Columns(("y",), ("u", "v"), "r", "ep"))
    model = fit(data, {"past": 2, "future": 2, "state_dim": 2}, TrainConfig(max_epochs=2, batch_size=64))
    assert model.action_labels is None and model.config.action_dim == 2
    report = evaluate(model, data)
    assert report["rows"] == n and len(report["horizons"]) == 3
    policy = plan(model, data, action_set=np.array([[-1.0, 0.0], [1.0, 0.0], [0.0, 1.0]]))  # the table
    assert policy.action_labels is None and policy.n_actions == 3
    assert policy.act([0.5]).tolist() in policy.action_set.tolist()
    controlled = plan(model, data, "rcnn", ControlConfig(steps=3, batch_size=8), action_set=policy.action_set)
    assert controlled.n_actions == 3 and controlled.act([0.5]).tolist() in policy.action_set.tolist()
    with pytest.raises(ValueError, match="distinct, finite"):
        plan(model, data, action_set=np.array([[0.0, 0.0], [0.0, 0.0]]))


def test_plan_refuses_action_levels_for_discrete_actions(work, tmp_path):
    res = invoke(
        "plan",
        "--data",
        work["csv"],
        "--model",
        work["model"],
        "--action-levels",
        "-1,1",
        "--out",
        tmp_path / "p",
    )
    assert_refused(res, "--action-levels is for models trained on continuous actions", tmp_path / "p")


# --------------------------------------------------------------------------------------------------------
# bad input: one line on stderr, exit code 2, nothing written


def _modified(work, tmp_path, name: str, edit) -> Path:
    df = work["df"].copy().astype({"x_dot": object, "t": object})
    edit(df)
    write_dataset(tmp_path / name, df)
    return tmp_path / name


BAD_DATA = {
    "misspelled": (
        None,
        ["--obs", "x,x_dt,theta"],
        r"observation column 'x_dt' not found in .*log\.csv; did you mean 'x_dot'\? available columns: "
        r"episode, t, x, x_dot, theta, action, reward, terminal, behaviour$",
    ),
    "missing-reward": (
        None,
        ["--reward", "cost"],
        r"reward column 'cost' not found .* available columns: episode, t, x",
    ),
    "non-numeric": (
        lambda d: d.__setitem__("x_dot", d.x_dot.where(d.index != 5, "fast")),
        [],
        r"column 'x_dot' has a non-numeric value 'fast' at row 5 \(line 7\)",
    ),
    "nan": (
        lambda d: d.__setitem__("x_dot", d.x_dot.where(d.index != 9, np.nan)),
        [],
        r"column 'x_dot' has a missing or NaN value at row 9",
    ),
    "inf": (
        lambda d: d.__setitem__("x_dot", d.x_dot.where(d.index != 9, np.inf)),
        [],
        r"column 'x_dot' has an infinite value at row 9",
    ),
    "unsorted": (
        lambda d: d.__setitem__("t", d.t.where(d.index != 3, 0)),
        [],
        r"time column 't' is not increasing in episode 0: 0 after 2 at row 3",
    ),
    "duplicate": (
        lambda d: d.__setitem__("t", d.t.where(d.index != 3, 2)),
        [],
        r"duplicate time 2 in column 't' of episode 0 \(row 2 \(line 4\) and row 3",
    ),
    "all-short": (None, ["--past", "500"], r"every episode is shorter than 501 rows \(the past window"),
    "bad-setting": (None, ["--connector", "lstm"], r"Invalid value for '--connector'.*'lstm' is not one of"),
    "bad-training": (None, ["--max-epochs", "0"], r"max_epochs must be at least 1"),
    "bad-restarts": (None, ["--restarts", "0"], r"restarts must be an integer in 1\.\.64, got 0"),
    "terminal-mid-episode": (
        lambda d: d.__setitem__("terminal", d.index == 4),
        [],
        r"terminal row 4 \(line 6\) is not the last row of episode 0",
    ),
}


@pytest.mark.parametrize("case", list(BAD_DATA))
def test_fit_refuses_bad_input(work, tmp_path, case):
    edit, extra, match = BAD_DATA[case]
    data = work["csv"] if edit is None else _modified(work, tmp_path, "log.csv", edit)
    pairs = MAPPING + SMALL_NET
    args = dict(zip(pairs[::2], pairs[1::2], strict=True))
    args |= dict(zip(extra[::2], extra[1::2], strict=True))
    res = invoke("fit", "--data", data, *[x for kv in args.items() for x in kv], "--out", tmp_path / "m")
    assert_refused(res, match, tmp_path / "m")


def test_file_level_refusals(work, tmp_path):
    res = invoke("fit", "--data", tmp_path / "nope.csv", *MAPPING, "--out", tmp_path / "m")
    assert_refused(res, r"data file .*nope\.csv not found", tmp_path / "m")
    (tmp_path / "d.xlsx").write_text("x")
    res = invoke("fit", "--data", tmp_path / "d.xlsx", *MAPPING, "--out", tmp_path / "m")
    assert_refused(res, r"unknown file type '\.xlsx'; use \.csv, \.parquet or \.npz", tmp_path / "m")
    res = invoke("encode", "--data", work["csv"], "--model", work["model"], "--out", tmp_path / "s.json")
    assert_refused(res, r"unknown file type '\.json'", tmp_path / "s.json")
    # an existing directory that is not a model directory is never replaced
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("keep me")
    res = invoke("fit", "--data", work["csv"], *MAPPING, *SMALL_NET, "--out", tmp_path / "mine")
    assert_refused(res, r"non-empty directory that is not an mpen-model directory")
    assert (tmp_path / "mine" / "notes.txt").read_text() == "keep me"
    res = invoke("plan", "--data", work["csv"], "--model", work["model"], "--out", tmp_path / "mine")
    assert_refused(res, r"not an mpen-policy directory")


class Planted:
    def __reduce__(self):
        return (os.makedirs, (os.environ["MPEN_TEST_MARKER"],))


@pytest.mark.parametrize("kind", ["bad-json", "version", "planted-pickle", "policy-dir", "missing"])
def test_bad_model_directories(work, tmp_path, monkeypatch, kind):
    import shutil

    marker = tmp_path / "pwned"
    monkeypatch.setenv("MPEN_TEST_MARKER", str(marker))
    m = tmp_path / "m"
    shutil.copytree(work["model"], m)
    cfg = json.loads((m / "config.json").read_text())
    match = {
        "bad-json": r"model config:? .*config\.json is not valid JSON",
        "version": r"has format version 99; this mpen reads version 1",
        "planted-pickle": r"weights file .* is corrupt or not safetensors",
        "policy-dir": r"is not an mpen-model file \(format 'mpen-policy'\)",
        "missing": r"model directory .* not found",
    }[kind]
    if kind == "bad-json":
        (m / "config.json").write_text("{")
    elif kind == "version":
        (m / "config.json").write_text(json.dumps({**cfg, "format_version": 99}))
    elif kind == "planted-pickle":
        (m / "weights.safetensors").write_bytes(pickle.dumps(Planted()))
    elif kind == "policy-dir":
        (m / "config.json").write_text(json.dumps({**cfg, "format": "mpen-policy"}))
    else:
        shutil.rmtree(m)
    for cmd, out in (
        ("evaluate", tmp_path / "e.json"),
        ("encode", tmp_path / "s.csv"),
        ("plan", tmp_path / "p"),
    ):
        res = invoke(cmd, "--data", work["csv"], "--model", m, "--out", out)
        assert_refused(res, match, out)
    assert not marker.exists()


def test_simulate_command_is_deterministic(tmp_path):
    for name in ("a.csv", "b.csv"):
        res = invoke(
            "simulate",
            "--out",
            tmp_path / name,
            "--episodes",
            5,
            "--behaviour-episodes",
            1,
            "--max-steps",
            50,
        )
        assert res.exit_code == 0, res.stderr
    assert (tmp_path / "a.csv").read_bytes() == (tmp_path / "b.csv").read_bytes()
    df = pd.read_csv(tmp_path / "a.csv")
    assert df.episode.nunique() == 6 and set(df.behaviour) == {"random", "controller"}
    res = invoke("simulate", "--out", tmp_path / "c.csv", "--episodes", 0)
    assert_refused(res, r"ask for at least one episode", tmp_path / "c.csv")


def test_model_without_columns_is_refused_by_later_commands(work, tmp_path):
    from mpen.models.checkpoint import save_model

    model = load_model(work["model"])
    bare = MPENModel(
        model.config, model.params, model.obs_normalizer, model.action_labels, model.reward_scale, {}
    )
    save_model(tmp_path / "bare", bare)
    res = invoke("evaluate", "--data", work["csv"], "--model", tmp_path / "bare")
    assert_refused(res, r"the model does not record its data columns")
    # unless the columns are named on the command line
    res = invoke(
        "encode",
        "--data",
        work["csv"],
        "--model",
        tmp_path / "bare",
        "--out",
        tmp_path / "s.csv",
        "--obs",
        "x,x_dot,theta",
        "--action",
        "action",
        "--reward",
        "reward",
    )
    assert res.exit_code == 0, res.stderr
    assert len(read_table(tmp_path / "s.csv")) == len(work["df"])


def test_failures_left_unnamed_are_warned_about_and_a_plan_without_signal_refused(work, tmp_path):
    """The log's failures without their column: `fit` warns with the flags to use; `plan --method table`
    refuses in one line (its rows would all carry reward 0, the failing last rows being left out) and
    writes nothing; with --terminal-on-last the failures count again and it plans."""
    df = work["df"].drop(columns=["terminal"])
    write_dataset(tmp_path / "log.csv", df)
    mapping = [a for a in MAPPING if a not in ("--terminal", "terminal")]
    res = invoke("fit", "--data", tmp_path / "log.csv", *mapping, *SMALL_NET, "--out", tmp_path / "model")
    assert res.exit_code == 0, res.stderr
    warning = next(line for line in res.stderr.splitlines() if line.startswith("mpen: warning:"))
    assert (
        "lowest reward (-1)" in warning and "50 of 53 episodes" in warning and "--terminal-on-last" in warning
    )
    plan = ["plan", "--data", tmp_path / "log.csv", "--model", tmp_path / "model", "--bins", "4"]
    res = invoke(*plan, "--out", tmp_path / "p")
    assert res.exit_code == 2 and not (tmp_path / "p").exists()
    error = res.stderr.strip().splitlines()[-1]
    assert error.startswith("mpen: error: every reward the planner would learn from is 0"), res.stderr
    assert "--terminal-on-last" in error
    assert "mpen: warning" not in res.stderr, "the hint once, in the refusal"
    res = invoke(*plan, "--terminal-on-last", "--out", tmp_path / "q")
    assert res.exit_code == 0, res.stderr
    assert "mpen: warning" not in res.stderr and mpen.load_policy(tmp_path / "q").meta["iterations"] > 1
