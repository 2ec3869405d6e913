"""Tests for mpen.rl.tabular.estimate_model against hand-computed and brute-force estimates."""

from __future__ import annotations

from collections import defaultdict

import numpy as np
import pytest
import scipy.sparse as sp

from mpen.rl.tabular import TabularModel, estimate_model


def brute_force(s, a, r, s_next, terminal, n_states, n_actions, min_count, prior, rare, rare_reward, opt):
    """Python-loop reference of the documented estimator; returns dense arrays."""
    if rare_reward is None:
        rare_reward = min(r)
    n = defaultdict(int)
    fails = defaultdict(int)
    rsum = defaultdict(float)
    moves = defaultdict(int)
    for si, ai, ri, sn, ti in zip(s, a, r, s_next, terminal, strict=True):
        n[si, ai] += 1
        rsum[si, ai] += ri
        if ti:
            fails[si, ai] += 1
        else:
            moves[si, ai, sn] += 1
    counts = np.zeros((n_states, n_actions), dtype=np.int64)
    reward = np.zeros((n_states, n_actions))
    term = np.zeros((n_states, n_actions))
    dense = np.zeros((n_states * n_actions, n_states))
    for si in range(n_states):
        for ai in range(n_actions):
            c = n[si, ai]
            counts[si, ai] = c
            if c < min_count:
                reward[si, ai] = rare_reward if rare == "fail" else opt
                term[si, ai] = 1.0
                continue
            reward[si, ai] = (rsum[si, ai] + prior * rare_reward) / (c + prior)
            term[si, ai] = (fails[si, ai] + prior) / (c + prior)
            for sn in range(n_states):
                dense[si * n_actions + ai, sn] = moves[si, ai, sn] / (c + prior)
    return counts, reward, term, dense


def random_data(seed, n=400, n_states=7, n_actions=3):
    rng = np.random.default_rng(seed)
    s = rng.integers(0, n_states, n)
    a = rng.integers(0, n_actions, n)
    # uneven pair frequencies so that some pairs are rare or untried
    keep = rng.random(n) < np.where(s < 2, 0.05, 1.0)
    s, a = s[keep], a[keep]
    m = s.size
    terminal = rng.random(m) < 0.15
    s_next = np.where(terminal, -1, (s + rng.integers(-1, 2, m)) % n_states)
    r = np.where(terminal, -1.0, rng.normal(0.0, 0.3, m))
    return s, a, r, s_next, terminal


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize(
    ("min_count", "prior", "rare", "rare_reward"),
    [(5, 0.02, "fail", None), (1, 0.0, "fail", None), (3, 0.5, "optimistic", -2.0), (12, 1.0, "fail", -3.0)],
)
def test_matches_brute_force(seed, min_count, prior, rare, rare_reward):
    s, a, r, s_next, terminal = random_data(seed)
    model = estimate_model(
        s, a, r, s_next, terminal, 7, 3, min_count=min_count, failure_prior=prior, rare=rare,
        rare_reward=rare_reward, optimistic_value=0.25,
    )  # fmt: skip
    counts, reward, term, dense = brute_force(
        s, a, r, s_next, terminal, 7, 3, min_count, prior, rare, rare_reward, 0.25
    )
    assert isinstance(model, TabularModel)
    assert sp.issparse(model.transitions) and model.transitions.format == "csr"
    assert model.transitions.shape == (21, 7)
    np.testing.assert_array_equal(model.counts, counts)
    assert model.counts.dtype == np.int64
    np.testing.assert_allclose(model.reward, reward, rtol=0, atol=1e-12)
    np.testing.assert_allclose(model.terminal_prob, term, rtol=0, atol=1e-12)
    np.testing.assert_allclose(model.transitions.toarray(), dense, rtol=0, atol=1e-12)
    row_sums = np.asarray(model.transitions.sum(axis=1)).ravel()
    np.testing.assert_allclose(row_sums, 1.0 - model.terminal_prob.ravel(), atol=1e-12)
    # the data must actually exercise both regimes
    assert (counts < min_count).any() and (counts >= min_count).any()


def test_plain_counted_model_by_hand():
    # pair (0, 1): 4 samples: 2 -> state 1, 1 -> state 2, 1 failure; pair (1, 0): 1 sample -> state 0
    s = [0, 0, 0, 0, 1]
    a = [1, 1, 1, 1, 0]
    r = [0.0, 0.5, 0.0, -1.0, 0.2]
    s_next = [1, 1, 2, 0, 0]
    terminal = [False, False, False, True, False]
    m = estimate_model(s, a, r, s_next, terminal, 3, 2, min_count=1, failure_prior=0.0)
    np.testing.assert_array_equal(m.counts, [[0, 4], [1, 0], [0, 0]])
    assert m.reward[0, 1] == pytest.approx(-0.125)
    assert m.terminal_prob[0, 1] == pytest.approx(0.25)
    np.testing.assert_allclose(m.transitions[1].toarray(), [[0.0, 0.5, 0.25]])
    assert m.reward[1, 0] == pytest.approx(0.2) and m.terminal_prob[1, 0] == 0.0
    np.testing.assert_allclose(m.transitions[2].toarray(), [[1.0, 0.0, 0.0]])
    # untried pairs still fail with the minimum reward in the data
    for si, ai in [(0, 0), (1, 1), (2, 0), (2, 1)]:
        assert m.reward[si, ai] == -1.0 and m.terminal_prob[si, ai] == 1.0
        assert m.transitions[si * 2 + ai].nnz == 0


def test_failure_prior_and_rare_rule_exactly():
    # pair (0, 0): 5 samples (1 failure); pair (1, 0): 4 samples (rare with min_count=5)
    s = [0] * 5 + [1] * 4
    a = [0] * 9
    r = [0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, 0.0]
    s_next = [1, 1, 0, 1, 99, 0, 0, 0, 0]  # the terminal sample's s_next is out of range: ignored
    terminal = [False] * 4 + [True] + [False] * 4
    m = estimate_model(s, a, r, s_next, terminal, 2, 1)
    p = 0.02
    assert m.terminal_prob[0, 0] == pytest.approx((1 + p) / (5 + p), abs=1e-15)
    assert m.reward[0, 0] == pytest.approx((-1.0 - p) / (5 + p), abs=1e-15)
    np.testing.assert_allclose(m.transitions[0].toarray(), [[1 / (5 + p), 3 / (5 + p)]], atol=1e-15)
    # the rare pair fails for sure although all its samples were safe
    assert m.reward[1, 0] == -1.0 and m.terminal_prob[1, 0] == 1.0 and m.transitions[1].nnz == 0
    # at min_count=4 it is known, with the prior's failure mass
    m4 = estimate_model(s, a, r, s_next, terminal, 2, 1, min_count=4)
    assert m4.terminal_prob[1, 0] == pytest.approx(p / (4 + p), abs=1e-15)
    assert m4.reward[1, 0] == pytest.approx(-p / (4 + p), abs=1e-15)
    # explicit rare_reward replaces the data minimum both in the prior and the rare rule
    m2 = estimate_model(s, a, r, s_next, terminal, 2, 1, rare_reward=-10.0)
    assert m2.reward[0, 0] == pytest.approx((-1.0 - 10.0 * p) / (5 + p), abs=1e-15)
    assert m2.reward[1, 0] == -10.0
    # optimistic: rare pairs become terminal with the optimistic value as reward
    mo = estimate_model(s, a, r, s_next, terminal, 2, 1, rare="optimistic", optimistic_value=0.5)
    assert mo.reward[1, 0] == 0.5 and mo.terminal_prob[1, 0] == 1.0 and mo.transitions[1].nnz == 0
    assert mo.reward[0, 0] == pytest.approx(m.reward[0, 0])


def test_terminal_successors_are_ignored():
    s, a, r, s_next, terminal = random_data(3)
    m1 = estimate_model(s, a, r, s_next, terminal, 7, 3)
    other = np.where(terminal, np.arange(s.size) % 7, s_next)
    m2 = estimate_model(s, a, r, other, terminal, 7, 3)
    assert (m1.transitions != m2.transitions).nnz == 0
    np.testing.assert_array_equal(m1.terminal_prob, m2.terminal_prob)
    # integer 0/1 terminal flags are accepted
    m3 = estimate_model(s, a, r, s_next, terminal.astype(int), 7, 3)
    np.testing.assert_array_equal(m3.terminal_prob, m1.terminal_prob)


def test_no_data_with_rare_reward_fails_everywhere():
    empty = np.zeros(0, dtype=np.int64)
    m = estimate_model(empty, empty, np.zeros(0), empty, np.zeros(0, bool), 4, 2, rare_reward=-1.0)
    assert np.all(m.terminal_prob == 1.0) and np.all(m.reward == -1.0) and m.transitions.nnz == 0
    with pytest.raises(ValueError, match="rare_reward"):
        estimate_model(empty, empty, np.zeros(0), empty, np.zeros(0, bool), 4, 2)


def _call(**overrides):
    args = {
        "s": np.array([0, 1]),
        "a": np.array([0, 1]),
        "r": np.array([0.0, -1.0]),
        "s_next": np.array([1, -1]),
        "terminal": np.array([False, True]),
        "n_states": 2,
        "n_actions": 2,
    }
    args.update(overrides)
    return estimate_model(**args)


@pytest.mark.parametrize(
    ("overrides", "match"),
    [
        ({"s": np.array([0, 2])}, "s must lie"),
        ({"s": np.array([-1, 0])}, "s must lie"),
        ({"a": np.array([0, 2])}, "a must lie"),
        ({"s_next": np.array([2, -1])}, "s_next"),
        ({"s": np.array([0.0, 1.0])}, "integers"),
        ({"r": np.array([0.0])}, "shape"),
        ({"terminal": np.array([False, True, False])}, "shape"),
        ({"terminal": np.array([0, 2])}, "boolean"),
        ({"r": np.array([np.nan, 0.0])}, "finite"),
        ({"s": np.zeros((2, 1), dtype=int)}, "1-D"),
        ({"n_states": 0}, "n_states"),
        ({"n_actions": 1.5}, "n_actions"),
        ({"min_count": 0}, "min_count"),
        ({"failure_prior": -0.1}, "failure_prior"),
        ({"rare": "pessimistic"}, "rare"),
        ({"rare_reward": np.inf}, "rare_reward"),
    ],
)
def test_rejects_bad_input(overrides, match):
    with pytest.raises(ValueError, match=match):
        _call(**overrides)


def test_model_validates_shapes():
    with pytest.raises(ValueError, match="reward"):
        TabularModel(2, 2, np.zeros((2, 2)), np.zeros((2, 3)), np.zeros((2, 2)), sp.csr_matrix((4, 2)))
    with pytest.raises(ValueError, match="transitions"):
        TabularModel(2, 2, np.zeros((2, 2)), np.zeros((2, 2)), np.zeros((2, 2)), sp.csr_matrix((2, 2)))
