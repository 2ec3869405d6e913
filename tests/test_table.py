"""The table stage (mpen.rl.table): its settings validate themselves, the grid rules against NumPy
references, and planning on records against value iteration on the hand-counted model."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from mpen.rl.discretize import Discretizer
from mpen.rl.table import TableConfig, fit_grid, grid_arrays, majority_policy, plan_table


def test_defaults_and_field_order_are_the_experiments():
    # the field order is part of every results.json (the configuration is written as it is)
    assert list(TableConfig().to_dict()) == [
        "gamma",
        "bins",
        "method",
        "clip",
        "sigma",
        "rotate",
        "refit",
        "min_count",
        "failure_prior",
        "components",
    ]
    assert TableConfig().gamma == 0.9 and TableConfig().method == "fixed"


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("gamma", 1.0, "table.gamma"),
        ("gamma", -0.1, "table.gamma"),
        ("bins", 1, "table.bins"),
        ("bins", 2.5, "table.bins"),
        ("method", "equal", "table.method must be one of fixed, uniform, sigma, quantile"),
        ("clip", 0.5, "table.clip"),
        ("sigma", 0.0, "table.sigma"),
        ("rotate", "ica", "table.rotate"),
        ("min_count", 0, "table.min_count"),
        ("failure_prior", -1.0, "table.failure_prior"),
        ("failure_prior", float("inf"), "table.failure_prior"),
    ],
)
def test_bad_settings_are_refused_with_their_name(field, value, message):
    with pytest.raises(ValueError, match=message):
        dataclasses.replace(TableConfig(), **{field: value})


def test_bins_zero_and_two_are_allowed():
    assert TableConfig(bins=0).bins == 0 and TableConfig(bins=2, min_count=1, failure_prior=0.0).bins == 2


X = np.random.default_rng(0).normal(size=(2000, 2)) * [1.0, 3.0] + [0.5, -1.0]


def test_fixed_uses_the_given_ranges_else_the_robust_range():
    low, high = np.array([-2.0, -4.0]), np.array([2.0, 4.0])
    g = fit_grid(X, 4, TableConfig(), (low, high))
    np.testing.assert_allclose(g.edges, [[-1.0, 0.0, 1.0], [-2.0, 0.0, 2.0]])
    g = fit_grid(X, 4, TableConfig())  # no ranges (a learned state): equal width over the 1-99 % range
    lo, hi = np.quantile(X, 0.01, axis=0), np.quantile(X, 0.99, axis=0)
    want = lo[:, None] + (hi - lo)[:, None] * np.arange(1, 4)[None, :] / 4
    np.testing.assert_allclose(g.edges, want)
    assert fit_grid(X, 4, TableConfig(method="uniform"), (low, high)).edges.tolist() == g.edges.tolist()


def test_sigma_and_quantile_rules():
    g = fit_grid(X, 5, TableConfig(method="sigma", sigma=2.0))
    mean, sd = X.mean(0), X.std(0)
    want = (mean - 2 * sd)[:, None] + (4 * sd)[:, None] * np.arange(1, 5)[None, :] / 5
    np.testing.assert_allclose(g.edges, want)
    counts = np.bincount(fit_grid(X, 4, TableConfig(method="quantile")).transform(X), minlength=16)
    per_dim = counts.reshape(4, 4)
    np.testing.assert_allclose(per_dim.sum(1), 500, atol=1)  # equal frequency along the first dimension
    rotated = fit_grid(X, 3, TableConfig(method="sigma", rotate="pca"))
    assert rotated.rotation is not None and grid_arrays(rotated)["rotation"].shape == (2, 2)
    assert grid_arrays(g)["center"].tolist() == [0.0, 0.0] and grid_arrays(g)["rotation"].tolist() == [
        [1.0, 0.0],
        [0.0, 1.0],
    ]


def test_plan_table_is_optimal_for_the_counted_model():
    """Random walks on a 1-D track of 6 cells (continuous positions), failing off either end; the policy
    must be greedy for Q* of the model counted by hand (min_count 1, no prior: plain frequencies)."""
    rng = np.random.default_rng(3)
    n, cells = 4000, 6
    x = rng.uniform(0, cells, n)
    a = rng.integers(0, 3, n)
    x_next = x + (a - 1) * rng.uniform(0.5, 1.5, n)
    terminal = (x_next < 0) | (x_next >= cells)
    reward = np.where(terminal, -1.0, -0.01 * (a == 2))
    records = {
        "x": x[:, None],
        "action": a,
        "reward": reward,
        "x_next": x_next[:, None],
        "terminal": terminal,
    }
    grid = Discretizer.from_ranges(np.array([0.0]), np.array([float(cells)]), cells)
    table = TableConfig(gamma=0.9, min_count=1, failure_prior=0.0)
    model, pi = plan_table(records, grid, table, 3)

    s, s2 = np.clip(x.astype(int), 0, cells - 1), np.clip(np.floor(x_next).astype(int), 0, cells - 1)
    count = np.zeros((cells, 3))
    r_sum = np.zeros((cells, 3))
    moves = np.zeros((cells, 3, cells))
    for i in range(n):
        count[s[i], a[i]] += 1
        r_sum[s[i], a[i]] += reward[i]
        if not terminal[i]:
            moves[s[i], a[i], s2[i]] += 1
    r_mean, p = r_sum / count, moves / count[..., None]
    np.testing.assert_array_equal(model.counts, count)
    q = np.zeros((cells, 3))
    for _ in range(2000):
        q = r_mean + 0.9 * p @ q.max(1)
    chosen = q[np.arange(cells), pi.policy]
    np.testing.assert_allclose(chosen, q.max(1), atol=1e-9)
    assert pi.policy[0] != 0 and pi.policy[-1] != 2  # never step off the track


def test_a_rarely_tried_pair_is_the_worst_outcome_also_where_every_reward_is_a_cost():
    """Costs and no failures (the Industrial Benchmark's kind of log): the pair tried once must not look
    better than the well-tried one. Counting it as one step of the lowest cost and an end, as a failure
    of a -1/0 reward is counted, would make it the best action, since carrying on costs more than ending."""
    from mpen.rl.returns import value_range

    def lowest_value(reward, terminal, gamma):
        return value_range(reward, terminal, gamma)[0]

    n = 12
    records = {  # one cell; action 0 tried 11 times at cost 0.5, action 1 once at cost 1 (fewer than 5)
        "x": np.full((n, 1), 0.5),
        "action": np.r_[np.zeros(n - 1, int), 1],
        "reward": np.r_[np.full(n - 1, -0.5), -1.0],
        "x_next": np.full((n, 1), 0.5),
        "terminal": np.zeros(n, bool),
    }
    grid = Discretizer.from_ranges(np.array([0.0]), np.array([1.0]), 2)
    table = TableConfig(gamma=0.9, min_count=5, failure_prior=0.0)
    model, pi = plan_table(records, grid, table, 2)
    assert lowest_value(records["reward"], records["terminal"], 0.9) == pytest.approx(-10.0)
    cell = int(grid.transform(records["x"][:1])[0])
    assert model.terminal_prob[cell, 1] == 1.0 and model.reward[cell, 1] == pytest.approx(-10.0)
    assert pi.policy[cell] == 0, "the rare pair is the worst case (-10), carrying on costs -5"
    # with a failure reward the lowest value is what it was: the lowest reward (-1 on failure, 0 else)
    assert lowest_value(np.array([0.0, 0.0, -1.0]), np.array([False, False, True]), 0.99) == -1.0
    assert lowest_value(np.zeros(3), np.zeros(3, bool), 0.99) == 0.0


def test_majority_policy_matches_a_count_per_cell_with_ties_to_the_newest():
    rng = np.random.default_rng(0)
    policies = [rng.integers(0, 3, 200) for _ in range(4)]
    got = majority_policy(policies, 3)
    for s in range(200):
        votes = [int(p[s]) for p in policies]
        counts = [votes.count(a) for a in range(3)]
        best = [a for a in range(3) if counts[a] == max(counts)]
        want = votes[-1] if votes[-1] in best else min(best)
        assert got[s] == want, (s, votes)
    assert np.array_equal(majority_policy(policies[:1], 3), policies[0])


def test_the_protocol_votes_over_plans_on_one_grid_and_restarts_on_a_new_one():
    from mpen.experiments.protocol import ProtocolConfig
    from mpen.stages.table import Voter

    grid = Discretizer.from_ranges(-np.ones(2), np.ones(2), 3)
    other = Discretizer.from_ranges(-2 * np.ones(2), 2 * np.ones(2), 3)
    a, b = np.zeros(9, np.int64), np.ones(9, np.int64)
    voter = Voter(1, 3, 2)
    assert np.array_equal(voter.add(0, a, grid), a)
    assert np.array_equal(voter.add(0, b, grid), b)  # one each: the newest wins the tie
    assert np.array_equal(voter.add(0, a, grid), a)  # a, b, a
    assert np.array_equal(voter.add(0, b, grid), b)  # b, a, b (the first a dropped out)
    assert np.array_equal(voter.add(0, a, other), a)  # a new grid: only the new plan counts
    voter.clear()
    assert np.array_equal(voter.add(0, b, other), b)
    assert Voter(1, 1, 2).add(0, a, grid) is a  # the paper: the newest plan itself
    with pytest.raises(ValueError, match="vote"):
        ProtocolConfig(vote=0)
