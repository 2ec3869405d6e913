"""Neural fitted Q iteration: settings, the fit against exact value iteration, padding and batching."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from mpen.rl import nfq

N_CHAIN = 6  # states 0..5; action 0 moves left, 1 stays, 2 moves right; leaving state 0 to the left fails


def chain_transitions() -> dict:
    """All (state, action) pairs of a chain, twice; failure (-1, absorbing) only at the left."""
    rows = []
    for s in range(N_CHAIN):
        for a in range(3):
            nxt = s + (a - 1)
            fail = nxt < 0
            rows.append((s, a, -1.0 if fail else 0.0, fail, min(max(nxt, 0), N_CHAIN - 1)))
    rows = rows * 2
    eye = np.eye(N_CHAIN, dtype=np.float32)
    s, a, r, term, s2 = (np.array(v) for v in zip(*rows, strict=True))
    return {"x": eye[s], "action": a, "reward": r, "terminal": term, "x_next": eye[s2], "s": s, "s2": s2}


def exact_q(gamma: float, sweeps: int = 500) -> np.ndarray:
    """Q* of the chain by value iteration in float64 (the independent reference)."""
    q = np.zeros((N_CHAIN, 3))
    for _ in range(sweeps):
        v = q.max(1)
        new = np.empty_like(q)
        for s in range(N_CHAIN):
            for a in range(3):
                nxt = s + a - 1
                new[s, a] = -1.0 if nxt < 0 else gamma * v[min(nxt, N_CHAIN - 1)]
        q = new
    return q


def test_config_validation():
    with pytest.raises(ValueError, match="optimizer"):
        nfq.NFQConfig(optimizer="sgd")
    with pytest.raises(ValueError, match="gamma"):
        nfq.NFQConfig(gamma=1.0)
    with pytest.raises(ValueError, match="iterations"):
        nfq.NFQConfig(iterations=0)
    assert nfq.NFQConfig(hidden=("8", "4")).hidden == (8, 4)


@pytest.mark.parametrize("optimizer", ["adam", "rprop"])
def test_fitted_q_matches_value_iteration_on_a_chain(optimizer):
    gamma = 0.8
    cfg = nfq.NFQConfig(
        gamma=gamma,
        hidden=(16,),
        iterations=30,
        steps=150,
        batch_size=36,
        optimizer=optimizer,
        learning_rate=1e-2,
    )
    d = chain_transitions()
    keys = jax.random.split(jax.random.PRNGKey(0), 1)
    q0 = nfq.init_batch(keys, N_CHAIN, 3, cfg)
    fitted = jax.tree.map(lambda v: v[0], nfq.fit_q(cfg, q0, [d], keys))
    got = np.asarray(nfq.q_values(fitted, np.eye(N_CHAIN, dtype=np.float32)))
    want = exact_q(gamma)
    assert np.abs(got - want).max() < 0.05, np.round(got - want, 3)
    # the greedy action never walks off the left end
    assert np.asarray(nfq.greedy_action(fitted, np.eye(N_CHAIN, dtype=np.float32)))[0] != 0


def test_padding_rows_change_nothing_and_trials_are_independent():
    cfg = nfq.NFQConfig(gamma=0.9, hidden=(8,), iterations=3, steps=20, batch_size=16)
    d = chain_transitions()
    other = {k: v[::-1].copy() for k, v in d.items()}
    keys = jax.random.split(jax.random.PRNGKey(3), 2)
    q0 = nfq.init_batch(keys, N_CHAIN, 3, cfg)
    both = nfq.fit_q(cfg, q0, [d, other], keys)
    padded = nfq.fit_q(cfg, q0, [d, other], keys, capacity=100)
    first = jax.tree.map(lambda v: v[:1], q0)
    alone = nfq.fit_q(cfg, first, [d], keys[:1], capacity=100)
    for a, b, c in zip(jax.tree.leaves(both), jax.tree.leaves(padded), jax.tree.leaves(alone), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-6)
        np.testing.assert_allclose(np.asarray(a)[0], np.asarray(c)[0], atol=1e-6)
    with pytest.raises(ValueError, match="at least one transition"):
        nfq.fit_q(cfg, first, [{k: v[:0] for k, v in d.items()}], keys[:1])


def test_input_standardization_uses_only_real_rows():
    cfg = nfq.NFQConfig(iterations=1, steps=1, hidden=(4,))
    x = np.array([[1.0], [3.0]], np.float32)
    d = {
        "x": x,
        "x_next": x,
        "action": np.zeros(2, int),
        "reward": np.zeros(2),
        "terminal": np.zeros(2, bool),
    }
    keys = jax.random.split(jax.random.PRNGKey(0), 1)
    q = nfq.fit_q(cfg, nfq.init_batch(keys, 1, 3, cfg), [d], keys, capacity=50)
    np.testing.assert_allclose(np.asarray(q["mean"])[0], [2.0], atol=1e-6)
    np.testing.assert_allclose(np.asarray(q["std"])[0], [1.0], atol=1e-5)


def test_an_ensemble_fits_the_chain_and_acts_on_its_mean():
    cfg = nfq.NFQConfig(
        gamma=0.8, hidden=(16,), iterations=30, steps=150, batch_size=36, learning_rate=1e-2, ensemble=3
    )
    d = chain_transitions()
    keys = jax.random.split(jax.random.PRNGKey(1), 1)
    q0 = nfq.init_batch(keys, N_CHAIN, 3, cfg)
    assert q0["layers"]["l0"]["w"].shape == (1, 3, N_CHAIN, 16)
    fitted = jax.tree.map(lambda v: v[0], nfq.fit_q(cfg, q0, [d], keys))
    x = np.eye(N_CHAIN, dtype=np.float32)
    got = np.asarray(nfq.q_values(fitted, x))
    assert np.abs(got - exact_q(0.8)).max() < 0.05
    members = [
        np.asarray(nfq.q_values({**fitted, "layers": jax.tree.map(lambda v, i=i: v[i], fitted["layers"])}, x))
        for i in range(3)
    ]
    np.testing.assert_allclose(got, np.mean(members, 0), atol=1e-6)
    assert not np.allclose(members[0], members[1]), "members start and sample differently"
