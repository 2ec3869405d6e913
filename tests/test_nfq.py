"""Neural fitted Q iteration: settings, the fit against exact value iteration, padding and batching."""

from __future__ import annotations

import jax
import jax.numpy as jnp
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


def test_new_settings_are_validated():
    for bad in (
        {"scaling": "pca"},
        {"terminal_fraction": 1.5},
        {"pessimism": -1.0},
        {"pessimism": 1.0, "ensemble": 1},
    ):
        with pytest.raises(ValueError):
            nfq.NFQConfig(**bad)


def _line_data(offset: float, n: int = 40) -> dict:
    x = np.c_[np.linspace(-1, 1, n) + offset, 3 * np.linspace(-1, 1, n) + offset].astype(np.float32)
    return {
        "x": x,
        "x_next": x,
        "action": np.zeros(n, np.int32),
        "reward": np.zeros(n),
        "terminal": np.zeros(n, bool),
    }


@pytest.mark.parametrize("scaling", ["fixed", "whiten"])
def test_fixed_scalings_are_fitted_once_and_kept(scaling):
    cfg = nfq.NFQConfig(hidden=(4,), iterations=1, steps=1, scaling=scaling)
    keys = jax.random.split(jax.random.PRNGKey(0), 1)
    first = nfq.fit_q(cfg, nfq.init_batch(keys, 2, 3, cfg), [_line_data(0.0)], keys)
    np.testing.assert_allclose(np.asarray(first["mean"])[0], [0.0, 0.0], atol=1e-6)
    second = nfq.fit_q(cfg, first, [_line_data(5.0)], keys)  # other data: the scaling stays
    for k in ("mean", "std", *(["proj"] if scaling == "whiten" else [])):
        np.testing.assert_array_equal(np.asarray(second[k]), np.asarray(first[k]))
    refit = nfq.NFQConfig(hidden=(4,), iterations=1, steps=1, scaling="refit")
    moved = nfq.fit_q(
        refit,
        nfq.fit_q(refit, nfq.init_batch(keys, 2, 3, refit), [_line_data(0.0)], keys),
        [_line_data(5.0)],
        keys,
    )
    np.testing.assert_allclose(np.asarray(moved["mean"])[0], [5.0, 5.0], atol=1e-5)


def test_whitening_gives_identity_covariance():
    cfg = nfq.NFQConfig(hidden=(4,), iterations=1, steps=1, scaling="whiten")
    rng = np.random.default_rng(0)
    base = rng.normal(size=(500, 1))
    x = np.c_[base, base + 0.01 * rng.normal(size=(500, 1)), rng.normal(size=(500, 1))].astype(np.float32)
    d = {
        "x": x,
        "x_next": x,
        "action": np.zeros(500, np.int32),
        "reward": np.zeros(500),
        "terminal": np.zeros(500, bool),
    }
    keys = jax.random.split(jax.random.PRNGKey(0), 1)
    q = jax.tree.map(lambda v: v[0], nfq.fit_q(cfg, nfq.init_batch(keys, 3, 3, cfg), [d], keys))
    z = ((x - np.asarray(q["mean"])) / np.asarray(q["std"])) @ np.asarray(q["proj"])
    np.testing.assert_allclose(np.cov(z.T, bias=True), np.eye(3), atol=1e-2)  # float32; the 0.01-sd
    # difference of the two nearly equal inputs is now a unit-variance direction of its own


def test_pessimism_is_mean_less_k_sd_of_the_members():
    cfg = nfq.NFQConfig(hidden=(5,), ensemble=4, pessimism=1.5)
    q = jax.tree.map(lambda v: v[0], nfq.init_batch(jax.random.split(jax.random.PRNGKey(2), 1), 3, 3, cfg))
    q["layers"] = jax.tree.map(lambda v: v * 30.0, q["layers"])  # members that disagree visibly
    x = np.random.default_rng(1).normal(size=(9, 3)).astype(np.float32)
    members = np.stack(
        [
            np.asarray(nfq.q_values({**q, "layers": jax.tree.map(lambda v, i=i: v[i], q["layers"])}, x))
            for i in range(4)
        ]
    )
    want = members.mean(0) - 1.5 * members.std(0)
    np.testing.assert_allclose(np.asarray(nfq.q_values(q, x)), want, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize(
    "ensemble,pessimism,scaling", [(1, 0.0, "whiten"), (4, 1.0, "whiten"), (3, 0.0, "refit")]
)
def test_deployable_head_computes_the_same_q_in_numpy(ensemble, pessimism, scaling):
    from mpen.deploy.policy import head_outputs

    cfg = nfq.NFQConfig(hidden=(6, 5), ensemble=ensemble, pessimism=pessimism, scaling=scaling)
    q = jax.tree.map(lambda v: v[0], nfq.init_batch(jax.random.split(jax.random.PRNGKey(3), 1), 4, 3, cfg))
    q = {**q, "mean": jnp.arange(4.0), "std": jnp.full(4, 2.0)}
    if "proj" in q:
        q["proj"] = jax.random.normal(jax.random.PRNGKey(4), (4, 4))
    x = np.random.default_rng(2).normal(size=(11, 4))
    head = nfq.as_head(q)
    assert "proj" not in head and "scaled" not in head
    np.testing.assert_allclose(
        head_outputs(head, x), np.asarray(nfq.q_values(q, jnp.asarray(x, jnp.float32))), rtol=1e-4, atol=1e-5
    )
