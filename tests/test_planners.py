"""The planner table (mpen.planners) that `mpen plan --method` reads: names and variants, settings and their
defaults, and one plan() for all (the planners' results are tested in test_policy and test_pipeline_cli)."""

from __future__ import annotations

import subprocess
import sys

import pytest

from mpen import planners
from mpen.models.rcnn import ControlConfig
from mpen.rl.nfq import NFQConfig
from mpen.rl.table import GRID_METHODS, TableConfig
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
    with pytest.raises(ValueError, match="two planners"):
        planners.index([planners.PLANNERS["table"], planners.PLANNERS["table"]])


def test_plan_checks_the_settings_before_any_work():
    with pytest.raises(TypeError, match="method 'nfq' takes NFQConfig, got TableConfig"):
        planners.plan(None, None, "nfq", TableConfig())
    with pytest.raises(ValueError, match="contradicts"):
        planners.plan(None, None, "quantile", TableConfig(method="sigma"))


def test_the_table_loads_no_planner():
    code = "import sys, mpen.planners as p; p.methods(); "
    code += "print('jax' in sys.modules, 'mpen.stages.nfq' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.split() == ["False", "False"]
