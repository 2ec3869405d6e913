"""The condition registry (mpen.experiments.conditions): names, categories and run functions as data, read by
the CLI and the runner; the registry loads no JAX; ``trains_mpen`` says what a condition really does."""

from __future__ import annotations

import dataclasses
import subprocess
import sys

import pytest
from typer.testing import CliRunner

from mpen.cli import app
from mpen.experiments import conditions as reg
from mpen.experiments.conditions import control, floor, mpen_state, observation, prior, raw, stacking
from mpen.experiments.conditions.base import Condition, RunContext
from mpen.experiments.config import ExperimentConfig, override
from mpen.experiments.runner import Task, slow_first


def test_every_condition_has_a_run_function_and_a_known_category():
    assert len(reg.CONDITIONS) == len(set(reg.CONDITIONS)) == len(reg.REGISTRY)
    for name, c in reg.REGISTRY.items():
        assert c.name == name and c.category in reg.CATEGORIES and c.description
        assert callable(c.function())
        assert c.function().__module__ == f"mpen.experiments.conditions.{c.family}"
    assert reg.PAPER_CONDITIONS == ("full", "observed", "mpen") == ExperimentConfig().conditions
    assert set(sum((reg.names(c) for c in reg.CATEGORIES), ())) == set(reg.CONDITIONS)
    assert reg.names("model") == ("full-lqr", "observed-lqr", "mpen-lqr")


def test_table_conditions_are_the_papers_and_the_baselines():
    tables = {n for n, c in reg.REGISTRY.items() if c.stage == "table"}
    assert tables == {"full", "observed", "mpen", "dcrnn", "stack"}  # the run functions that plan a table
    assert tables == set(reg.names("paper") + reg.names("baseline"))
    assert not tables & set(reg.names("nfq") + reg.names("control"))


def test_a_vote_for_the_table_conditions_alone_is_accepted():
    from mpen.cli.reproduce import check_run_config as _check_run_config

    cfg = override(ExperimentConfig(conditions=("full", "full-nfq", "mpen-rcnn")), "full:protocol.vote", "3")
    _check_run_config(cfg)  # the Q and recurrent conditions keep vote 1
    with pytest.raises(ValueError, match="'full-nfq' plans without a table"):
        _check_run_config(override(cfg, "protocol.vote", "3"))


def test_q_snapshots_for_the_q_conditions_alone_and_refused_in_the_runner_too(tmp_path):
    from mpen.experiments import runner

    cfg = override(ExperimentConfig(conditions=("full", "full-nfq")), "nfq.ensemble", "5")
    cfg = override(cfg, "full-nfq:protocol.q_snapshots", "2")
    reg.check_settings(cfg)
    bad = override(cfg, "protocol.q_snapshots", "2")
    expected = r"'full' plans without Q networks.*full-nfq:protocol\.q_snapshots=K"
    with pytest.raises(ValueError, match=expected):
        reg.check_settings(bad)
    with pytest.raises(ValueError, match=r"needs nfq\.ensemble >= 2"):
        reg.check_settings(override(cfg, "full-nfq:nfq.ensemble", "1"))
    # a Python caller of the runner is refused as the CLI is, before anything is written
    with pytest.raises(ValueError, match="plans without a table"):
        runner.run(override(cfg, "protocol.vote", "3"), tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_registry_refuses_bad_records():
    c = reg.get("full")
    with pytest.raises(ValueError, match="two conditions"):
        reg.index([c, c])
    with pytest.raises(ValueError, match="category"):
        dataclasses.replace(c, category="misc")
    with pytest.raises(ValueError, match="module:function"):
        dataclasses.replace(c, run="raw.run_full")
    with pytest.raises(ValueError, match="unknown condition 'nope'; choose from full, observed"):
        reg.get("nope")
    with pytest.raises(ValueError, match="category"):
        reg.names("misc")


def test_a_condition_can_be_given_as_a_function():
    seen = {}

    def run(seeds, cfg, ctx):
        seen.update(seeds=seeds, budget=cfg.protocol.budget, ctx=ctx)
        return []

    c = Condition("probe", "raw", "control", "rcnn", "a test probe", False, run)
    assert c.function() is run
    c.function()([3], ExperimentConfig(), RunContext())
    assert seen["seeds"] == [3] and seen["budget"] == ExperimentConfig().protocol.budget


def test_cli_help_and_errors_list_every_condition():
    res = CliRunner().invoke(app, ["reproduce", "--help"], env={"COLUMNS": "300"})
    assert res.exit_code == 0
    for name in reg.CONDITIONS:
        assert name in res.stdout
    bad = CliRunner().invoke(app, ["reproduce", "--conditions", "full,bogus", "--out", "x"])
    assert bad.exit_code == 2 and ", ".join(reg.CONDITIONS) in bad.stderr


def test_listing_the_conditions_loads_no_jax():
    code = "import sys, mpen.experiments.conditions as c; c.help_text(); print('jax' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "False"


class Trained(Exception):
    pass


class Online(Exception):
    pass


@pytest.mark.parametrize("name", reg.CONDITIONS)
def test_trains_mpen_says_whether_a_network_is_trained(name, monkeypatch):
    """Every condition either trains the MPEN first (trains_mpen) or goes to the protocol without one; the
    runner starts the ones that train first."""

    def trains(*args, **kwargs):
        raise Trained

    def online(*args, **kwargs):
        raise Online

    for module in (mpen_state, control):
        monkeypatch.setattr(module, "train_condition_mpens", trains)
    for module in (raw, mpen_state, stacking, observation, control, floor, prior):
        if hasattr(module, "run_online"):
            monkeypatch.setattr(module, "run_online", online)
    cfg = override(ExperimentConfig(), "mpen.transitions", "50")
    with pytest.raises(Trained if reg.get(name).trains_mpen else Online):
        reg.run_condition(name, [0], cfg)
    assert slow_first(Task(name, (0,))) == (0 if reg.get(name).trains_mpen else 1)


class Captured(Exception):
    pass


@pytest.mark.parametrize("name", reg.CONDITIONS)
def test_a_conditions_registered_stage_is_the_one_it_runs(name, monkeypatch):
    """The registry's ``stage`` of every condition is the stage its run function acts by (the agent's
    controller) and, where it hands run_online a stage, the one whose ``Online`` that builds."""
    import jax

    from mpen.envs.cartpole import TASK_RANGES
    from mpen.stages import STAGES
    from mpen.stages.online import Setup

    seen: dict = {}

    def online(spec, agents, seeds, protocol, stage, *args, **kwargs):
        seen["controller"], seen["builder"] = spec.controller, stage
        raise Captured

    def on_state(seeds, cfg, ctx, mpen, controller):
        seen["controller"] = controller
        raise Captured

    def recording(make):
        def made(*args):
            out = make(*args)
            seen["controller"] = out.controller
            return out

        return made

    def trains(*args, **kwargs):
        raise Captured

    for module in (raw, stacking, floor, prior):
        if hasattr(module, "run_online"):
            monkeypatch.setattr(module, "run_online", online)
    for module in (mpen_state, observation):
        monkeypatch.setattr(module, "run_on_state", on_state)
    monkeypatch.setattr(control, "train_condition_mpens", trains)
    monkeypatch.setattr(control, "rcnn_control", recording(control.rcnn_control))
    monkeypatch.setattr(control, "mpc_control", recording(control.mpc_control))
    cfg = override(ExperimentConfig(), "mpen.transitions", "50")
    with pytest.raises(Captured):
        reg.run_condition(name, [0], cfg)
    stage = STAGES[reg.get(name).stage]
    assert seen["controller"] == stage.controller
    if "builder" in seen:
        setup = Setup(1, 4, 3, jax.random.split(jax.random.PRNGKey(0), 1), 10, None, TASK_RANGES["full"], 8)
        assert isinstance(seen["builder"](setup), stage.load().Online)
