"""Tests for mpen.rl.policy_iteration: exact evaluation, PI vs VI, a known chain, warm starts."""

from __future__ import annotations

import importlib

import numpy as np
import pytest
import scipy.sparse as sp

from mpen.rl.policy_iteration import PIResult, evaluate_policy, policy_iteration, q_values, value_iteration
from mpen.rl.tabular import TabularModel, estimate_model

# the package re-exports the function `policy_iteration`, which shadows the submodule attribute
pi_module = importlib.import_module("mpen.rl.policy_iteration")


def random_model(seed: int, n_states: int = 40, n_actions: int = 3, dead_frac: float = 0.2) -> TabularModel:
    """Random sparse MDP: a few successors per pair, random failure probabilities, some dead states."""
    rng = np.random.default_rng(seed)
    term = np.where(
        rng.random((n_states, n_actions)) < 0.4, 0.0, rng.uniform(0.0, 0.4, (n_states, n_actions))
    )
    dead = rng.random(n_states) < dead_frac
    term[dead] = 1.0
    dense = np.zeros((n_states * n_actions, n_states))
    for row in range(n_states * n_actions):
        k = rng.integers(1, 5)
        succ = rng.choice(n_states, size=k, replace=False)
        dense[row, succ] = rng.dirichlet(np.ones(k)) * (1.0 - term.ravel()[row])
    reward = rng.normal(size=(n_states, n_actions)) - 2.0 * term
    return TabularModel(
        n_states, n_actions, np.ones((n_states, n_actions), np.int64), reward, term, sp.csr_matrix(dense)
    )


def dense_values(model: TabularModel, policy: np.ndarray, gamma: float) -> np.ndarray:
    """Brute-force float64 evaluation on the full state space."""
    rows = np.arange(model.n_states) * model.n_actions + policy
    p_pi = model.transitions.toarray()[rows]
    r_pi = model.reward[np.arange(model.n_states), policy]
    return np.linalg.solve(np.eye(model.n_states) - gamma * p_pi, r_pi)


def chain_model(n: int = 6, risk: float = 0.1) -> TabularModel:
    """Chain 0..n-1; action 0 = left (certain; from 0 it fails), action 1 = right (fails w.p. risk)."""
    term = np.zeros((n, 2))
    reward = np.zeros((n, 2))
    dense = np.zeros((2 * n, n))
    for s in range(n):
        if s == 0:
            term[s, 0], reward[s, 0] = 1.0, -1.0
        else:
            dense[2 * s, s - 1] = 1.0
        if s == n - 1:
            dense[2 * s + 1, s] = 1.0  # safe absorbing end
        else:
            term[s, 1], reward[s, 1] = risk, -risk
            dense[2 * s + 1, s + 1] = 1.0 - risk
    return TabularModel(n, 2, np.ones((n, 2), np.int64), reward, term, sp.csr_matrix(dense))


@pytest.mark.parametrize("gamma", [0.5, 0.9, 0.99])
@pytest.mark.parametrize("solver", ["auto", "direct"])
def test_sparse_evaluation_equals_dense(gamma, solver):
    rng = np.random.default_rng(11)
    for seed in range(4):
        model = random_model(seed)
        for _ in range(3):
            policy = rng.integers(0, model.n_actions, model.n_states)
            got = evaluate_policy(model, policy, gamma, solver=solver)
            np.testing.assert_allclose(got, dense_values(model, policy, gamma), rtol=0, atol=1e-10)


def test_krylov_fallback_to_direct(monkeypatch):
    model = random_model(5, n_states=60)
    policy = np.zeros(60, dtype=np.int64)
    calls = []
    real_splu = pi_module.spla.splu
    monkeypatch.setattr(pi_module.spla, "splu", lambda *a, **k: calls.append(1) or real_splu(*a, **k))
    expected = dense_values(model, policy, 0.9)
    np.testing.assert_allclose(evaluate_policy(model, policy, 0.9), expected, atol=1e-10)
    assert not calls  # the Krylov solve was accepted
    monkeypatch.setattr(pi_module, "KRYLOV_MAXITER", 1)
    np.testing.assert_allclose(evaluate_policy(model, policy, 0.9), expected, atol=1e-10)
    assert calls  # too few Krylov steps: the residual check sent it to the LU


@pytest.mark.parametrize("seed", range(6))
def test_policy_iteration_matches_value_iteration(seed):
    model = random_model(seed)
    for gamma in (0.8, 0.95):
        pi = policy_iteration(model, gamma=gamma)
        vi = value_iteration(model, gamma=gamma)
        assert pi.converged and vi.converged
        np.testing.assert_allclose(pi.values, vi.values, rtol=0, atol=1e-8)
        # Bellman optimality of the PI values, and consistency of the returned q
        np.testing.assert_allclose(pi.q, q_values(model, pi.values, gamma), atol=1e-12)
        np.testing.assert_allclose(pi.q.max(axis=1), pi.values, atol=1e-10)
        srt = np.sort(vi.q, axis=1)
        clear = srt[:, -1] - srt[:, -2] > 1e-6
        assert clear.mean() > 0.5
        np.testing.assert_array_equal(pi.policy[clear], vi.policy[clear])


@pytest.mark.parametrize("seed", range(3))
def test_pi_vs_vi_on_estimated_models(seed):
    rng = np.random.default_rng(seed)
    n_states, n_actions, n = 30, 3, 3000
    s = rng.integers(0, n_states, n)
    a = rng.integers(0, n_actions, n)
    terminal = rng.random(n) < 0.02 + 0.2 * (s >= 25) * (a == 2)
    s_next = np.clip(s + a - 1 + rng.integers(-1, 2, n), 0, n_states - 1)
    r = np.where(terminal, -1.0, 0.0)
    model = estimate_model(s, a, r, s_next, terminal, n_states, n_actions)
    pi = policy_iteration(model)
    vi = value_iteration(model, gamma=0.9)
    np.testing.assert_allclose(pi.values, vi.values, atol=1e-8)
    np.testing.assert_allclose(pi.values, dense_values(model, pi.policy, 0.9), atol=1e-10)


def test_chain_known_optimum():
    n, risk, gamma = 6, 0.1, 0.9
    model = chain_model(n, risk)
    # the default init (greedy on immediate reward; ties -> lowest) goes left except at state 0
    res = policy_iteration(model, gamma=gamma)
    np.testing.assert_array_equal(res.policy, np.ones(n, dtype=np.int64))
    assert res.iterations >= 2
    # V(s) = -risk * sum_{k < n-1-s} ((1 - risk) * gamma)^k
    expected = np.array([-risk * sum(((1 - risk) * gamma) ** k for k in range(n - 1 - s)) for s in range(n)])
    np.testing.assert_allclose(res.values, expected, atol=1e-12)
    assert isinstance(res, PIResult) and res.policy.dtype == np.int64
    # the left policy walks to 0 and fails: V(s) = -gamma**s
    left = evaluate_policy(model, np.zeros(n, dtype=np.int64), gamma)
    np.testing.assert_allclose(left, -(gamma ** np.arange(n)), atol=1e-12)
    # with a very risky right move, the optimum mixes directions: check against all 2**n policies
    risky_model = chain_model(n, risk=0.9)
    risky = policy_iteration(risky_model, gamma=gamma)
    policies = (np.arange(2**n)[:, None] >> np.arange(n)[None, :]) & 1
    best = np.max([dense_values(risky_model, p, gamma) for p in policies], axis=0)
    np.testing.assert_allclose(risky.values, best, atol=1e-12)
    assert risky.policy[n - 1] == 1 and risky.policy[n - 2] == 0


def test_warm_start_same_result_fewer_iterations():
    for seed in range(4):
        model = random_model(seed, n_states=80)
        cold = policy_iteration(model, gamma=0.9)
        warm = policy_iteration(model, gamma=0.9, init_policy=cold.policy)
        assert warm.iterations == 1 <= cold.iterations
        np.testing.assert_array_equal(warm.policy, cold.policy)
        np.testing.assert_allclose(warm.values, cold.values, atol=1e-12)
        rng = np.random.default_rng(seed)
        other = policy_iteration(model, gamma=0.9, init_policy=rng.integers(0, 3, 80))
        np.testing.assert_allclose(other.values, cold.values, atol=1e-10)
    # the realistic case: warm start from the policy of a model with less data
    rng = np.random.default_rng(7)
    s = rng.integers(0, 50, 6000)
    a = rng.integers(0, 3, 6000)
    terminal = rng.random(6000) < 0.02 + 0.3 * (s % 10 == 0) * (a == 0)
    s_next = np.clip(s + a - 1, 0, 49)
    r = -terminal.astype(float)
    model = estimate_model(s, a, r, s_next, terminal, 50, 3)
    earlier = estimate_model(s[:5000], a[:5000], r[:5000], s_next[:5000], terminal[:5000], 50, 3)
    cold = policy_iteration(model)
    warm = policy_iteration(model, init_policy=policy_iteration(earlier).policy)
    assert warm.iterations <= cold.iterations
    np.testing.assert_allclose(warm.values, cold.values, atol=1e-10)


def test_ties_keep_current_action_else_lowest_index():
    # two identical actions everywhere
    dense = np.zeros((8, 4))
    for s in range(4):
        dense[2 * s : 2 * s + 2, (s + 1) % 4] = 0.5
    term = np.full((4, 2), 0.5)
    model = TabularModel(4, 2, np.ones((4, 2), np.int64), np.full((4, 2), -0.5), term, sp.csr_matrix(dense))
    assert np.all(policy_iteration(model).policy == 0)
    init = np.array([1, 0, 1, 1])
    res = policy_iteration(model, init_policy=init)
    np.testing.assert_array_equal(res.policy, init)
    assert res.iterations == 1
    np.testing.assert_array_equal(value_iteration(model, 0.9).policy, 0)


def test_default_init_is_greedy_on_reward():
    model = chain_model(5)
    with pytest.warns(RuntimeWarning):
        res = policy_iteration(model, gamma=0.9, max_iter=1)  # one evaluation of the initial policy
    np.testing.assert_array_equal(res.policy, [1, 0, 0, 0, 0])
    assert not res.converged and res.iterations == 1


def test_states_without_successors_have_closed_form_values():
    empty = np.zeros(0, dtype=np.int64)
    model = estimate_model(empty, empty, np.zeros(0), empty, np.zeros(0, bool), 5, 2, rare_reward=-1.0)
    res = policy_iteration(model)
    np.testing.assert_array_equal(res.values, -1.0)
    assert res.iterations == 1
    # gamma = 0: values are the immediate rewards of the greedy policy
    m = random_model(1)
    np.testing.assert_allclose(policy_iteration(m, gamma=0.0).values, m.reward.max(axis=1))


def test_max_iter_warns_and_returns_consistent_triple():
    model = chain_model(8)
    with pytest.warns(RuntimeWarning, match="did not converge"):
        res = policy_iteration(model, max_iter=1)
    np.testing.assert_allclose(res.values, dense_values(model, res.policy, 0.9), atol=1e-12)
    with pytest.warns(RuntimeWarning, match="did not converge"):
        assert not value_iteration(model, 0.9, max_iter=3).converged


def test_rejects_bad_input():
    model = chain_model(4)
    with pytest.raises(ValueError, match="gamma"):
        policy_iteration(model, gamma=1.0)
    with pytest.raises(ValueError, match="gamma"):
        value_iteration(model, gamma=-0.1)
    with pytest.raises(ValueError, match="shape"):
        policy_iteration(model, init_policy=np.zeros(3, dtype=int))
    with pytest.raises(ValueError, match="lie in"):
        policy_iteration(model, init_policy=np.array([0, 1, 2, 0]))
    with pytest.raises(ValueError, match="integers"):
        evaluate_policy(model, np.zeros(4), 0.9)
    with pytest.raises(ValueError, match="solver"):
        evaluate_policy(model, np.zeros(4, dtype=int), 0.9, solver="cg")
    with pytest.raises(ValueError, match="values"):
        q_values(model, np.zeros(5), 0.9)
