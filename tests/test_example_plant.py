"""The worked example of a plant of one's own (examples/two_tanks.py, docs/architecture.md): its physics by
hand, and `mpen learn` on it by its gymnasium id, from random data to a deployed policy on its columns."""

from __future__ import annotations

import json
from pathlib import Path

import gymnasium
import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
ENV = "two_tanks:TwoTanks-v0"  # module:id, gymnasium imports the module, which registers the id


@pytest.fixture
def tanks(monkeypatch):
    monkeypatch.syspath_prepend(str(EXAMPLES))
    return gymnasium.make(ENV, noise=0.0)


def test_the_tanks_step_as_written(tanks):
    tanks.reset(seed=0)
    env = tanks.unwrapped
    env.levels = np.array([0.4, 0.2])
    obs, reward, terminated, truncated, _ = tanks.step(2)  # full flow 0.5
    h1, h2 = 0.4 + 0.1 * (0.5 - 0.2), 0.2 + 0.1 * (0.2 - 0.1)
    np.testing.assert_allclose(env.levels, [h1, h2])
    assert obs[0] == pytest.approx(h1, abs=1e-6) and reward == pytest.approx(-((h2 - 0.5) ** 2))
    assert not terminated and not truncated
    env.levels = np.array([0.5, 0.5])
    tanks.step(1)  # half flow holds the set-point
    np.testing.assert_allclose(env.levels, [0.5, 0.5])


def test_mpen_learn_runs_on_the_example_plant(tmp_path, monkeypatch):
    from mpen.cli import app
    from mpen.deploy.policy import load_policy

    monkeypatch.syspath_prepend(str(EXAMPLES))
    out = tmp_path / "run"
    args = ["learn", "--env", ENV, "--out", str(out), "--regulate", "h1=1", "--setpoint", "h1=0.5"]
    args += ["--random", "400", "--budget", "400", "--replan-every", "200", "--max-epochs", "2"]
    args += ["--past", "3", "--future", "4", "--state-dim", "3", "--hidden-dim", "8"]
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 0, res.output
    doc = json.loads((out / "learn.json").read_text())
    assert doc["env"] == ENV and doc["transitions"] == 800 and doc["settings"]["method"] == "lqr"
    log = pd.read_csv(out / "log.csv")
    assert len(log) == 800 and {"h1", "ambient", "action", "reward"} <= set(log.columns)
    policy = load_policy(out / "policy")
    assert policy.obs_names == ["h1", "ambient"] and policy.kind == "lqr"
    env = gymnasium.make(ENV)
    obs, _ = env.reset(seed=1)
    for _ in range(5):
        obs, *_ = env.step(policy.act(obs))  # the deployed policy runs on the plant's own observations
