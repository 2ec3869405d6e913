"""The regulation read from a log (``mpen.data.regulation``): which columns the actions move, against the
closed form of a linear plant; Bryson's weights and the medians against NumPy; ``--regulate auto`` and
``--observation-columns auto`` through the commands."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from conftest import assert_refused, invoke

import mpen
from mpen.data.regulation import (
    RESPONSE_STEPS,
    action_response,
    infer_regulation,
    responding_columns,
)
from mpen.data.transitions import Transitions
from mpen.models.checkpoint import load_model
from mpen.stages.lqr import Settings, regulated

NOISE, GAIN, EPISODE = 0.05, 0.2, 50


def plant_log(n: int = 20_000, seed: int = 0, continuous: bool = False) -> tuple[Transitions, list[str]]:
    """A double integrator driven by actions -1, 0, 1 (labels 0, 1, 2), with a random walk the actions do
    not touch and a constant column; episodes of ``EPISODE`` rows."""
    rng = np.random.default_rng(seed)
    labels = rng.integers(0, 3, n)
    u = labels - 1.0
    pos, vel, walk = np.zeros(n), np.zeros(n), np.zeros(n)
    for i in range(1, n):
        if i % EPISODE == 0:
            continue  # a new episode starts at rest
        vel[i] = vel[i - 1] + GAIN * u[i - 1] + NOISE * rng.standard_normal()
        pos[i] = pos[i - 1] + 0.1 * vel[i - 1]
        walk[i] = walk[i - 1] + 0.3 * rng.standard_normal()
    obs = np.column_stack([pos, vel, walk, np.full(n, 2.0)])
    action = u[:, None] if continuous else labels
    t = Transitions(
        obs=obs,
        action=action,
        reward=np.zeros(n),
        terminal=np.zeros(n, bool),
        episode=np.arange(n) // EPISODE,
    )
    return t, ["pos", "vel", "walk", "constant"]


def test_response_of_a_driven_column_matches_its_closed_form():
    """The velocity's change over K steps is GAIN times the K actions' sum plus K noise terms, so the
    actions explain var(GAIN sum u) / (that + K NOISE^2) of it; the walk and the constant get none."""
    t, _ = plant_log()
    response = action_response(t, n_actions=3)
    k = RESPONSE_STEPS
    driven = GAIN**2 * k * (2 / 3)  # u uniform on -1, 0, 1: variance 2/3
    assert response[1] == pytest.approx(driven / (driven + k * NOISE**2), abs=0.02)
    assert response[0] > 0.5  # the position integrates the velocity: the actions show after two steps
    assert response[2] < 0.01 and response[3] == 0.0
    # continuous actions: the action vector itself as the regressor, the same share
    tc, _ = plant_log(continuous=True)
    assert action_response(tc)[1] == pytest.approx(response[1], abs=0.01)


def test_inferred_weights_and_setpoints_are_brysons_rule_on_the_log():
    t, cols = plant_log()
    reg = infer_regulation(t, cols, n_actions=3)
    assert reg.columns == ("pos", "vel")
    for name, w, s in zip(reg.columns, reg.weights, reg.setpoints, strict=True):
        v = t.obs[:, cols.index(name)]
        med = np.median(v)
        assert s == pytest.approx(med)
        assert w == pytest.approx(1 / np.quantile(np.abs(v - med), 0.99) ** 2)
    assert set(reg.response) == set(cols)
    line = reg.describe()
    assert "pos (weight" in line and "2 columns left out" in line
    idx, why = responding_columns(t, cols, 3)
    assert idx == (0, 1) and why.startswith("the actions move: pos, vel (2 columns left out")


def test_a_log_whose_actions_move_nothing_is_refused():
    t, cols = plant_log(n=2_000)
    still = Transitions(
        obs=t.obs[:, 2:], action=t.action, reward=t.reward, terminal=t.terminal, episode=t.episode
    )
    with pytest.raises(ValueError, match=r"no observation column responds to the actions.*--regulate"):
        infer_regulation(still, cols[2:], 3)
    with pytest.raises(ValueError, match="too few rows"):
        action_response(Transitions(t.obs[:8], t.action[:8], t.reward[:8], t.terminal[:8], t.episode[:8]))


def test_the_response_is_measured_on_bounded_windows_within_the_memory_limit(monkeypatch):
    """Beyond MAX_WINDOWS windows an evenly spaced subset is used (the same shares, within sampling); fits
    that would pass the memory limit are refused before they are allocated."""
    import mpen.data.regulation as regulation

    t, _ = plant_log()
    full = action_response(t, 3)
    monkeypatch.setattr(regulation, "MAX_WINDOWS", 5_000)
    np.testing.assert_allclose(action_response(t, 3), full, atol=0.03)
    monkeypatch.setenv("MPEN_MEMORY_LIMIT_GB", "0.001")
    with pytest.raises(ValueError, match="telling which observables the actions move would need about"):
        action_response(t, 3)


def test_regulated_with_auto_takes_the_logs_columns_and_keeps_a_given_setpoint():
    t, cols = plant_log()
    reg = infer_regulation(t, cols, 3)
    idx, w, target = regulated(Settings(regulate="auto"), cols)  # before the log is read: nothing yet
    assert idx.size == 0
    idx, w, target = regulated(Settings(regulate="auto", setpoint="vel=0.5"), cols, reg)
    assert idx.tolist() == [0, 1] and w.tolist() == list(reg.weights)
    assert target.tolist() == [reg.setpoints[0], 0.5]
    with pytest.raises(ValueError, match="--setpoint walk: --regulate auto leaves the column out"):
        regulated(Settings(regulate="auto", setpoint="walk=1"), cols, reg)
    with pytest.raises(ValueError, match="'nope' is not an observation column"):
        regulated(Settings(regulate="auto", setpoint="nope=1"), cols)


@pytest.fixture(scope="module")
def cart_pole_log(tmp_path_factory):
    """A short random-action cart-pole log with one column the actions do not move."""
    from mpen.data.simulate import simulate_cartpole, write_dataset

    df: pd.DataFrame = simulate_cartpole(60, 0, max_steps=300, seed=1)
    df["drift"] = np.random.default_rng(1).standard_normal(len(df)).cumsum()
    path = tmp_path_factory.mktemp("reg") / "log.csv"
    write_dataset(path, df)
    return path


COLS = ["--obs", "x,x_dot,theta,drift", "--action", "action", "--reward", "reward", "--episode", "episode"]
COLS += ["--terminal", "terminal"]
SMALL = ["--past", "3", "--future", "5", "--state-dim", "3", "--hidden-dim", "12", "--max-epochs", "3"]


def test_auto_head_columns_and_auto_regulation_through_the_commands(cart_pole_log, tmp_path):
    """`mpen fit --observation-columns auto` keeps the head on the columns the actions move and says so;
    `mpen plan --method lqr --regulate auto` regulates those at Bryson's weights, says so in one line and
    stores why in the policy."""
    model = tmp_path / "model"
    res = invoke(
        "fit", "--data", cart_pole_log, *COLS, *SMALL, "--observation-weight", "1",
        "--observation-columns", "auto", "--out", model,
    )  # fmt: skip
    assert res.exit_code == 0, res.stderr
    assert "observation columns the actions move: x, x_dot, theta (1 column left out" in res.stderr
    assert load_model(model).config.observation_columns == (0, 1, 2)
    out = tmp_path / "policy"
    res = invoke(
        "plan", "--data", cart_pole_log, "--model", model, "--out", out, "--method", "lqr",
        "--regulate", "auto", "--fit-horizon", "1",
    )  # fmt: skip
    assert res.exit_code == 0, res.stderr
    assert "--regulate auto: regulating the columns the actions move: x (weight" in res.stderr
    meta = mpen.load_policy(out).meta["lqr"]
    assert list(meta["regulate"]) == ["x", "x_dot", "theta"]
    assert meta["inferred"]["response"]["drift"] < 0.05 <= meta["inferred"]["response"]["theta"]
    df = pd.read_csv(cart_pole_log)
    x = df["x"].to_numpy()
    assert meta["setpoint"]["x"] == pytest.approx(np.median(x))
    assert meta["regulate"]["x"] == pytest.approx(1 / np.quantile(np.abs(x - np.median(x)), 0.99) ** 2)


def test_fit_and_plan_with_their_defaults_give_the_regulator(cart_pole_log, tmp_path):
    """Nothing named but the columns (the failure column among them): fit takes the regulator preset,
    plan (--method auto) the regulator with --regulate auto, each said in one line; an option of the table
    turns plan's choice to the table, and a model of the paper's network gets the table."""
    model = tmp_path / "model"
    res = invoke("fit", "--data", cart_pole_log, *COLS, *SMALL, "--out", model)
    assert res.exit_code == 0, res.stderr
    assert "mpen: preset regulator (the actions are discrete labels and the log has failures" in res.stderr
    assert load_model(model).config.observation_weight == 3.0
    plan = ["plan", "--data", cart_pole_log, "--model", model]
    res = invoke(*plan, "--out", tmp_path / "p", "--fit-horizon", 1)
    assert res.exit_code == 0, res.stderr
    assert "mpen: method lqr (the model was fit with the regulator preset: --regulate auto" in res.stderr
    policy = mpen.load_policy(tmp_path / "p")
    assert policy.kind == "lqr" and "inferred" in policy.meta["lqr"]
    res = invoke(*plan, "--out", tmp_path / "t", "--bins", 4)
    assert res.exit_code == 0, res.stderr
    assert "mpen: method fixed (--bins is not an option of --method lqr" in res.stderr
    assert mpen.load_policy(tmp_path / "t").kind == "table"
    paper = tmp_path / "paper"
    res = invoke("fit", "--data", cart_pole_log, *COLS, *SMALL, "--preset", "default", "--out", paper)
    assert res.exit_code == 0, res.stderr
    res = invoke("plan", "--data", cart_pole_log, "--model", paper, "--out", tmp_path / "q")
    assert res.exit_code == 0, res.stderr
    assert "mpen: method fixed (the model was not fit with the regulator preset" in res.stderr
    assert mpen.load_policy(tmp_path / "q").kind == "table"


def test_auto_regulation_past_the_memory_limit_is_refused_writing_nothing(cart_pole_log, tmp_path):
    """The response's fits are bounded before they are allocated: one line, exit 2, no policy."""
    model = tmp_path / "model"
    res = invoke("fit", "--data", cart_pole_log, *COLS, *SMALL, "--preset", "default", "--out", model)
    assert res.exit_code == 0, res.stderr
    out = tmp_path / "policy"
    plan = ["plan", "--data", cart_pole_log, "--model", model, "--out", out, "--method", "lqr"]
    auto = ["--regulate", "auto", "--fit-horizon", 1]
    res = invoke(*plan, *auto, env={"MPEN_MEMORY_LIMIT_GB": "0.0006"})
    said = "telling which observables the actions move would need about"
    assert_refused(res, said, out, after_work=True)  # after the line that names the columns
