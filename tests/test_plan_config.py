"""PlanConfig, the settings of a plan as one dataclass, and `mpen plan --preset`: the presets are the stage
keys of mpen reproduce's, applied before the options and ``--set``; a preset gives the policy its typed
options give, bit for bit."""

from __future__ import annotations

import pytest
from conftest import MAPPING, SMALL_NET, invoke
from test_set_keys import same_weights

from mpen.data.simulate import simulate_cartpole, write_dataset
from mpen.experiments.presets import PRESETS
from mpen.plan_config import PlanConfig
from mpen.stages.presets import STAGE_PRESETS, stage_preset


def test_the_stage_presets_are_those_of_reproduce():
    assert set(STAGE_PRESETS) == set(PRESETS)
    for name, keys in STAGE_PRESETS.items():
        assert {k: PRESETS[name][k] for k in keys} == dict(keys)
    assert stage_preset("recommended", "nfq") == {
        "gamma": "0.99",
        "scaling": "whiten",
        "ensemble": "5",
        "pessimism": "1",
    }
    assert stage_preset("paper", "nfq") == {} and stage_preset("recommended", "lqr") == {}


def test_settings_apply_preset_then_options_then_sets():
    cfg = PlanConfig(method="nfq", preset="recommended", settings={"gamma": 0.9})
    s = cfg.with_sets([("nfq.ensemble", "2"), ("seed", "5")]).planner_settings()
    assert (s.gamma, s.scaling, s.ensemble, s.pessimism, s.iterations) == (0.9, "whiten", 2, 1.0, 100)
    assert cfg.with_sets([("seed", "5")]).seed == 5
    table = PlanConfig(method="quantile", preset="recommended").planner_settings()
    assert (table.method, table.gamma, table.failure_prior) == ("quantile", 0.99, 0.2)
    assert PlanConfig(method="nfq").planner_settings() == PlanConfig(method="nfq").planner.settings()


@pytest.mark.parametrize(
    ("given", "match"),
    [
        ({"preset": "best"}, "unknown preset 'best'; choose from paper, recommended, efficient"),
        ({"method": "dqn"}, "unknown method 'dqn'"),
        ({"method": "lqr", "with_observation": True}, r"--with-observation: not an option of --method lqr"),
        ({"method": "lqr", "settings": {"bins": 3}}, r"--bins: not an option of --method lqr"),
        ({"method": "fixed", "settings": {"bins": 1}}, "--bins must be at least 2, got 1"),
        ({"method": "mpc", "settings": {"gamma": 1.5}}, r"--gamma must be in \(0, 1\] for --method mpc"),
        ({"seed": "1"}, "seed must be an integer"),
    ],
)
def test_plan_config_checks_its_fields(given, match):
    with pytest.raises(ValueError, match=match):
        PlanConfig(**given)


def test_a_bad_set_is_named():
    with pytest.raises(ValueError, match=r"unknown setting 'nfq\.gama'"):
        PlanConfig(method="nfq").with_sets([("gama", "0.9")]).planner_settings()
    with pytest.raises(ValueError, match="'seed' expects an int"):
        PlanConfig().with_sets([("seed", "x")])


@pytest.fixture(scope="module")
def model(tmp_path_factory):
    base = tmp_path_factory.mktemp("plan-config")
    write_dataset(base / "log.csv", simulate_cartpole(30, 2, epsilon=0.3, max_steps=80, seed=1))
    res = invoke("fit", "--data", base / "log.csv", *MAPPING, *SMALL_NET, "--out", base / "model")
    assert res.exit_code == 0, res.stderr
    return base


def plan(base, out, *extra):
    args = ("plan", "--data", base / "log.csv", "--model", base / "model", "--out", base / out)
    res = invoke(*args, "--method", "nfq", "--iterations", "2", "--steps", "5", *extra)
    assert res.exit_code == 0, res.stderr
    return res


def test_plan_preset_is_its_options_and_says_what_it_set(model):
    named = plan(model, "named", "--preset", "recommended")
    said = " ".join(named.stderr.split())
    assert "preset recommended for --method nfq: gamma 0.99, scaling whiten, ensemble 5, pessimism 1" in said
    plan(model, "typed", "--gamma", "0.99", "--ensemble", "5", "--pessimism", "1", "--set", "scaling=whiten")
    assert same_weights(model / "named", model / "typed")
    plan(model, "over", "--preset", "recommended", "--gamma", "0.9")  # an option given wins
    plan(
        model,
        "over-typed",
        "--gamma",
        "0.9",
        "--ensemble",
        "5",
        "--pessimism",
        "1",
        "--set",
        "scaling=whiten",
    )
    assert same_weights(model / "over", model / "over-typed")
    assert not same_weights(model / "over", model / "named")
    assert "preset" not in " ".join(plan(model, "plain").stderr.split())


def test_plan_refuses_an_unknown_preset(model):
    from test_pipeline_cli import assert_refused

    args = ("plan", "--data", model / "log.csv", "--model", model / "model", "--out", model / "no")
    assert_refused(invoke(*args, "--preset", "best"), "'best' is not one of", model / "no")
    assert_refused(invoke(*args, "--set", "preset=best"), "unknown preset 'best'", model / "no")
