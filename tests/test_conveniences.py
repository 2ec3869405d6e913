"""What users expect of the CLI and API: progress off a terminal, validation episodes and evaluate --split,
training metrics and figures, CSV reports, encode --keep-columns, TensorBoard, --version, python -m mpen,
py.typed, enum choices, help texts that match the code, `mpen config`, "did you mean", DataFrames, a batched
predict(), and the gymnasium registration with max_episode_steps and render_mode="rgb_array"."""

from __future__ import annotations

import importlib.resources
import io
import re
import struct
import subprocess
import sys

import gymnasium
import jax
import numpy as np
import pandas as pd
import pytest
from conftest import FUTURE, MAPPING, OBS, SMALL_NET, STATE, assert_refused, invoke
from PIL import Image

import mpen
from mpen.data.io import read_dataset
from mpen.data.simulate import write_dataset
from mpen.data.windows import make_windows
from mpen.models.checkpoint import load_model
from mpen.models.mpen import masked_sq_error
from mpen.pipeline import encode, evaluate, model_columns, plan
from mpen.rl.nfq import NFQConfig


def progress_lines(stderr: str, what: str) -> list[tuple[int, int, int]]:
    """(done, total, percent) of every plain progress line of ``what``."""
    pat = re.compile(rf"^mpen: {what}: \w+ ([\d,]+) of ([\d,]+) \((\d+) %\)")
    out = []
    for line in stderr.splitlines():
        m = pat.match(line)
        if m:
            out.append(tuple(int(g.replace(",", "")) for g in m.groups()))
    return out


def covers_every_tenth(lines: list[tuple[int, int, int]], total: int) -> bool:
    tenths = {10 * done // total for done, _, _ in lines}
    return set(range(1, 11)) <= tenths


# --------------------------------------------------------------------------------------------------------
# progress when stderr is not a terminal


def test_fit_prints_a_progress_line_per_tenth_of_training(fitted, tmp_path, monkeypatch):
    monkeypatch.setenv("MPEN_PROGRESS_SECONDS", "0")  # every tenth (by default at most one line in 10 s)
    args = dict(zip(SMALL_NET[::2], SMALL_NET[1::2], strict=True)) | {
        "--max-epochs": "20",
        "--patience": "20",
    }
    res = invoke(
        "fit",
        "--data",
        fitted["csv"],
        *MAPPING,
        *[x for kv in args.items() for x in kv],
        "--out",
        tmp_path / "m",
    )
    assert res.exit_code == 0, res.stderr
    lines = progress_lines(res.stderr, "training")
    assert lines and all(total == 20 for _, total, _ in lines)
    assert covers_every_tenth(lines, 20)
    assert [d for d, _, _ in lines] == sorted({d for d, _, _ in lines})  # in order, none twice


@pytest.mark.parametrize(
    ("method", "extra", "total"),
    [("nfq", ["--iterations", "10", "--steps", "3"], 10), ("rcnn", ["--steps", "20", "--horizon", "3"], 20)],
)
def test_plan_with_a_network_prints_progress(fitted, tmp_path, method, extra, total, monkeypatch):
    monkeypatch.setenv("MPEN_PROGRESS_SECONDS", "0")  # every tenth (by default at most one line in 10 s)
    res = invoke(
        "plan",
        "--data",
        fitted["csv"],
        "--model",
        fitted["model"],
        "--method",
        method,
        *extra,
        "--out",
        tmp_path / "p",
    )
    assert res.exit_code == 0, res.stderr
    lines = progress_lines(res.stderr, method)
    assert all(t == total for _, t, _ in lines) and covers_every_tenth(lines, total)


# --------------------------------------------------------------------------------------------------------
# validation episodes, evaluate --split, metrics, figures, CSV


def test_fit_records_the_validation_episodes_it_early_stopped_on(fitted):
    """Recomputing the validation loss of the kept weights on the recorded episodes gives the logged one."""
    model = load_model(fitted["model"])
    val = model.meta["validation_episodes"]
    assert val and set(val) < set(fitted["df"].episode)
    data = read_dataset(fitted["csv"], model_columns(model), model.action_labels)
    held = data.select([i for i, e in enumerate(data.episode_ids) if e in set(val)])
    cfg = model.config
    w = make_windows(held.transitions, cfg.past, cfg.future, model.obs_normalizer, 3, model.reward_scale)
    batch = {f: getattr(w, f) for f in ("obs", "prev_action", "valid", "future_action", "reward", "mask")}
    se, n = masked_sq_error(jax.tree.map(np.asarray, model.params), batch, np.ones(len(w), np.float32))
    np.testing.assert_allclose(float(se / n), model.meta["val_loss"][model.meta["best_epoch"]], rtol=1e-4)


def test_evaluate_scores_the_validation_episodes_of_the_training_file(fitted, tmp_path):
    model = load_model(fitted["model"])
    df, val = fitted["df"], set(model.meta["validation_episodes"])
    base = ["evaluate", "--data", fitted["csv"], "--model", fitted["model"]]
    runs = {
        split: invoke(*base, *(["--split", split] if split else []))
        for split in ("", "validation", "train", "all")
    }
    assert all(r.exit_code == 0 for r in runs.values()), [r.stderr for r in runs.values()]
    docs = {k: pd.read_json(io.StringIO(r.stdout), typ="series") for k, r in runs.items()}
    n_val = int(df.episode.isin(val).sum())
    assert docs[""]["split"] == "validation" and docs[""]["rows"] == n_val == docs["validation"]["rows"]
    assert (
        f"mpen: scoring the {len(val)} validation episodes ({n_val:,} rows) of the model's training data"
        in runs[""].stderr
    )
    lengths = df.groupby("episode").size()
    trained = lengths[~lengths.index.isin(val) & (lengths >= model.meta["min_episode_length"])]
    assert docs["train"]["rows"] == trained.sum() and docs["all"]["rows"] == len(df)
    # another file: all rows by default, and no validation split to pick
    other = df.assign(x=df.x * 1.01)
    write_dataset(tmp_path / "other.csv", other)
    res = invoke("evaluate", "--data", tmp_path / "other.csv", "--model", fitted["model"])
    assert (
        res.exit_code == 0
        and "scoring all" in res.stderr
        and "other than the model's training data" in res.stderr
    )
    res = invoke(
        "evaluate", "--data", tmp_path / "other.csv", "--model", fitted["model"], "--split", "validation"
    )
    assert_refused(res, r"--split validation needs the model's training data")


def test_fit_writes_metrics_and_a_loss_figure(fitted):
    model = load_model(fitted["model"])
    metrics = pd.read_csv(fitted["model"] / "metrics.csv")
    assert list(metrics.columns) == ["epoch", "train_loss", "val_loss", "best"]
    np.testing.assert_array_equal(metrics.epoch, np.arange(1, len(model.meta["val_loss"]) + 1))
    np.testing.assert_allclose(metrics.train_loss, model.meta["train_loss"], rtol=1e-12)
    np.testing.assert_allclose(metrics.val_loss, model.meta["val_loss"], rtol=1e-12)
    assert metrics.best.tolist() == [int(i == model.meta["best_epoch"]) for i in range(len(metrics))]
    with Image.open(fitted["model"] / "loss.png") as img:
        assert img.format == "PNG" and img.size[0] > 100


def test_evaluate_writes_csv_by_extension_and_a_figure(fitted, tmp_path):
    base = ["evaluate", "--data", fitted["csv"], "--model", fitted["model"], "--split", "all"]
    res = invoke(*base, "--out", tmp_path / "e.csv", "--figure", tmp_path / "h.png")
    assert res.exit_code == 0, res.stderr
    table = pd.read_csv(tmp_path / "e.csv")
    doc = evaluate(load_model(fitted["model"]), fitted["csv"])
    assert list(table.columns) == ["horizon", "rows", "mse", "r2", "mse_mean", "mse_ridge", "split"]
    assert table.horizon.tolist() == list(range(FUTURE + 1)) and set(table.split) == {"all"}
    for key in ("rows", "mse", "r2", "mse_mean", "mse_ridge"):
        np.testing.assert_allclose(table[key], [h[key] for h in doc["horizons"]], rtol=1e-6)
    with Image.open(tmp_path / "h.png") as img:
        assert img.format == "PNG"
    res = invoke(*base, "--out", tmp_path / "e.txt")
    assert_refused(res, r"unknown file type '\.txt'; use \.json or \.csv", tmp_path / "e.txt")


@pytest.mark.parametrize("ext", ["csv", "parquet"])
def test_encode_keep_columns_carries_the_input_along(fitted, tmp_path, ext):
    base = ["encode", "--data", fitted["csv"], "--model", fitted["model"]]
    assert invoke(*base, "--out", tmp_path / "plain.csv").exit_code == 0
    res = invoke(*base, "--keep-columns", "--out", tmp_path / f"kept.{ext}")
    assert res.exit_code == 0, res.stderr
    kept = pd.read_csv(tmp_path / "kept.csv") if ext == "csv" else pd.read_parquet(tmp_path / "kept.parquet")
    plain, df = pd.read_csv(tmp_path / "plain.csv"), fitted["df"]
    states = [f"state_{j}" for j in range(STATE)]
    assert list(kept.columns) == [*df.columns, *states]
    pd.testing.assert_frame_equal(kept[df.columns].astype(df.dtypes.to_dict()), df, check_exact=False)
    np.testing.assert_allclose(kept[states].to_numpy(), plain[states].to_numpy(), rtol=1e-6)


def test_tensorboard_logs_the_training_curves(fitted, tmp_path):
    pytest.importorskip("tensorboardX")
    from tensorboardX.proto import event_pb2

    res = invoke(
        "fit",
        "--data",
        fitted["csv"],
        *MAPPING,
        *SMALL_NET,
        "--tensorboard",
        tmp_path / "tb",
        "--out",
        tmp_path / "m",
    )
    assert res.exit_code == 0, res.stderr
    (events,) = list((tmp_path / "tb").glob("events.out.tfevents.*"))
    data, scalars, i = events.read_bytes(), {}, 0
    while i < len(data):  # TFRecord: length, crc, payload, crc
        (n,) = struct.unpack("<Q", data[i : i + 8])
        e = event_pb2.Event.FromString(data[i + 12 : i + 12 + n])
        for v in e.summary.value:
            scalars.setdefault(v.tag, {})[e.step] = v.simple_value
        i += 12 + n + 4
    metrics = pd.read_csv(tmp_path / "m" / "metrics.csv")
    for tag, col in (("loss/train", "train_loss"), ("loss/validation", "val_loss")):
        assert sorted(scalars[tag]) == metrics.epoch.tolist()
        np.testing.assert_allclose([scalars[tag][k] for k in metrics.epoch], metrics[col], rtol=1e-6)


# --------------------------------------------------------------------------------------------------------
# the command itself


def test_version_and_python_dash_m():
    res = invoke("--version")
    assert res.exit_code == 0 and res.stdout.strip() == f"mpen {mpen.__version__}"
    out = subprocess.run(
        [sys.executable, "-m", "mpen", "--version"], capture_output=True, text=True, check=True
    )
    assert out.stdout.strip() == f"mpen {mpen.__version__}"
    assert (importlib.resources.files("mpen") / "py.typed").is_file()


def _help(*args) -> str:
    res = invoke(*args, "--help", env={"COLUMNS": "2000", "TERMINAL_WIDTH": "2000"})
    assert res.exit_code == 0
    return " ".join(res.stdout.replace("│", " ").split())


def test_help_texts_match_the_code():
    from mpen.experiments.config import ExperimentConfig, reduced

    q = reduced(ExperimentConfig())
    text = _help("reproduce")
    p, epochs = q.protocol, q.mpen.training.max_epochs
    want = f"{q.trials} trials, {p.budget:,} transitions each, {p.eval_runs} evaluation runs per point, "
    assert want + f"MPEN training capped at {epochs} epochs" in text
    from mpen.experiments.conditions import PAPER_CONDITIONS

    assert "`mpen config` lists all" in text and f"{','.join(PAPER_CONDITIONS)} for paper and" in text
    plan_help = _help("plan")
    assert "auto (the default): lqr" in plan_help
    assert "auto|fixed|uniform|sigma|quantile|nfq|rcnn" in plan_help
    assert "paper|recommended|efficient" in plan_help and "(default paper)" in plan_help
    assert "(pi)" not in plan_help  # no such method
    assert "validation|train|all" in _help("evaluate") or "auto|validation|train|all" in _help("evaluate")


def test_mpen_config_lists_every_key_with_its_type_and_default():
    from mpen.experiments.conditions import CONDITIONS
    from mpen.experiments.config import ExperimentConfig, override, setting_keys

    res = invoke("config")
    assert res.exit_code == 0, res.stderr
    cfg, listed = ExperimentConfig(), {}
    for line in res.stdout.splitlines()[:-1]:
        if line.startswith("--preset "):  # the presets' overrides (tests/test_state_options.py)
            continue
        key, kind, *default = line.split()
        listed[key] = (kind, " ".join(default))
    assert set(listed) == {k for k, _, _ in setting_keys(cfg)}
    for key, (_, default) in listed.items():
        assert override(cfg, key, default) == cfg, key  # the listed default is the default
    assert listed["table.gamma"] == ("float", "0.9") and listed["trials"] == ("int", "25")
    assert all(c in res.stdout.splitlines()[-1] for c in CONDITIONS)


def test_a_misspelled_key_names_the_closest_one(tmp_path):
    res = invoke("reproduce", "--set", "table.gama=0.99", "--out", tmp_path / "r")
    assert_refused(res, r"unknown setting 'table\.gama'; did you mean 'table\.gamma'\?", tmp_path / "r")


def test_usage_errors_are_one_line(fitted, tmp_path):
    res = invoke("fit", "--data", fitted["csv"], *MAPPING, "--max-epochs", "many", "--out", tmp_path / "m")
    assert_refused(res, r"Invalid value for '--max-epochs'.*\(see 'mpen fit --help'\)", tmp_path / "m")
    res = invoke("evaluate", "--data", fitted["csv"], "--model", fitted["model"], "--splt", "all")
    assert_refused(res, r"No such option: --splt")


# --------------------------------------------------------------------------------------------------------
# the Python API


def test_the_api_takes_dataframes_and_paths(fitted):
    model, df = load_model(fitted["model"]), fitted["df"]
    data = read_dataset(fitted["csv"], model_columns(model), model.action_labels)
    np.testing.assert_array_equal(encode(model, df), encode(model, data))
    np.testing.assert_array_equal(encode(model, fitted["csv"]), encode(model, data))
    a, b = evaluate(model, df), evaluate(model, data)
    assert a["horizons"] == b["horizons"]
    np.testing.assert_array_equal(plan(model, df).controller.table, plan(model, data).controller.table)
    # the Dataset read from a DataFrame is the training data: the validation split applies
    assert evaluate(model, df, split="auto")["split"] == "validation"


@pytest.fixture(scope="module")
def policies(fitted):
    model = load_model(fitted["model"])
    nfq = plan(model, fitted["df"], "nfq", NFQConfig(iterations=2, steps=5), seed=0)
    return {"table": plan(model, fitted["df"]), "network": nfq}


@pytest.mark.parametrize("kind", ["table", "network"])
def test_predict_is_act_over_a_sequence(fitted, policies, kind):
    policy, df = policies[kind], fitted["df"]
    rows = df[df.episode.isin([0, 1, 2])]
    starts = (rows.episode != rows.episode.shift()).to_numpy()
    obs, logged = rows[OBS].to_numpy(), rows.action.to_numpy()
    want_logged, want_own = [], []
    for t, z in enumerate(obs):
        if starts[t]:
            policy.reset()
        want_logged.append(policy.act(z, last_action=None if starts[t] else logged[t - 1]))
    for t, z in enumerate(obs):
        if starts[t]:
            policy.reset()
        want_own.append(policy.act(z))
    got = policy.predict(rows, actions=logged, episode_starts=starts, chunk=17)  # a DataFrame, chunked
    np.testing.assert_array_equal(got, want_logged)
    np.testing.assert_array_equal(policy.predict(obs, episode_starts=starts), want_own)
    with pytest.raises(ValueError, match=r"observations have shape \(4, 2\)"):
        policy.predict(np.zeros((4, 2)))


# --------------------------------------------------------------------------------------------------------
# gymnasium


def test_gymnasium_make_with_a_time_limit_and_rgb_rendering():
    from gymnasium.utils.env_checker import check_env

    env = gymnasium.make("mpen/CartPolePO-v0", max_episode_steps=5, render_mode="rgb_array")
    env.reset(seed=0)
    truncated = [env.step(1)[3] for _ in range(5)]
    assert truncated == [False] * 4 + [True]
    img = env.render()
    assert img.shape == (400, 600, 3) and img.dtype == np.uint8
    check_env(env.unwrapped, skip_render_check=False)


@pytest.mark.parametrize(("x", "theta"), [(0.0, 0.0), (1.0, 0.2), (-1.5, -0.15)])
def test_the_picture_shows_cart_and_pole_where_they_are(x, theta):
    from mpen.envs.gym_envs import CART_COLOR, POLE_COLOR, render_rgb

    img = render_rgb(np.array([x, 0.0, theta, 0.0]))
    scale = 600 / (4 * 2.4)
    cart = np.all(img == CART_COLOR, axis=-1)
    cart[int(0.75 * 400)] = False  # the track line
    cols = np.flatnonzero(cart.any(0))
    assert abs((cols.min() + cols.max() + 1) / 2 - (300 + x * scale)) <= 1.0
    ys, xs = np.nonzero(np.all(img == POLE_COLOR, axis=-1))
    top = np.argmin(ys)  # the pole's tip leans by theta from the vertical, towards +x for theta > 0
    base_x, base_y = 300 + x * scale, 0.75 * 400 - 30 / 4
    lean = np.arctan2(xs[top] + 0.5 - base_x, base_y - (ys[top] + 0.5))
    assert abs(lean - theta) < 0.06
