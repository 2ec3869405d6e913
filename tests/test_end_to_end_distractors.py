"""End to end on a file with distractor observables: `mpen simulate --distractors 4`, then `mpen fit` on all
seven observables, `evaluate`, `plan`, `mpen.load_policy`, and the policy run on the plant (which shows the
same kinds of distractors)."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

import mpen
from mpen.cli import app
from mpen.data.simulate import RandomPolicy, balanced_steps
from mpen.envs import distractors as ds

D = 4
NAMES = ds.column_names(ds.make_params(D))
COLUMNS = ["--obs", ",".join(["x", "x_dot", "theta", *NAMES]), "--action", "action", "--reward", "reward"]
COLUMNS += ["--episode", "episode", "--time", "t", "--terminal", "terminal"]
RUNS, CAP, SEED = 10, 2000, 123


def invoke(*args):
    res = CliRunner().invoke(app, [str(a) for a in args])
    assert res.exit_code == 0, (res.stdout, res.stderr, res.exception)
    return res


@pytest.mark.slow
def test_simulate_fit_plan_deploy_with_distractors(tmp_path):
    data = tmp_path / "cartpole.csv"
    invoke("simulate", "--out", data, "--episodes", 400, "--behaviour-episodes", 20, "--epsilon", 0.2)
    invoke("simulate", "--out", tmp_path / "plain.csv", "--episodes", 400, "--behaviour-episodes", 20)
    df, plain = pd.read_csv(data), pd.read_csv(tmp_path / "plain.csv")
    assert list(df.columns) == list(plain.columns) and len(df) == len(plain)  # no distractors by default
    invoke("simulate", "--out", data, "--episodes", 400, "--behaviour-episodes", 20, "--epsilon", 0.2,
           "--distractors", D, "--overwrite")  # fmt: skip
    df = pd.read_csv(data)
    assert [c for c in df.columns if c.startswith("d_")] == NAMES
    assert df[NAMES].std().between(0.05, 0.8).all()

    # 10 epochs: near R^2 about 0.3 and a median of 100-140 steps (20 epochs: 0.5, about 100); after one epoch
    # the network has learned nothing (R^2 about 0, median 15, below random), so both bars still separate
    invoke("fit", "--data", data, *COLUMNS, "--max-epochs", 10, "--out", tmp_path / "model")
    report = json.loads(invoke("evaluate", "--data", data, "--model", tmp_path / "model").stdout)
    near = report["horizons"][:11]
    assert all(h["r2"] > 0.2 for h in near), [h["r2"] for h in near]
    invoke("plan", "--data", data, "--model", tmp_path / "model", "--out", tmp_path / "policy")
    policy = mpen.load_policy(tmp_path / "policy")
    assert policy.obs_names == ["x", "x_dot", "theta", *NAMES]
    steps = balanced_steps(policy, RUNS, CAP, seed=SEED, distractors=D)
    random_steps = balanced_steps(RandomPolicy(0), 3 * RUNS, CAP, seed=SEED, distractors=D)
    print(f"planned policy with distractors: median {np.median(steps)}, runs {sorted(steps.tolist())}")
    assert np.median(steps) > 2 * np.median(random_steps)  # 47.5 vs 20 when written (20 epochs; plain: 124)
