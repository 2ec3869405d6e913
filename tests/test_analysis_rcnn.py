"""Read-out R^2, reward error per horizon, recurrent control, and the protocol's refresh hook."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mpen.data.transitions import Transitions
from mpen.data.windows import Normalizer, make_windows
from mpen.experiments import agent as ag
from mpen.experiments.analysis import linear_r2, reward_error_per_horizon
from mpen.experiments.protocol import Hooks, Inputs, ProtocolConfig, raw_agents, run_online
from mpen.models import mpen as net
from mpen.models.rcnn import ControlConfig, greedy_action, policy_logits, predicted_return, train_policies
from mpen.rl.table import TableConfig
from mpen.stages import table as table_stage


def test_linear_r2_recovers_linear_and_rejects_unrelated():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(2000, 3))
    y = np.c_[x @ np.array([1.0, -2.0, 0.5]) + 0.3, rng.normal(size=2000)]
    r2 = linear_r2(x[:1000], y[:1000], x[1000:], y[1000:])
    assert r2[0] > 0.999
    assert abs(r2[1]) < 0.02


@pytest.fixture(scope="module")
def tiny():
    rng = np.random.default_rng(1)
    n = 120
    term = np.zeros(n, bool)
    term[[29, 69]] = True
    episode = np.r_[np.zeros(30), np.ones(40), np.full(50, 2)].astype(int)
    data = Transitions(rng.normal(size=(n, 2)), rng.integers(0, 3, n), -term.astype(float), term, episode)
    cfg = net.MPENConfig(obs_dim=2, action_dim=3, past=3, future=4, state_dim=3, reward_hidden=5)
    params = net.init_params(jax.random.PRNGKey(0), cfg)
    return data, cfg, params, make_windows(data, 3, 4, Normalizer.fit(data.obs), 3)


def test_reward_error_per_horizon_matches_numpy(tiny):
    _, _, params, w = tiny
    e = reward_error_per_horizon(params, w)
    one = jax.jit(net.predict)  # row by row, independent of the chunked batch path under test
    pred = np.stack(
        [
            np.asarray(one(params, w.obs[i], w.prev_action[i], w.valid[i], w.future_action[i]))
            for i in range(len(w))
        ]
    )
    n = w.mask.sum(0)
    np.testing.assert_allclose(e["mse"], ((pred - w.reward) ** 2 * w.mask).sum(0) / n, rtol=1e-5)
    np.testing.assert_allclose(e["mse_zero"], (w.reward**2 * w.mask).sum(0) / n, rtol=1e-6)
    assert np.all(e["mse_mean"] <= e["mse_zero"] + 1e-9)


def _numpy_return(params, pi, s0, horizon, gamma):
    p = jax.tree.map(lambda a: np.asarray(a, np.float64), params)
    q = jax.tree.map(lambda a: np.asarray(a, np.float64), pi)
    u = np.asarray(s0, np.float64)
    total = 0.0
    for k in range(horizon):
        h = np.tanh(u @ q["hid"]["w"] + q["hid"]["b"])
        logits = h @ q["out"]["w"] + q["out"]["b"]
        prob = np.exp(logits - logits.max())
        prob /= prob.sum()
        x = np.concatenate([u, prob])
        r = (
            np.tanh(x @ p["reward"]["hid"]["w"] + p["reward"]["hid"]["b"]) @ p["reward"]["out"]["w"]
            + p["reward"]["out"]["b"]
        )[0]
        total += gamma**k * r
        conn = p["present" if k == 0 else "future"]["out"]
        u = np.tanh(x @ conn["w"] + conn["b"])
    return total


def test_predicted_return_matches_numpy_loop(tiny):
    _, cfg, params, _ = tiny
    from mpen.models.rcnn import init_policy

    pi = init_policy(jax.random.PRNGKey(3), cfg.state_dim, 3, 6)
    pi = jax.tree.map(lambda a: a + 0.3 * jax.random.normal(jax.random.PRNGKey(4), a.shape), pi)
    s0 = jnp.array([0.2, -0.4, 0.1])
    ret, ent = predicted_return(params, pi, s0, 5, 0.9)
    assert float(ret) == pytest.approx(_numpy_return(params, pi, s0, 5, 0.9), rel=1e-5, abs=1e-6)
    assert 0.0 < float(ent) <= np.log(3) + 1e-6


def test_train_policies_raises_predicted_return(tiny):
    _, cfg, params, w = tiny
    states = np.asarray(jax.vmap(net.encode, in_axes=(None, 0, 0, 0))(params, w.obs, w.prev_action, w.valid))
    cc = ControlConfig(hidden=8, steps=150, batch_size=32, learning_rate=1e-2, entropy=0.0)
    stacked = jax.tree.map(lambda a: a[None], params)
    pis = train_policies(stacked, states[None], cc, [0], 3, cfg.future)
    pi = jax.tree.map(lambda a: a[0], pis)
    from mpen.models.rcnn import init_policy

    before = init_policy(jax.random.split(jax.random.PRNGKey(0 + 7_919))[0], cfg.state_dim, 3, 8)
    horizon = cfg.future + 1
    after_ret = jax.vmap(predicted_return, in_axes=(None, None, 0, None, None))(
        params, pi, states, horizon, 1.0
    )[0]
    before_ret = jax.vmap(predicted_return, in_axes=(None, None, 0, None, None))(
        params, before, states, horizon, 1.0
    )[0]
    assert float(after_ret.mean()) > float(before_ret.mean())
    a = greedy_action(params, pi, jnp.asarray(states[:7]))
    assert a.shape == (7,)
    np.testing.assert_array_equal(np.asarray(a), np.argmax(np.asarray(policy_logits(pi, states[:7])), -1))


def test_refresh_hook_gets_all_records_with_episode_starts():
    seen = {}

    def refresh(done, records):
        seen[done] = [dict(r) for r in records]
        out = []
        for r in records:
            out.append({**r, "x": np.zeros_like(r["x"]), "x_next": np.zeros_like(r["x_next"])})
        return raw_agents(4, len(records)), [None] * len(records), out

    spec = ag.AgentSpec("full", 0, False)
    pc = ProtocolConfig(budget=600, random_steps=200, replan_every=200, eval_runs=2, eval_cap=50)
    from mpen.envs.cartpole import TASK_RANGES
    from mpen.rl.discretize import Discretizer

    grid = Discretizer.from_ranges(*TASK_RANGES["full"], 8)

    def refresh_with_grid(done, records):
        agents, _, out = refresh(done, records)
        return agents, [grid] * len(records), out

    run_online(
        spec,
        raw_agents(4, 2),
        [0, 1],
        pc,
        table_stage.online(TableConfig()),
        Inputs(fixed_grids=[grid, grid]),
        Hooks(refresh=refresh_with_grid, refresh_at=(400,)),
    )
    assert list(seen) == [400]
    for rec in seen[400]:
        assert len(rec["x"]) == 400 == len(rec["first"])
        first = rec["first"].astype(bool)
        assert first[0]
        np.testing.assert_array_equal(first[1:], rec["terminal"][:-1])


def _numpy_return_on_set(params, pi, s0, horizon, gamma, action_set):
    """The same loop for continuous actions: the MPEN's input is the probability-weighted mean action."""
    p = jax.tree.map(lambda a: np.asarray(a, np.float64), params)
    q = jax.tree.map(lambda a: np.asarray(a, np.float64), pi)
    u, total = np.asarray(s0, np.float64), 0.0
    for k in range(horizon):
        logits = np.tanh(u @ q["hid"]["w"] + q["hid"]["b"]) @ q["out"]["w"] + q["out"]["b"]
        prob = np.exp(logits - logits.max())
        x = np.concatenate([u, (prob / prob.sum()) @ action_set])
        hid = np.tanh(x @ p["reward"]["hid"]["w"] + p["reward"]["hid"]["b"])
        total += gamma**k * (hid @ p["reward"]["out"]["w"] + p["reward"]["out"]["b"])[0]
        conn = p["present" if k == 0 else "future"]["out"]
        u = np.tanh(x @ conn["w"] + conn["b"])
    return total


def test_recurrent_control_on_an_action_set_feeds_the_mean_action_and_learns():
    """Continuous actions planned on a set: the predicted return against a float64 loop, and training that
    ends on the action the model rewards most (a reward that grows with the first action column)."""
    from mpen.models.rcnn import init_policy

    cfg = net.MPENConfig(obs_dim=2, action_dim=2, past=3, future=4, state_dim=3, reward_hidden=5)
    params = net.init_params(jax.random.PRNGKey(0), cfg)
    aset = np.array([[-1.0, 0.0], [0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    pi = init_policy(jax.random.PRNGKey(3), cfg.state_dim, 4, 6)
    pi = jax.tree.map(lambda a: a + 0.3 * jax.random.normal(jax.random.PRNGKey(4), a.shape), pi)
    s0 = jnp.array([0.2, -0.4, 0.1])
    ret, _ = predicted_return(params, pi, s0, 5, 0.9, jnp.asarray(aset, jnp.float32))
    assert float(ret) == pytest.approx(_numpy_return_on_set(params, pi, s0, 5, 0.9, aset), rel=1e-5, abs=1e-6)
    # a reward output that reads the first action column only: r = 2 a_0 (times tanh's slope)
    reward = {
        "hid": {"w": np.zeros((5, 5)), "b": np.zeros(5)},
        "out": {"w": np.zeros((5, 1)), "b": np.zeros(1)},
    }
    reward["hid"]["w"][3, 0], reward["out"]["w"][0, 0] = 1.0, 2.0
    params = {**params, "reward": jax.tree.map(jnp.asarray, reward)}
    states = np.asarray(jax.random.normal(jax.random.PRNGKey(5), (64, 3)))
    cc = ControlConfig(hidden=8, steps=200, batch_size=32, learning_rate=1e-2, entropy=0.0)
    pis = train_policies(
        jax.tree.map(lambda a: a[None], params), states[None], cc, [0], 4, cfg.future, None, aset
    )
    chosen = greedy_action(params, jax.tree.map(lambda a: a[0], pis), jnp.asarray(states))
    assert np.all(np.asarray(chosen) == 2)  # (1, 0): the largest first column
    with pytest.raises(ValueError, match="action_set has 4 actions for n_actions 3"):
        train_policies(
            jax.tree.map(lambda a: a[None], params), states[None], cc, [0], 3, cfg.future, None, aset
        )


def test_ensemble_return_acts_on_the_lead_and_scores_every_member():
    """Through two networks: one copy of a network is predicted_return itself; two different ones are the
    per-step mean less k standard deviations of their rewards under the lead's actions (a float64 loop)."""
    from mpen.models.rcnn import ensemble_return, init_policy

    cfg = net.MPENConfig(obs_dim=2, action_dim=2, past=3, future=4, state_dim=3, reward_hidden=5)
    a, b = (net.init_params(jax.random.PRNGKey(k), cfg) for k in (0, 1))
    aset = jnp.asarray([[-1.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    pi = init_policy(jax.random.PRNGKey(3), cfg.state_dim, 3, 6)
    pi = jax.tree.map(lambda x: x + 0.3 * jax.random.normal(jax.random.PRNGKey(4), x.shape), pi)
    s_a, s_b = jnp.array([0.2, -0.4, 0.1]), jnp.array([-0.3, 0.5, 0.0])
    same = jax.tree.map(lambda x, y: jnp.stack([x, y]), a, a)
    one, _ = predicted_return(a, pi, s_a, 5, 0.9, aset)
    both, _ = ensemble_return(same, pi, jnp.stack([s_a, s_a]), 1, 5, 0.9, aset, 2.0)
    assert float(both) == pytest.approx(float(one), rel=1e-6)

    pair = jax.tree.map(lambda x, y: jnp.stack([x, y]), a, b)
    got, _ = ensemble_return(pair, pi, jnp.stack([s_a, s_b]), 1, 5, 0.9, aset, 1.5)
    f64 = [jax.tree.map(lambda x: np.asarray(x, np.float64), m) for m in (a, b)]
    q = jax.tree.map(lambda x: np.asarray(x, np.float64), pi)
    us = [np.asarray(s_a, np.float64), np.asarray(s_b, np.float64)]
    total = 0.0
    for k in range(5):
        lead = us[1]
        logits = np.tanh(lead @ q["hid"]["w"] + q["hid"]["b"]) @ q["out"]["w"] + q["out"]["b"]
        prob = np.exp(logits - logits.max())
        act = (prob / prob.sum()) @ np.asarray(aset, np.float64)
        rs, nxt = [], []
        for m, u in zip(f64, us, strict=True):
            x = np.concatenate([u, act])
            rs.append(
                (np.tanh(x @ m["reward"]["hid"]["w"] + m["reward"]["hid"]["b"]) @ m["reward"]["out"]["w"])[0]
            )
            rs[-1] += m["reward"]["out"]["b"][0]
            conn = m["present" if k == 0 else "future"]["out"]
            nxt.append(np.tanh(x @ conn["w"] + conn["b"]))
        total += 0.9**k * (np.mean(rs) - 1.5 * np.std(rs))
        us = nxt
    assert float(got) == pytest.approx(total, rel=1e-5, abs=1e-6)
