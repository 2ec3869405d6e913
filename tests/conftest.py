"""Shared fixtures and shapes: one small cart-pole log and one model fit on it by the CLI (tiny network,
3 epochs), for the tests of hostile files, CLI safety and conveniences; the CLI's column mapping and tiny
network; the tiny experiment configuration of the condition tests (one set of shapes, so their compiled
programs are shared)."""

from __future__ import annotations

import os
import re
import sys
from pathlib import Path

import pandas as pd
import pytest
from typer.testing import CliRunner

from mpen.cli import app
from mpen.data.simulate import simulate_cartpole, write_dataset
from mpen.experiments.conditions.control import RCNNSettings
from mpen.experiments.conditions.mpen_state import MPENSettings
from mpen.experiments.config import ExperimentConfig
from mpen.experiments.protocol import ProtocolConfig
from mpen.models.mpen import MPENConfig
from mpen.models.rcnn import ControlConfig
from mpen.models.training import TrainConfig
from mpen.rl.nfq import NFQConfig

ROOT = Path(__file__).resolve().parents[1]
# the studies' helper modules (studies/NAME/*.py import their siblings by name, as a script run from its
# folder does): the tests of those modules import them the same way
STUDY_FOLDERS = sorted(p for p in (ROOT / "studies").iterdir() if p.is_dir())
sys.path.extend(str(p) for p in STUDY_FOLDERS if str(p) not in sys.path)

OBS = ["x", "x_dot", "theta"]
PAST, FUTURE, STATE = 3, 4, 3
MAPPING = ["--obs", ",".join(OBS), "--action", "action", "--reward", "reward"]
MAPPING += ["--episode", "episode", "--time", "t", "--terminal", "terminal"]
SMALL_NET = ["--past", str(PAST), "--future", str(FUTURE), "--state-dim", str(STATE)]
SMALL_NET += ["--max-epochs", "3", "--batch-size", "64"]
PAPER_NET = ["--preset", "default"]  # the paper's network (a log with failures: fit takes the regulator)

# the condition tests' experiment: 600 online transitions, re-plans every 200, a 2-lag network
TINY_PROTOCOL = ProtocolConfig(budget=600, random_steps=200, replan_every=200, eval_runs=2, eval_cap=300)
TINY_NFQ = NFQConfig(hidden=(8,), iterations=2, steps=10, batch_size=32)
TINY_MPEN = MPENSettings(
    transitions=600,
    network=MPENConfig(obs_dim=3, action_dim=3, past=2, future=3),
    training=TrainConfig(max_epochs=2, batch_size=64),
    retrain_epochs=1,
)
TINY_RCNN = RCNNSettings(
    control=ControlConfig(hidden=8, steps=5, batch_size=16), rounds=1, round_transitions=200, start_states=64
)
TINY = ExperimentConfig(protocol=TINY_PROTOCOL, mpen=TINY_MPEN, nfq=TINY_NFQ, rcnn=TINY_RCNN)


def pytest_collection_modifyitems(config, items):
    """Tests marked ``heavy`` (the runner's executors: Ray, spawned processes; a minute each) run only with
    MPEN_TEST_HEAVY=1. Lighter checks of the same properties still run: two local worker processes give the
    table condition's results (test_runner), and an MPEN trains the same beside any batch partner
    (test_training); what only the heavy ones check is Ray, and the MPEN condition in a spawned process."""
    if os.environ.get("MPEN_TEST_HEAVY") == "1":
        return
    skip = pytest.mark.skip(reason="heavy: set MPEN_TEST_HEAVY=1 to run it")
    for item in items:
        if "heavy" in item.keywords:
            item.add_marker(skip)


def load_script(relpath: str):
    """A study's or benchmark's script (a path from the repository's root) as a module: they are scripts,
    not a package (their helper modules are importable through :data:`STUDY_FOLDERS`)."""
    import importlib.util

    path = ROOT / relpath
    name = path.stem
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def invoke(*args, **kwargs):
    return CliRunner().invoke(app, [str(a) for a in args], **kwargs)


def assert_refused(res, match: str, *absent: Path, after_work: bool = False) -> None:
    """Exit code 2, one line on stderr naming the problem, no traceback, nothing written. ``after_work``:
    the refusal came after progress lines (only the last line is the error)."""
    assert res.exit_code == 2, (res.stdout, res.stderr, res.exception)
    assert isinstance(res.exception, SystemExit)
    lines = res.stderr.strip().splitlines()
    if after_work:
        assert not any(s.startswith("mpen: error: ") for s in lines[:-1]), res.stderr
        lines = lines[-1:]
    assert len(lines) == 1 and lines[0].startswith("mpen: error: "), res.stderr
    assert "Traceback" not in res.stdout + res.stderr
    assert re.search(match, lines[0]), lines[0]
    for p in absent:
        assert not p.exists(), p
        assert not [q for q in p.parent.iterdir() if q.name.startswith(f".{p.name}.")], "temporary leftovers"


@pytest.fixture(scope="session")
def fitted(tmp_path_factory) -> dict:
    """{"dir", "csv", "df", "model"}: a log of 40 random and 2 controller episodes and a model fit on it
    with the paper's network (``--preset default``: the log has failures, for which fit's default is the
    regulator preset)."""
    base = tmp_path_factory.mktemp("fitted")
    df = simulate_cartpole(40, 2, epsilon=0.3, max_steps=60, seed=1)
    write_dataset(base / "log.csv", df)
    res = invoke("fit", "--data", base / "log.csv", *MAPPING, *SMALL_NET, *PAPER_NET, "--out", base / "model")
    assert res.exit_code == 0, (res.stdout, res.stderr, res.exception)
    return {
        "dir": base,
        "csv": base / "log.csv",
        "df": pd.read_csv(base / "log.csv"),
        "model": base / "model",
    }


@pytest.fixture(scope="session")
def table_policy(fitted, tmp_path_factory) -> Path:
    """A table policy planned with `mpen plan`'s defaults from the ``fitted`` log and model (the paper's
    network: ``--method auto`` takes the table)."""
    out = tmp_path_factory.mktemp("ope") / "policy"
    res = invoke("plan", "--data", fitted["csv"], "--model", fitted["model"], "--out", out)
    assert res.exit_code == 0, res.stderr
    return out
