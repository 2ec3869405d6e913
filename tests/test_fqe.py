"""Fitted Q evaluation: the value of fixed policies on a small chain against an exact float64 evaluation,
bootstrap intervals, padding, and settings."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mpen.rl import fqe, nfq

N = 6  # chain states 0..5; action 0 left, 1 stay, 2 right; leaving state 0 to the left fails (-1, absorbing)
GAMMA = 0.9


def chain_log(episodes: int, seed: int = 0) -> dict:
    """Episodes of uniformly random actions from uniformly random starts, at most 12 steps each."""
    rng = np.random.default_rng(seed)
    rows = []
    for _ in range(episodes):
        s = int(rng.integers(N))
        for t in range(12):
            a = int(rng.integers(3))
            nxt = s + a - 1
            fail = nxt < 0
            nxt = min(max(nxt, 0), N - 1)
            rows.append((s, a, -1.0 if fail else 0.0, fail, nxt, t == 0))
            if fail:
                break
            s = nxt
    s, a, r, term, s2, first = (np.array(v) for v in zip(*rows, strict=True))
    eye = np.eye(N, dtype=np.float32)
    return {
        "s": s,
        "s2": s2,
        "x": eye[s],
        "x_next": eye[s2],
        "action": a,
        "reward": r,
        "terminal": term,
        "first": first,
    }


def exact_value(policy: np.ndarray, starts: np.ndarray) -> float:
    """V^pi averaged over the given start states, by solving the linear system in float64."""
    p = np.zeros((N, N))
    r = np.zeros(N)
    for s in range(N):
        nxt = s + policy[s] - 1
        if nxt < 0:
            r[s] = -1.0
        else:
            p[s, min(nxt, N - 1)] = 1.0
    v = np.linalg.solve(np.eye(N) - GAMMA * p, r)
    return float(v[starts].mean())


def with_policy(log: dict, policy: np.ndarray) -> dict:
    item = {k: v for k, v in log.items() if k not in ("s", "s2")}
    return fqe.with_starts(item | {"next_action": policy[log["s2"]], "action_pi": policy[log["s"]]})


POLICIES = {
    "always left": np.zeros(N, int),
    "stay": np.ones(N, int),
    "right": np.full(N, 2),
    "fails only at 0": np.array([0, 2, 2, 0, 0, 0]),
}


def test_values_match_exact_policy_evaluation():
    log = chain_log(400)
    cfg = fqe.FQEConfig(gamma=GAMMA, hidden=(16,), iterations=40, steps=40, learning_rate=3e-3)
    res = fqe.evaluate(cfg, [with_policy(log, p) for p in POLICIES.values()], 3, seed=0)
    starts = log["s"][log["first"]]
    truth = [exact_value(p, starts) for p in POLICIES.values()]
    est = [r["value"] for r in res]
    np.testing.assert_allclose(est, truth, atol=0.05)
    assert truth[0] < truth[3] < truth[1]  # the check is not trivial: the policies differ in value


def test_bootstrap_interval_holds_the_point_estimate_and_is_reproducible():
    log = chain_log(200, seed=1)
    # 4 resamples of 15 x 15 steps (8 of 30 x 30 before): what is checked holds for any fits (the same seed
    # gives the same numbers, the bagged value lies in the interval, the networks give the reported values),
    # and the fits still spread (about -0.23 to -0.14), so the interval is not one point
    cfg = fqe.FQEConfig(gamma=GAMMA, hidden=(16,), iterations=15, steps=15, learning_rate=3e-3, bootstrap=4)
    items = [with_policy(log, POLICIES["fails only at 0"])]
    a, b = fqe.evaluate(cfg, items, 3, seed=3)[0], fqe.evaluate(cfg, items, 3, seed=3)[0]
    assert a == b
    assert a["replicates"] == 4
    assert a["ci_low"] <= a["ci_high"]
    assert a["ci_low"] - 0.05 <= a["value"] <= a["ci_high"] + 0.05
    # the same fits, with their networks, for diagnosis: the reported numbers are their clipped start values,
    # and fit 0's network gives its start value at the episodes' first rows
    values, outside, nets = fqe.fitted_networks(cfg, items[0], 3, seed=3)
    assert len(values) == len(outside) == len(nets) == 5
    assert np.clip(values, a["low"], a["high"]).mean() == pytest.approx(a["value"], abs=1e-6)
    assert float(np.clip(values[0], a["low"], a["high"])) == pytest.approx(a["fit_value"], abs=1e-6)
    x0, a0 = items[0]["x_start"], items[0]["start_action"]
    q0 = np.asarray(nfq.q_values(jax.tree.map(jnp.asarray, nets[0]), jnp.asarray(x0, jnp.float32)))
    assert q0[np.arange(len(a0)), a0].mean() == pytest.approx(values[0], abs=1e-4)


def test_padding_does_not_change_the_value():
    log = chain_log(150, seed=2)
    cfg = fqe.FQEConfig(gamma=GAMMA, hidden=(8,), iterations=5, steps=10)
    items = [with_policy(log, POLICIES["stay"])]
    plain = fqe.evaluate(cfg, items, 3, seed=0)[0]["value"]
    padded = fqe.evaluate(cfg, items, 3, seed=0, capacity=len(log["x"]) + 100)[0]["value"]
    assert padded == pytest.approx(plain, abs=1e-6)


def test_episode_weights_resample_whole_episodes():
    first = np.array([1, 0, 0, 1, 0, 1, 0, 0, 0], bool)
    w = fqe.episode_weights(first, 50, np.random.default_rng(0))
    assert w.shape == (51, 9)
    np.testing.assert_array_equal(w[0], 1)
    for row in w[1:]:
        assert len(set(row[:3])) == 1 and len(set(row[3:5])) == 1 and len(set(row[5:])) == 1
        assert row[0] + row[3] + row[5] == 3  # three episodes drawn


@pytest.mark.parametrize(
    "kw", [{"gamma": 1.0}, {"iterations": -1}, {"bootstrap": -1}, {"level": 1.0}, {"learning_rate": 0.0}]
)
def test_bad_settings_are_refused(kw):
    with pytest.raises(ValueError):
        fqe.FQEConfig(**kw)


def test_outside_share_is_zero_for_a_converged_fit_and_one_beyond_the_range():
    log = chain_log(300, seed=4)
    item = with_policy(log, POLICIES["fails only at 0"])
    cfg = fqe.FQEConfig(gamma=GAMMA, hidden=(16,), iterations=40, steps=40, learning_rate=3e-3)
    assert fqe.evaluate(cfg, [item], 3, seed=0)[0]["outside"] < 0.02
    # the measure itself on a net whose every output is moved: by 0.05 (inside the tolerance) and by 0.5
    data = {k: np.asarray(item[k], t) for k, t in fqe.FIELDS.items()}
    data |= {"range": np.asarray(fqe.value_range(item["reward"], item["terminal"], GAMMA), np.float32)}
    data["n"] = np.int32(len(item["x"]))
    q0 = nfq.init_q(jax.random.PRNGKey(0), N, 3, (8,))
    counts = np.ones(len(item["x_start"]), np.int32)
    last = f"l{len(q0['layers']) - 1}"
    lo, hi = (float(v) for v in data["range"])
    width = hi - lo
    for level, share in ((hi + 0.05 * width, 0.0), (lo - 0.05 * width, 0.0), ((lo + hi) / 2, 0.0),
                         (hi + 0.5 * width, 1.0), (lo - 0.5 * width, 1.0)):  # fmt: skip
        moved = {**q0["layers"][last], "b": q0["layers"][last]["b"] + level}
        got = float(fqe._outside(cfg, q0, data, counts, {**q0["layers"], last: moved}))
        assert got == pytest.approx(share, abs=1e-6), (level, got)
