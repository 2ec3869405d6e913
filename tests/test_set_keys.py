"""`--set KEY=VALUE` on `mpen fit` and `mpen plan`: the same field as its typed option gives the same model or
policy bit for bit, mpen reproduce's key names work verbatim, and bad keys or values are refused in one
line with nothing written."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import MAPPING, SMALL_NET, invoke
from safetensors.numpy import load_file
from test_pipeline_cli import assert_refused

from mpen import dotted
from mpen.data.simulate import simulate_cartpole, write_dataset
from mpen.models.checkpoint import load_model


def same_weights(a, b) -> bool:
    x, y = load_file(str(a / "weights.safetensors")), load_file(str(b / "weights.safetensors"))
    return x.keys() == y.keys() and all(np.array_equal(x[k], y[k]) for k in x)


@pytest.fixture(scope="module")
def log(tmp_path_factory):
    base = tmp_path_factory.mktemp("set-keys")
    write_dataset(base / "log.csv", simulate_cartpole(30, 2, epsilon=0.3, max_steps=80, seed=1))
    return base


def fit(log, out, *extra):
    res = invoke("fit", "--data", log / "log.csv", *MAPPING, *SMALL_NET, "--out", log / out, *extra)
    assert res.exit_code == 0, res.stderr
    return log / out


def test_fit_set_is_the_typed_option_and_reproduce_keys_name_the_same_fields(log):
    flags = fit(log, "flags", "--max-epochs", "2", "--reward-hidden", "8")
    sets = fit(log, "sets", "--set", "training.max_epochs=2", "--set", "network.reward_hidden=8")
    keys = fit(log, "keys", "--set", "mpen.training.max_epochs=2", "--set", "mpen.network.reward_hidden=8")
    assert same_weights(flags, sets) and same_weights(flags, keys)
    assert load_model(sets).config.reward_hidden == 8 and len(load_model(sets).meta["val_loss"]) == 2
    # applied after the typed options: the later one wins, as in mpen reproduce
    late = fit(
        log, "late", "--max-epochs", "3", "--set", "training.max_epochs=1", "--set", "network.connector=mlp"
    )
    assert len(load_model(late).meta["val_loss"]) == 1 and load_model(late).config.connector == "mlp"


@pytest.mark.parametrize(
    ("setting", "match"),
    [
        ("network.obs_dim=5", "the data decide it"),
        ("training.max_epoch=3", "did you mean 'training.max_epochs'"),
        ("network.past=many", "'network.past' expects an int"),
        ("network.nope=1", "unknown setting 'network.nope'"),
        ("weights=1", "mpen fit takes network.KEY, training.KEY and preset"),
        ("training.max_epochs", "--set expects KEY=VALUE"),
        ("training.learning_rate=-1", "learning_rate"),
    ],
)
def test_fit_refuses_bad_settings_in_one_line(log, setting, match):
    out = log / "refused"
    res = invoke("fit", "--data", log / "log.csv", *MAPPING, *SMALL_NET, "--out", out, "--set", setting)
    assert_refused(res, match, out)


def test_plan_set_is_the_typed_option(log):
    model = fit(log, "model", "--max-epochs", "2")

    def plan(out, *extra):
        args = ("plan", "--data", log / "log.csv", "--model", model, "--method", "nfq", "--steps", "5")
        res = invoke(*args, "--out", log / out, *extra)
        assert res.exit_code == 0, res.stderr
        return log / out

    flags = plan("p-flags", "--iterations", "2", "--gamma", "0.9")
    sets = plan("p-sets", "--set", "iterations=2", "--set", "nfq.gamma=0.9")
    assert same_weights(flags, sets)
    batch = plan("p-batch", "--iterations", "2", "--set", "nfq.batch_size=64")  # a field with no option
    assert not same_weights(flags, batch)
    for setting, match in (("nfq.gama=0.9", "did you mean 'nfq.gamma'"), ("gamma=high", "expects a float")):
        res = invoke(
            "plan", "--data", log / "log.csv", "--model", model, "--method", "nfq", "--out", log / "p-bad",
            "--set", setting,
        )  # fmt: skip
        assert_refused(res, match, log / "p-bad")


def test_dotted_values_parse_by_the_current_type():
    assert dotted.parse_value("3", 1) == 3 and dotted.parse_value("0.5", 1.0) == 0.5
    assert dotted.parse_value("off", True) is False and dotted.parse_value("a,b", ()) == ("a", "b")
    with pytest.raises(ValueError, match="true or false"):
        dotted.parse_value("maybe", False)
    assert dotted.key_values(["a.b = 1", "c=x=y"]) == [("a.b", "1"), ("c", "x=y")]


def test_a_setting_without_a_value_parses_by_its_declared_type(log):
    from mpen.stages.lqr import Settings as LQRSettings

    assert dotted.override(LQRSettings(), "deadband", "0.25").deadband == 0.25  # declared float | None
    assert dotted.override(LQRSettings(), "regulate", "x=1").regulate == "x=1"  # declared str | mapping
    with pytest.raises(ValueError, match=r"'lqr\.deadband' expects a float"):
        dotted.override(LQRSettings(), "deadband", "wide", "lqr.")
    model = fit(log, "model-lqr", "--max-epochs", "2")
    res = invoke(
        "plan", "--data", log / "log.csv", "--model", model, "--method", "lqr", "--set", "deadband=0.25",
        "--out", log / "p-lqr",
    )  # fmt: skip
    assert res.exit_code == 0, res.stderr
    assert float(load_file(str(log / "p-lqr" / "weights.safetensors"))["lqr.deadband"][0]) > 0


@pytest.mark.parametrize(
    ("setting", "match"),
    [("gamma=0", "gamma must be in \\(0, 1\\]"), ("hidden=0", "hidden must be an integer >= 1")],
)
def test_recurrent_control_settings_check_themselves(setting, match):
    from mpen.models.settings import ControlConfig

    with pytest.raises(ValueError, match=match):
        dotted.override(ControlConfig(), *setting.split("="))


def test_mpen_rcnn_refuses_the_restart_settings_it_would_ignore(tmp_path):
    res = invoke(
        "reproduce", "--conditions", "mpen-rcnn", "--trials", "1", "--budget", "1000",
        "--set", "rcnn.control.pessimism=1", "--out", tmp_path / "run",
    )  # fmt: skip
    assert_refused(res, "mpen-rcnn trains one network per trial", tmp_path / "run")


def test_options_are_generated_from_the_fields_help():
    """A documented settings field becomes a typed option: its flag, type, choices and help come from it."""
    import inspect
    from dataclasses import dataclass

    import typer
    from typer.testing import CliRunner

    from mpen.cli.common import given_values, setting_options
    from mpen.models.settings import MPENConfig

    @dataclass(frozen=True)
    class Demo:
        width: int = dotted.documented("layer width (default 3)", default=3)
        skip: bool = dotted.documented("a linear path (default off)", default=False)
        mode: str = dotted.added("model", help="how to go", choices=("fast", "slow"), default="fast")

    seen = {}

    def command(**options):
        seen.update(given_values(options, ("width", "skip", "mode")))

    command.__signature__ = inspect.Signature(setting_options(Demo, ("width", "skip", "mode")))
    app = typer.Typer()
    app.command()(command)
    app.command("other")(lambda: None)
    res = CliRunner().invoke(app, ["command", "--width", "5", "--no-skip", "--mode", "slow"])
    assert res.exit_code == 0, res.output
    assert seen == {"width": 5, "skip": False, "mode": "slow"}
    res = CliRunner().invoke(app, ["command"])
    assert seen == {"width": None, "skip": None, "mode": None}  # not given: the preset or default decides
    res = CliRunner().invoke(app, ["command", "--mode", "medium"])
    assert res.exit_code == 2
    help_text = CliRunner().invoke(app, ["command", "--help"]).output
    assert "layer width" in help_text and "how to go" in help_text
    # mpen fit's network options carry MPENConfig's own help
    (past,) = setting_options(MPENConfig, ("past",))
    assert "past lags P" in past.annotation.__metadata__[0].help
