"""End to end on a file: a partially observable cart-pole log (x, x_dot, theta) written by the project's
simulator, then `mpen fit`, `evaluate`, `plan`, `mpen.load_policy`, and the policy run on the plant."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

import mpen
from mpen.cli import app
from mpen.data.simulate import RandomPolicy, balanced_steps, simulate_cartpole, write_dataset

COLUMNS = ["--obs", "x,x_dot,theta", "--action", "action", "--reward", "reward"]
COLUMNS += ["--episode", "episode", "--time", "t", "--terminal", "terminal"]
RUNS, CAP, SEED = 10, 2000, 123


def invoke(*args):
    res = CliRunner().invoke(app, [str(a) for a in args])
    assert res.exit_code == 0, (res.stdout, res.stderr, res.exception)
    return res


@pytest.mark.slow
def test_fit_plan_deploy_balances_longer_than_random(tmp_path):
    # about 20,000 rows: 400 random-action episodes and 20 of an epsilon-greedy linear controller
    df = simulate_cartpole(400, 20, epsilon=0.2, max_steps=500, seed=0)
    assert 15_000 < len(df) < 25_000
    write_dataset(tmp_path / "cartpole.csv", df)
    # 14 epochs (20 before): near R^2 at least 0.4, MSE at most 0.66 of the ridge's and a planned median of
    # about 140 steps (20 epochs: 0.45, 0.6, 132); 10 epochs would leave the MSE bar a margin of only 0.77
    invoke(
        "fit", "--data", tmp_path / "cartpole.csv", *COLUMNS, "--max-epochs", 14, "--out", tmp_path / "model"
    )

    # the network predicts the rewards clearly better than the mean and a linear model of the same inputs
    report = json.loads(
        invoke("evaluate", "--data", tmp_path / "cartpole.csv", "--model", tmp_path / "model").stdout
    )
    near = report["horizons"][:11]
    assert all(h["r2"] > 0.2 for h in near), [h["r2"] for h in near]
    assert all(h["mse"] < 0.8 * h["mse_ridge"] for h in near)

    invoke(
        "plan",
        "--data",
        tmp_path / "cartpole.csv",
        "--model",
        tmp_path / "model",
        "--out",
        tmp_path / "policy",
    )
    policy = mpen.load_policy(tmp_path / "policy")
    steps = balanced_steps(policy, RUNS, CAP, seed=SEED)  # fresh episodes, observing x, x_dot, theta only
    random_steps = balanced_steps(RandomPolicy(0), 3 * RUNS, CAP, seed=SEED)
    print(
        f"planned policy: median {np.median(steps)}, runs {sorted(steps.tolist())}; random median "
        f"{np.median(random_steps)}"
    )
    assert np.median(steps) > 3 * np.median(random_steps)
    assert np.min(steps) > np.median(random_steps)
