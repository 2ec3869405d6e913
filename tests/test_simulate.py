"""The simulated cart-pole logs (mpen.data.simulate): the controller's episodes and their targets."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from mpen.data.simulate import simulate_cartpole
from mpen.envs.cartpole import DEFAULT_PARAMS


def test_steered_controller_episodes_reach_the_track_ends_and_default_logs_are_unchanged():
    plain = simulate_cartpole(2, 20, 0.3, 300, seed=1, view="full")
    pd.testing.assert_frame_equal(
        plain, simulate_cartpole(2, 20, 0.3, 300, seed=1, view="full", target_spread=0)
    )
    steered = simulate_cartpole(2, 20, 0.3, 300, seed=1, view="full", target_spread=3.0)
    ctrl = steered[steered.behaviour == "controller"]
    # balanced poles far from the centre, and failures at the track's end
    assert (plain.x.abs() > 1.5).mean() == 0.0
    assert (ctrl.x.abs() > 1.5).mean() > 0.05
    edge = 0.95 * DEFAULT_PARAMS.x_threshold
    assert (ctrl[ctrl.terminal].x.abs() > edge).sum() >= 3
    assert (plain[plain.terminal].x.abs() > edge).sum() == 0
    # the random episodes come first and do not depend on the targets
    pd.testing.assert_frame_equal(
        plain[plain.behaviour == "random"], steered[steered.behaviour == "random"], check_like=True
    )
    with pytest.raises(ValueError, match="target_spread"):
        simulate_cartpole(1, 1, target_spread=np.inf)


def test_pd_controller_follows_its_rule_on_the_observed_angle_and_balances_a_while():
    """--controller pd: with epsilon 0 every action is the rule's on the logged angles (no change of angle
    at an episode's first row); with epsilon 0.2 it balances far longer than chance and still fails."""
    df = simulate_cartpole(0, 5, epsilon=0.0, max_steps=400, seed=3, controller="pd")
    angle = df["theta"].to_numpy()
    first = df["t"].to_numpy() == 0
    prev = np.where(first, angle, np.r_[angle[:1], angle[:-1]])
    u = 18.0 * angle + 3.0 * (angle - prev) / DEFAULT_PARAMS.tau
    np.testing.assert_array_equal(df["action"].to_numpy(), np.where(u > 0, 2, 0))
    noisy = simulate_cartpole(0, 20, epsilon=0.2, max_steps=5_000, seed=4, controller="pd")
    lengths = noisy.groupby("episode").size()
    random_lengths = simulate_cartpole(20, 0, seed=4).groupby("episode").size()
    assert lengths.median() > 5 * random_lengths.median()
    assert noisy["terminal"].sum() == 20, "a mediocre controller: every episode fails within 5,000 steps"
    assert (noisy["behaviour"] == "controller").all()
    with pytest.raises(ValueError, match="controller"):
        simulate_cartpole(0, 1, controller="bang-bang")


def test_simulate_command_takes_the_controller(tmp_path):
    from conftest import assert_refused, invoke

    out = tmp_path / "pd.csv"
    args = ["simulate", "--out", out, "--episodes", "1", "--behaviour-episodes", "2", "--epsilon", "0"]
    res = invoke(*args, "--controller", "pd", "--seed", "1")
    assert res.exit_code == 0, res.stderr
    log = pd.read_csv(out)
    assert set(log["behaviour"]) == {"random", "controller"}
    bad = ["simulate", "--out", tmp_path / "x.csv", "--behaviour-episodes", "1", "--controller", "pid"]
    assert_refused(invoke(*bad), "--controller", tmp_path / "x.csv")
    ib = ["simulate", "--plant", "ib", "--episodes", "1", "--controller", "pd", "--out", tmp_path / "ib.csv"]
    assert_refused(invoke(*ib), "--controller", tmp_path / "ib.csv")
