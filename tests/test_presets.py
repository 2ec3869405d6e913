"""Tests for the named settings of `mpen fit --preset` (mpen.presets): the table is valid, the CLI and the
library apply it the same way, explicit options override it, the default preset is the old behaviour, and
without --preset fit chooses by the data."""

from __future__ import annotations

import json
import re

import pytest
from typer.testing import CliRunner

from mpen.cli import app
from mpen.data.io import Columns, read_dataset
from mpen.data.simulate_ib import simulate_ib
from mpen.models.checkpoint import load_model
from mpen.models.settings import MPEN_LATER_FIELDS as LATER_FIELDS
from mpen.models.settings import MPENConfig
from mpen.models.training import TrainConfig
from mpen.pipeline import fit
from mpen.presets import PRESETS, get_preset, preset_for, presets_help

COLS = ["--obs", "p,v,g,h,f,c", "--action", "delta_v,delta_g,delta_h", "--reward", "reward"]
COLS += ["--episode", "episode", "--time", "t"]
SMALL = ["--past", "2", "--future", "3", "--max-epochs", "1", "--batch-size", "64"]


def invoke(*args, **kwargs):
    return CliRunner().invoke(app, [str(a) for a in args], **kwargs)


@pytest.fixture(scope="module")
def ib_log(tmp_path_factory):
    path = tmp_path_factory.mktemp("presets") / "ib.csv"
    simulate_ib(4, 40, [10.0, 90.0], seed=3).to_csv(path, index=False)
    return path


def test_every_preset_names_real_settings():
    assert "default" in PRESETS and "plant" in PRESETS
    for name, p in PRESETS.items():
        get_preset(name).check()
        MPENConfig(obs_dim=6, action_dim=3, **p.network)  # valid values, not only names
        p.train_config()
    assert PRESETS["default"].options() == ""
    with pytest.raises(ValueError, match="unknown preset 'plants'; choose from default, plant"):
        get_preset("plants")


def test_help_prints_the_table():
    res = invoke("fit", "--help", env={"COLUMNS": "400"})  # wide: no option name broken across lines
    assert res.exit_code == 0
    text = " ".join(re.sub(r"[│╭╮╰╯─]", " ", res.stdout).split())
    assert " ".join(presets_help().split()) in text
    assert PRESETS["plant"].options() in presets_help()


def test_cli_preset_writes_its_settings_and_options_override(ib_log, tmp_path):
    plant = PRESETS["plant"]
    res = invoke("fit", "--data", ib_log, *COLS, *SMALL, "--preset", "plant", "--out", tmp_path / "m")
    assert res.exit_code == 0, res.stderr
    doc = json.loads((tmp_path / "m" / "config.json").read_text())
    for k, v in plant.network.items():
        assert doc["mpen"][k] == (2 if k == "past" else v)  # --past 2 given beside it wins
    want_training = {**plant.training, "max_epochs": 1, "batch_size": 64}
    for k, v in want_training.items():
        assert doc["meta"]["training"][k] == v
    assert doc["meta"]["preset"] == "plant" and doc["mpen"]["past"] == 2
    assert len(doc["meta"]["restarts"]["seeds"]) == plant.restarts == 4
    # an explicit option beats the preset
    res = invoke(
        "fit", "--data", ib_log, *COLS, *SMALL, "--preset", "plant", "--no-linear-skip", "--state-dim", "3",
        "--horizon-decay", "1", "--restarts", "1", "--out", tmp_path / "m2",
    )  # fmt: skip
    assert res.exit_code == 0, res.stderr
    m2 = load_model(tmp_path / "m2")
    assert not m2.config.linear_skip and m2.config.state_dim == 3
    assert m2.config.hidden_dim == plant.network["hidden_dim"]
    assert "horizon_decay" not in m2.meta["training"]  # back at the default, so not recorded
    assert "restarts" not in m2.meta
    # the library gives the same network from the same preset, seed and data
    data = read_dataset(ib_log, Columns.from_dict(m2.meta["columns"]))
    lib = fit(data, {"past": 2, "future": 3}, preset="plant", training=TrainConfig(**want_training))
    assert lib.config == load_model(tmp_path / "m").config and lib.meta["preset"] == "plant"
    assert lib.meta["val_loss"] == pytest.approx(load_model(tmp_path / "m").meta["val_loss"], rel=1e-5)
    assert lib.meta["restarts"]["chosen"] == doc["meta"]["restarts"]["chosen"]


def test_default_preset_is_the_old_behaviour(ib_log, tmp_path):
    a = invoke("fit", "--data", ib_log, *COLS, *SMALL, "--preset", "default", "--out", tmp_path / "a")
    assert a.exit_code == 0, a.stderr
    da = json.loads((tmp_path / "a" / "config.json").read_text())
    assert da["mpen"] == MPENConfig(6, 3, past=2, future=3).to_dict()
    assert set(da["mpen"]) == set(MPENConfig.__dataclass_fields__) - set(LATER_FIELDS)  # at defaults
    assert da["meta"]["training"] == TrainConfig(max_epochs=1, batch_size=64).to_dict()
    assert "preset" not in da["meta"] and "mpen: preset" not in a.stderr


def test_without_a_preset_fit_chooses_by_the_actions_and_says_so(ib_log, tmp_path):
    """--preset auto (the default): continuous actions -> plant, discrete labels -> default, discrete labels
    in a log with failures -> regulator; one line says which and why, and the model is the one the named
    preset gives."""
    from mpen.data.simulate import simulate_cartpole

    assert preset_for(True)[0] == "plant" and preset_for(False)[0] == "default"
    assert preset_for(False, failures=True)[0] == "regulator" and preset_for(True, True)[0] == "plant"
    small = [*SMALL, "--restarts", "1"]
    a = invoke("fit", "--data", ib_log, *COLS, *small, "--out", tmp_path / "a")
    b = invoke("fit", "--data", ib_log, *COLS, *small, "--preset", "plant", "--out", tmp_path / "b")
    assert a.exit_code == b.exit_code == 0, a.stderr
    said = "mpen: preset plant (the actions are continuous; --preset default or --preset regulator"
    assert said in a.stderr
    da, db = (json.loads((tmp_path / x / "config.json").read_text()) for x in "ab")
    assert da["mpen"] == db["mpen"] and da["meta"]["preset"] == "plant"
    assert da["meta"]["val_loss"] == db["meta"]["val_loss"]
    log = tmp_path / "cartpole.csv"
    simulate_cartpole(6, 0, 0.1, 60, 0, "partial", None).to_csv(log, index=False)
    cart = ["--obs", "x,x_dot,theta", "--action", "action", "--reward", "reward", "--episode", "episode"]
    c = invoke("fit", "--data", log, *cart, *SMALL, "--out", tmp_path / "c")
    d = invoke("fit", "--data", log, *cart, *SMALL, "--preset", "default", "--out", tmp_path / "d")
    assert c.exit_code == d.exit_code == 0, c.stderr
    assert "mpen: preset default (the actions are discrete labels and the log has no failures" in c.stderr
    dc, dd = (json.loads((tmp_path / x / "config.json").read_text()) for x in "cd")
    assert dc["mpen"] == dd["mpen"] and "preset" not in dc["meta"]
    assert dc["meta"]["val_loss"] == dd["meta"]["val_loss"]
    # the failure column named: the regulator preset, its head on the columns the actions move
    failing = [*cart, "--terminal", "terminal"]
    e = invoke("fit", "--data", log, *failing, *SMALL, "--out", tmp_path / "e")
    f = invoke("fit", "--data", log, *failing, *SMALL, "--preset", "regulator", "--out", tmp_path / "f")
    assert e.exit_code == f.exit_code == 0, e.stderr
    assert "mpen: preset regulator (the actions are discrete labels and the log has failures" in e.stderr
    assert "observation columns the actions move: x, x_dot, theta" in e.stderr
    de, df = (json.loads((tmp_path / x / "config.json").read_text()) for x in "ef")
    assert de["mpen"] == df["mpen"] and de["meta"]["preset"] == "regulator"
    assert de["mpen"]["observation_weight"] == 3.0 and de["mpen"]["hidden_dim"] == 24
    assert de["meta"]["val_loss"] == df["meta"]["val_loss"]


def test_plan_without_a_method_takes_mpc_for_a_plant_model(ib_log, tmp_path):
    """--method auto on a model of the plant preset (continuous actions): mpc through every network
    (--members), the method measured best on the Industrial Benchmark's logs, said in one line."""
    import mpen

    small = [*SMALL, "--restarts", "2"]
    res = invoke("fit", "--data", ib_log, *COLS, *small, "--out", tmp_path / "m")
    assert res.exit_code == 0, res.stderr
    res = invoke("plan", "--data", ib_log, "--model", tmp_path / "m", "--horizon", 3, "--out", tmp_path / "p")
    assert res.exit_code == 0, res.stderr
    assert "mpen: method mpc (the model was fit with the plant preset on continuous actions" in res.stderr
    policy = mpen.load_policy(tmp_path / "p")
    assert policy.kind == "mpc" and policy.controller.n_members == 2


def test_unknown_preset_is_a_usage_error(ib_log, tmp_path):
    res = invoke("fit", "--data", ib_log, *COLS, "--preset", "plants", "--out", tmp_path / "m")
    assert res.exit_code == 2 and not (tmp_path / "m").exists()
    assert "plants" in res.stderr


@pytest.mark.parametrize(
    "option, value, message",
    [
        ("--horizon-decay", "0", "horizon_decay must be in"),
        ("--horizon-decay", "1.5", "horizon_decay must be in"),
        ("--weight-decay", "-1", "weight_decay must be >= 0"),
        ("--reward-hidden", "0", "reward_hidden must be at least 1"),
        ("--observation-weight", "-1", "observation_weight must be a finite number >= 0"),
    ],
)
def test_bad_new_settings_are_refused_in_one_line(ib_log, tmp_path, option, value, message):
    res = invoke("fit", "--data", ib_log, *COLS, *SMALL, option, value, "--out", tmp_path / "m")
    assert res.exit_code == 2 and not (tmp_path / "m").exists()
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0], res.stderr
