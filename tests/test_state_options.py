"""Options for a state that holds outside its training range and for the network's first data (issue 12):
input clipping (the same in training windows, JAX recall, the agent, NumPy recall and policy files), input
noise, a grid on the leading principal axes, operator data (persistent random actions, a PD behaviour),
spread starts, and the named presets of `mpen reproduce`."""

from __future__ import annotations

import dataclasses
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from typer.testing import CliRunner

from mpen.cli import app
from mpen.data.transitions import Transitions
from mpen.data.windows import Normalizer
from mpen.deploy.controllers import TableController
from mpen.deploy.policy import Policy, RecallNet, load_policy, save_policy
from mpen.envs import cartpole
from mpen.envs.plant import CartPolePlant
from mpen.experiments import agent as ag
from mpen.experiments.config import (
    ExperimentConfig,
    condition_settings,
    for_condition,
    override,
    setting_keys,
)
from mpen.experiments.presets import PRESETS, apply_preset
from mpen.experiments.protocol import initial_rollouts, random_transitions
from mpen.models.checkpoint import MPENModel
from mpen.models.mpen import MPENConfig, init_params, windows_for
from mpen.models.recall import OnlineFilter, encode_windows
from mpen.models.training import TrainConfig, train_mpens
from mpen.rl.discretize import Discretizer, bin_index
from mpen.rl.table import TableConfig, fit_grid, grid_arrays

CLIP = MPENConfig(obs_dim=3, action_dim=3, past=2, future=3, input_clip=0.5)


def _far_data(n: int = 300) -> tuple[Transitions, Normalizer]:
    """Random data whose second half drifts far outside the first half's range (the normalizer's)."""
    (d,) = random_transitions([6], n)
    norm = Normalizer.fit(d.obs[: n // 2])
    obs = d.obs.copy()
    obs[n // 2 :] *= 8.0
    return dataclasses.replace(d, obs=obs), norm


def test_input_clip_is_the_same_in_every_recall(tmp_path):
    d, norm = _far_data()
    params = init_params(jax.random.PRNGKey(3), CLIP)
    w = windows_for(CLIP, d, norm, 3, future=0)
    assert np.abs(w.obs).max() <= 0.5 + 1e-7
    jax_states = encode_windows(params, w.obs, w.prev_action, w.valid)
    unclipped = windows_for(dataclasses.replace(CLIP, input_clip=0.0), d, norm, 3, future=0)
    free = encode_windows(params, unclipped.obs, unclipped.prev_action, unclipped.valid)
    assert not np.allclose(jax_states, free), "the clip matters on these data"

    model = MPENModel(CLIP, params, norm, [0, 1, 2])
    filt, net = OnlineFilter(model), RecallNet.from_model(model)
    table = np.zeros(8**CLIP.state_dim, np.int64)
    grid = Discretizer.from_ranges(-np.ones(CLIP.state_dim), np.ones(CLIP.state_dim), 8)
    policy = Policy(
        net, [0, 1, 2], ["x", "x_dot", "theta"], TableController(**grid_arrays(grid), table=table)
    )
    save_policy(tmp_path / "p", policy)
    loaded = load_policy(tmp_path / "p")
    assert loaded.net.input_clip == 0.5
    first = d.position == 0
    online, numpy_states, file_states = [], [], []
    for j in range(d.n):
        prev = None if first[j] else int(d.action[j - 1])
        if first[j]:
            for recall in (filt, policy, loaded):
                recall.reset()
        online.append(filt.update(d.obs[j], prev))
        policy.act(d.obs[j], prev)
        loaded.act(d.obs[j], prev)
        numpy_states.append(policy.state)
        file_states.append(loaded.state)
    np.testing.assert_allclose(np.array(online), jax_states, atol=1e-5)
    np.testing.assert_allclose(np.array(numpy_states), jax_states, atol=1e-5)
    np.testing.assert_array_equal(np.array(file_states), np.array(numpy_states))

    spec = ag.AgentSpec("partial", CLIP.past, True, input_clip=0.5)
    agent = {"mean": jnp.asarray(norm.mean), "std": jnp.asarray(norm.std), "mpen": params}
    batch = jax.tree.map(lambda a: jnp.asarray(a)[None], agent)
    obs, action = jnp.asarray(d.obs[None], jnp.float32), jnp.asarray(d.action[None])
    replayed = ag.replay_features(spec, batch, obs, action, jnp.asarray(first[None]))
    np.testing.assert_allclose(np.asarray(replayed[0]), jax_states, atol=1e-4)


def test_input_clip_and_noise_validation_and_defaults():
    for bad in (-1.0, float("inf"), True):
        with pytest.raises(ValueError, match="input_clip"):
            MPENConfig(obs_dim=3, action_dim=3, input_clip=bad)
        with pytest.raises(ValueError, match="input_noise"):
            TrainConfig(input_noise=bad)
    assert "input_clip" not in MPENConfig(obs_dim=3, action_dim=3).to_dict()
    assert CLIP.to_dict()["input_clip"] == 0.5
    assert "input_noise" not in TrainConfig().to_dict()
    assert MPENConfig.from_dict(CLIP.to_dict()) == CLIP


def test_input_noise_is_seeded_and_changes_the_training():
    (d,) = random_transitions([7], 400)
    w = windows_for(CLIP, d, Normalizer.fit(d.obs), 3)
    base = TrainConfig(max_epochs=2, batch_size=64)
    noisy = dataclasses.replace(base, input_noise=0.3)
    a, b = (train_mpens([w], CLIP, noisy, [1])[0] for _ in range(2))
    (c,) = train_mpens([w], CLIP, base, [1])
    leaves = [jax.tree.leaves(r.params) for r in (a, b, c)]
    assert all(np.array_equal(x, y) for x, y in zip(leaves[0], leaves[1], strict=True))
    assert not all(np.allclose(x, y) for x, y in zip(leaves[0], leaves[2], strict=True))


def test_training_capacity_padding_leaves_the_network_unchanged():
    """The closed loop pads every retraining to one size (one compiled program): same weights."""
    (d,) = random_transitions([8], 300)
    w = windows_for(CLIP, d, Normalizer.fit(d.obs), 3)
    tcfg = TrainConfig(max_epochs=2, batch_size=64)
    (plain,) = train_mpens([w], CLIP, tcfg, [2])
    (padded,) = train_mpens([w], CLIP, tcfg, [2], capacity=700)
    for x, y in zip(jax.tree.leaves(plain.params), jax.tree.leaves(padded.params), strict=True):
        np.testing.assert_allclose(x, y, atol=1e-6)


def test_grid_on_the_leading_principal_axes(tmp_path):
    rng = np.random.default_rng(0)
    x = rng.normal(size=(2000, 5)) @ rng.normal(size=(5, 5))
    full = Discretizer.fit(x, bins=6, rotate="pca")
    two = fit_grid(x, 6, TableConfig(components=2))
    assert two.dims == 2 and two.in_dims == 5 and two.rotation.shape == (5, 2) and two.n_states == 36
    np.testing.assert_allclose(two.rotation, full.rotation[:, :2])
    np.testing.assert_allclose(two.edges, full.edges[:2])
    z = (x - two.center) @ full.rotation[:, :2]
    hand = (z[:, 0:1] > two.edges[0]).sum(1) * 6 + (z[:, 1:2] > two.edges[1]).sum(1)
    np.testing.assert_array_equal(two.transform(x), hand)
    with pytest.raises(ValueError, match="components"):
        fit_grid(x, 6, TableConfig(components=6))
    with pytest.raises(ValueError, match="components"):
        TableConfig(components=-1)

    # a policy file carries the (D, K) projection: the same cells after a round trip
    cfg = MPENConfig(obs_dim=3, action_dim=3, past=2, future=3, state_dim=5)
    params = init_params(jax.random.PRNGKey(0), cfg)
    net = RecallNet.from_model(MPENModel(cfg, params, Normalizer.fit(x[:, :3])))
    table = rng.integers(0, 3, 36)
    policy = Policy(net, [0, 1, 2], ["a", "b", "c"], TableController(**grid_arrays(two), table=table))
    save_policy(tmp_path / "k", policy)
    loaded = load_policy(tmp_path / "k")
    states = rng.normal(size=(200, 5)) @ rng.normal(size=(5, 5))
    want = bin_index(states, two.edges, two.center, two.rotation)
    c = loaded.controller
    np.testing.assert_array_equal(bin_index(states, c.edges, c.center, c.rotation), want)
    assert [loaded.action_for_state(s) for s in states] == [int(table[i]) for i in want]


def _runs_of_held_actions(rec: dict, i: int = 0) -> float:
    """Share of steps inside an episode whose action differs from the step before."""
    a, term = rec["action"][i], rec["terminal"][i]
    inside = ~np.r_[True, term[:-1]]
    return float(np.mean(a[1:][inside[1:]] != a[:-1][inside[1:]]))


def test_persistent_random_actions_hold():
    """A new uniform draw with probability 1/p per step changes the action with probability (1/p)(2/3)."""
    for p in (1.0, 8.0):
        rec = initial_rollouts([3], 20_000, initial=protocol_initial("persistent", p))
        assert abs(_runs_of_held_actions(rec) - (2 / 3) / p) < 0.02
        assert set(np.unique(rec["action"])) == {0, 1, 2}
    random = initial_rollouts([3], 1_000)
    np.testing.assert_array_equal(random["action"], initial_rollouts([3], 1_000)["action"])


def protocol_initial(mode: str, persistence: float = 5.0, epsilon: float = 0.3):
    from mpen.experiments.protocol import InitialData

    return InitialData(mode, persistence, epsilon)


def test_behaviour_data_follow_the_pd_controller_on_the_observed_angle():
    rec = initial_rollouts([4], 3_000, initial=protocol_initial("behaviour", epsilon=0.0))
    angle, term, a = rec["obs"][0][:, 2], rec["terminal"][0], rec["action"][0]
    start = np.r_[True, term[:-1]]
    prev = np.where(start, angle, np.r_[angle[:1], angle[:-1]])
    u = 18.0 * angle + 3.0 * (angle - prev) / cartpole.DEFAULT_PARAMS.tau
    np.testing.assert_array_equal(a, np.where(u > 0, 2, 0))
    eps = initial_rollouts([4], 3_000, initial=protocol_initial("behaviour", epsilon=1.0))
    assert set(np.unique(eps["action"][0])) == {0, 1, 2}
    random_len = 3_000 / max(1, initial_rollouts([4], 3_000)["terminal"][0].sum())
    assert 3_000 / max(1, term.sum()) > 3 * random_len, "the controller balances far longer than chance"


def test_spread_starts_move_only_the_cart():
    keys = jax.random.split(jax.random.PRNGKey(0), 4000)
    plain = np.asarray(jax.vmap(CartPolePlant().reset)(keys))
    spread = np.asarray(jax.vmap(CartPolePlant(start_spread=1.5).reset)(keys))
    np.testing.assert_array_equal(spread[:, 1:], plain[:, 1:])
    assert np.abs(spread[:, 0]).max() <= 1.5 and np.abs(spread[:, 0]).max() > 1.4
    assert abs(spread[:, 0].std() - 1.5 / np.sqrt(3)) < 0.05
    assert np.abs(plain[:, 0]).max() <= 0.05
    with pytest.raises(ValueError, match="start_spread"):
        CartPolePlant(start_spread=2.4)
    spec = ag.AgentSpec("partial", 0, False, start_spread=1.5)
    assert spec.plant.start_spread == 1.5 and spec.eval_plant.start_spread == 0.0


def test_presets():
    base = ExperimentConfig()
    assert apply_preset(base, "paper") == dataclasses.replace(base, preset="paper") == base
    rec = apply_preset(base, "recommended")
    assert rec.preset == "recommended"
    assert (rec.nfq.gamma, rec.nfq.scaling, rec.nfq.ensemble, rec.nfq.pessimism) == (0.99, "whiten", 5, 1)
    assert rec.protocol.deploy == "trial" and rec.mpen.stack == 2 and rec.mpen.features == "state+obs"
    assert rec.mpen.network.hidden_dim == 24 and rec.mpen.training.max_epochs == 150
    assert rec.mpc.rounds == 8 and base.mpc.rounds == 0, "mpen-mpc's closed-loop rounds"
    assert (rec.protocol.prior, rec.axis) == ("random", "transitions_total"), "equal data, counted"
    assert (base.protocol.prior, base.axis) != ("random", "transitions_total"), "the paper's protocol"
    assert rec.mpen.retrain_every == 0 and rec.mpen.retrain_at == (), "the loop is the table's alone"
    keys = {k.rpartition(":")[2] for k in PRESETS["recommended"]}
    assert keys <= {k for k, _, _ in setting_keys(base)}, "every entry is a --set key"
    assert rec.mpen.network.observation_weight == 0.0, "the observation head is mpen-nfq's alone"
    assert for_condition(rec, "mpen-nfq").mpen.network.observation_weight == 0.1
    loop = for_condition(rec, "mpen").mpen
    assert (loop.retrain_every, loop.retrain_start) == (-2, 2000)
    assert loop.schedule(rec.protocol) == (2_000, 4_000, 8_000, 16_000, 32_000)
    assert dataclasses.replace(loop, retrain_every=0, retrain_start=2000) == rec.mpen
    assert for_condition(rec, "mpen-nfq").mpen.retrain_every == 0
    off = override(rec, "mpen.network.observation_weight", "0")  # --set after the preset: for every one
    assert for_condition(off, "mpen-nfq").mpen.network.observation_weight == 0.0
    assert override(rec, "nfq.gamma", "0.9").preset == "recommended"
    with pytest.raises(ValueError, match="unknown preset"):
        apply_preset(base, "best")
    with pytest.raises(ValueError, match="--preset"):
        override(base, "preset", "recommended")


def test_settings_for_one_condition():
    """``CONDITION:KEY=VALUE`` changes that condition's configuration only, is checked when given, and the
    later of ``KEY`` and ``CONDITION:KEY`` wins (so ``--set KEY`` replaces what a preset set for one)."""
    base = ExperimentConfig()
    cfg = override(base, "mpen-nfq:nfq.gamma", "0.5")
    cfg = override(cfg, "nfq.gamma", "0.9")  # later, for the whole run: replaces mpen-nfq's own
    assert cfg.condition_sets == () and for_condition(cfg, "mpen-nfq").nfq.gamma == 0.9
    cfg = override(cfg, "mpen-nfq:nfq.gamma", "0.95")  # later still: mpen-nfq's own again
    cfg = override(cfg, "full:table.gamma", "0.5")
    cfg = override(cfg, "full:table.gamma", "0.7")
    assert cfg.condition_sets == (("mpen-nfq", "nfq.gamma", "0.95"), ("full", "table.gamma", "0.7"))
    assert condition_settings(cfg, "full") == {"table.gamma": "0.7"} and condition_settings(cfg, "x") == {}
    nfq, full, other = (for_condition(cfg, c) for c in ("mpen-nfq", "full", "observed"))
    assert (nfq.nfq.gamma, nfq.table.gamma, nfq.condition_sets) == (0.95, base.table.gamma, ())
    assert (full.nfq.gamma, full.table.gamma) == (0.9, 0.7)
    assert other == dataclasses.replace(cfg, condition_sets=())
    assert "condition_sets" not in {k for k, _, _ in setting_keys(base)}
    for key, value, message in [
        ("fulll:table.gamma", "0.5", "unknown condition 'fulll'; choose from full"),
        ("full:table.gama", "0.5", "did you mean 'table.gamma'"),
        ("full:table.gamma", "high", "'table.gamma' expects a float"),
        ("full:trials", "3", "'trials' belongs to the whole run"),
        ("full:protocol.eval_cap", "10", "belongs to the whole run"),
        ("condition_sets", "full", "CONDITION:KEY=VALUE"),
    ]:
        with pytest.raises(ValueError, match=re.escape(message)):
            override(base, key, value)


def test_cli_refuses_an_unknown_preset(tmp_path):
    res = CliRunner().invoke(app, ["reproduce", "--preset", "best", "--out", str(tmp_path / "o")])
    assert res.exit_code == 2 and "unknown preset" in res.stderr
    assert not (tmp_path / "o").exists()
    res = CliRunner().invoke(app, ["config"])
    assert res.exit_code == 0 and "--preset recommended: nfq.gamma=0.99" in res.stdout
    assert res.stdout.splitlines()[-1].startswith("conditions: ") and "\npreset " not in res.stdout
    assert all(isinstance(v, str) for p in PRESETS.values() for v in p.values()), "--set strings only"


def test_the_table_planner_counts_the_cells_of_the_grid_it_fits():
    """An 8-D state at 8 bins is 16.8 million cells (refused), but its grid on the 2 leading principal axes
    (table.components) is 64 cells: planned."""
    from mpen.data.io import Columns, read_dataset
    from mpen.data.simulate import simulate_cartpole
    from mpen.pipeline import plan

    cfg = MPENConfig(obs_dim=3, action_dim=3, past=2, future=3, state_dim=8)
    df = simulate_cartpole(20, 0, epsilon=1.0, max_steps=60, seed=3)
    cols = Columns(["x", "x_dot", "theta"], ["action"], "reward", episode="episode", terminal="terminal")
    data = read_dataset(df, cols)
    model = MPENModel(cfg, init_params(jax.random.PRNGKey(1), cfg), Normalizer.fit(data.transitions.obs))
    model = dataclasses.replace(model, action_labels=list(data.action_labels))
    with pytest.raises(ValueError, match="16,777,216 table states"):
        plan(model, data, "fixed", TableConfig(bins=8))
    policy = plan(model, data, "fixed", TableConfig(bins=8, components=2, rotate="pca"))
    assert policy.n_states == 64
