"""The planner table (mpen.planners) that `mpen plan --method` reads: names and variants, settings and their
defaults, and one plan() for all (the planners' results are tested in test_policy and test_pipeline_cli)."""

from __future__ import annotations

import subprocess
import sys

import pytest

from mpen import planners
from mpen.models.rcnn import ControlConfig
from mpen.rl.nfq import NFQConfig
from mpen.rl.settings import GRID_METHODS, TableConfig
from mpen.stages.lqr import Settings as LQRSettings
from mpen.stages.mpc import Settings as MPCSettings


def test_the_table_lists_every_planner_and_its_settings():
    assert list(planners.PLANNERS) == ["table", "nfq", "rcnn", "mpc", "lqr"]
    assert planners.methods() == ("table", *GRID_METHODS, "nfq", "rcnn", "mpc", "lqr")
    for p in planners.PLANNERS.values():
        module = p.load()
        assert callable(module.plan) and p.description
        fields = set(module.Settings.__dataclass_fields__)
        assert set(p.options) <= fields and set(p.defaults) <= fields
        assert p.settings_class() is module.Settings  # the stage's own, read without loading the stage
    assert planners.PLANNERS["table"].settings() == TableConfig()
    assert planners.PLANNERS["nfq"].settings() == NFQConfig(iterations=100)  # batch planning runs longer
    assert planners.PLANNERS["rcnn"].settings(steps=3) == ControlConfig(steps=3)
    assert planners.PLANNERS["mpc"].settings(horizon=3) == MPCSettings(horizon=3)
    assert planners.PLANNERS["lqr"].settings(fit_horizon=3) == LQRSettings(fit_horizon=3)


def test_resolve_maps_grid_methods_to_the_table_planner():
    assert planners.resolve(None) == (planners.PLANNERS["table"], {})
    assert planners.resolve("quantile") == (planners.PLANNERS["table"], {"method": "quantile"})
    assert planners.resolve("nfq") == (planners.PLANNERS["nfq"], {})
    with pytest.raises(ValueError, match="unknown method 'pi'; choose from table, fixed, uniform"):
        planners.resolve("pi")
    with pytest.raises(ValueError, match="two stages are called"):
        planners.index([planners.PLANNERS["table"], planners.PLANNERS["table"]])


def test_plan_checks_the_settings_before_any_work():
    with pytest.raises(TypeError, match="method 'nfq' takes NFQConfig, got TableConfig"):
        planners.plan(None, None, "nfq", TableConfig())
    with pytest.raises(ValueError, match="contradicts"):
        planners.plan(None, None, "quantile", TableConfig(method="sigma"))


def test_plan_options_are_generated_from_the_settings_fields():
    """`mpen plan`'s option of a settings field: its type, and each planner's help from the field with the
    planner's default (the planner table's default where it has one)."""
    import inspect

    from mpen.cli.plan import plan

    params = inspect.signature(plan).parameters
    assert set(planners.PLANNERS["lqr"].options) | {"gamma", "bins", "members"} <= set(params)
    gamma = params["gamma"].annotation.__metadata__[0].help
    assert gamma.startswith("table, nfq: discount (default 0.9); rcnn: discount of the predicted rewards")
    assert "nfq: fitted Q iterations (default 100)" in params["iterations"].annotation.__metadata__[0].help
    import typer

    from mpen.cli import app

    options = {o.name: o for o in typer.main.get_command(app).commands["plan"].params}
    assert options["members"].opts == ["--members"] and options["members"].secondary_opts == ["--no-members"]
    assert params["fit_horizon"].annotation.__origin__ == int | None
    assert params["regulate"].annotation.__origin__ == str | None  # NAME=VALUE pairs, parsed by the settings


def test_the_table_loads_no_planner():
    code = "import sys, mpen.planners as p; p.methods(); "
    code += "print('jax' in sys.modules, 'mpen.stages.nfq' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.split() == ["False", "False"]
