"""FitConfig, the settings of a fit as one dataclass: it checks its own fields, ``--set`` names its keys as
its typed options do, and a fit prepared from it is the one `mpen fit` and ``pipeline.fit`` train."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import MAPPING, SMALL_NET, invoke
from test_set_keys import same_weights

from mpen.data.simulate import simulate_cartpole, write_dataset
from mpen.fit_config import FitConfig


@pytest.mark.parametrize(
    ("given", "match"),
    [
        ({"restarts": 0}, r"restarts must be an integer in 1\.\.64, got 0"),
        ({"restarts": 65}, r"in 1\.\.64, got 65"),
        ({"restarts": True}, "restarts must be an integer"),
        ({"forecast": "median"}, "forecast must be one of kept, mean"),
        ({"preset": "plants"}, "unknown preset 'plants'; choose from default, plant"),
        ({"seed": 1.5}, "seed must be an integer"),
        ({"min_episode_length": 0}, "min_episode_length must be a positive integer"),
        ({"observation_columns": ()}, "observation_columns names no column"),
        ({"network": {"obs_dim": 3}}, "the data decide it"),
        ({"network": {"width": 3}}, "unknown setting 'network.width'"),
        ({"training": {"epochs": 3}}, "unknown setting 'training.epochs'"),
    ],
)
def test_fit_config_checks_its_fields(given, match):
    with pytest.raises(ValueError, match=match):
        FitConfig(**given)


def test_sets_name_the_fields_and_are_applied_in_order():
    cfg = FitConfig(restarts=2).with_sets(
        [
            ("restarts", "3"),
            ("training.max_epochs", "5"),
            ("mpen.training.max_epochs", "6"),
            ("network.past", "4"),
            ("forecast", "mean"),
            ("seed", "9"),
        ]
    )
    assert (cfg.restarts, cfg.forecast, cfg.seed) == (3, "mean", 9)
    assert dict(cfg.training) == {"max_epochs": 6} and dict(cfg.network) == {"past": 4}
    with pytest.raises(ValueError, match="'restarts' expects an int"):
        FitConfig().with_sets([("restarts", "two")])
    with pytest.raises(ValueError, match=r"did you mean 'training\.max_epochs'"):
        FitConfig().with_sets([("training.max_epoch", "3")])
    with pytest.raises(ValueError, match=r"in 1\.\.64, got 99"):
        FitConfig().with_sets([("restarts", "99")])


@pytest.fixture(scope="module")
def log(tmp_path_factory):
    base = tmp_path_factory.mktemp("fit-config")
    data = simulate_cartpole(30, 2, epsilon=0.3, max_steps=80, seed=1)
    write_dataset(base / "log.csv", data)
    return base, data


def test_a_prepared_config_is_the_command_and_the_library_fit(log):
    from mpen.data.io import Columns, read_dataset
    from mpen.models.checkpoint import load_model
    from mpen.pipeline import fit, train_prepared

    base, _ = log
    flags = ("--preset", "default", "--restarts", "2", "--forecast", "mean", "--seed", "4")
    res = invoke("fit", "--data", base / "log.csv", *MAPPING, *SMALL_NET, "--out", base / "cli", *flags)
    assert res.exit_code == 0, res.stderr
    sets = ("--set", "preset=default", "--set", "restarts=2", "--set", "forecast=mean", "--set", "seed=4")
    res = invoke("fit", "--data", base / "log.csv", *MAPPING, *SMALL_NET, "--out", base / "sets", *sets)
    assert res.exit_code == 0, res.stderr
    assert same_weights(base / "cli", base / "sets")

    pairs = dict(zip(MAPPING[::2], MAPPING[1::2], strict=True))
    cols = Columns(
        obs=tuple(pairs["--obs"].split(",")),
        action=(pairs["--action"],),
        reward=pairs["--reward"],
        episode=pairs.get("--episode"),
        time=pairs.get("--time"),
        terminal=pairs.get("--terminal"),
    )
    dataset = read_dataset(base / "log.csv", cols)
    net = dict(zip(SMALL_NET[::2], SMALL_NET[1::2], strict=True))
    given = {k.removeprefix("--").replace("-", "_"): int(v) for k, v in net.items()}
    training = {k: given.pop(k) for k in ("max_epochs", "batch_size")}
    network = given
    cfg = FitConfig(preset="default", seed=4, restarts=2, forecast="mean", network=network)
    cfg = cfg.with_sets([(f"training.{k}", str(v)) for k, v in training.items()])
    setup, chosen = cfg.prepare(dataset)
    model = train_prepared(setup, cfg.seed)
    saved = load_model(base / "cli")
    assert chosen == "" and setup.preset is None and setup.restarts == 2 and setup.forecast == "mean"
    assert np.allclose(model.meta["val_loss"], saved.meta["val_loss"], rtol=0, atol=0)
    from mpen.models.settings import TrainConfig

    plain = fit(dataset, network, TrainConfig(**training), seed=4, restarts=2, forecast="mean")
    assert plain.meta["val_loss"] == model.meta["val_loss"]


def test_auto_says_which_preset_it_took(log):
    base, _ = log
    from mpen.data.io import Columns, read_dataset

    pairs = dict(zip(MAPPING[::2], MAPPING[1::2], strict=True))
    obs = tuple(pairs["--obs"].split(","))
    cols = Columns(obs=obs, action=(pairs["--action"],), reward=pairs["--reward"])
    dataset = read_dataset(base / "log.csv", cols)
    name, line = FitConfig().preset_name(dataset.continuous)
    assert name == "default" and line.startswith("preset default (the actions are discrete labels and the")
    assert FitConfig(preset="plant").preset_name(False) == ("plant", "")


def test_a_preset_is_its_dotted_keys(log):
    """A fit preset is a table of the same dotted keys as --set: the default preset with the plant preset's
    keys given prepares the same fit as the plant preset."""
    from mpen.data.io import Columns, read_dataset
    from mpen.presets import PRESETS

    base, _ = log
    pairs = dict(zip(MAPPING[::2], MAPPING[1::2], strict=True))
    obs = tuple(pairs["--obs"].split(","))
    dataset = read_dataset(
        base / "log.csv", Columns(obs=obs, action=(pairs["--action"],), reward=pairs["--reward"])
    )
    named, _ = FitConfig(preset="plant").prepare(dataset)
    keyed, _ = FitConfig(preset="default").with_sets(PRESETS["plant"].set_pairs()).prepare(dataset)
    assert named.config == keyed.config and named.training == keyed.training
    assert (named.restarts, named.forecast) == (keyed.restarts, keyed.forecast) == (4, "mean")
    assert ("network.linear_skip", "true") in PRESETS["plant"].set_pairs()
