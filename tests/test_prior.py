"""protocol.prior=random (issue 41): every condition begins with the same random-action transitions, in its
own features, counted in transitions_total, and results.json says which rows each condition got."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import TINY

from mpen.experiments import agent as ag
from mpen.experiments.conditions import check_settings, run_condition
from mpen.experiments.config import ExperimentConfig, override
from mpen.experiments.presets import apply_preset, quick
from mpen.experiments.protocol import (
    ProtocolConfig,
    grid_arrays,
    initial_rollouts,
    raw_agents,
    shared_prior,
    stack_agents,
    trial_keys,
)
from mpen.experiments.results import curve_label, figure_png, summary_rows
from mpen.rl.discretize import Discretizer

SEEDS = [3, 4]
N = 300


def own_exploration(spec: ag.AgentSpec, agents: list[dict], n: int) -> dict:
    """The reference: the agent itself exploring its own plant with random actions for ``n`` steps from the
    seeds' network-data keys (as the MPEN's random data are drawn)."""
    d = spec.stack * (spec.obs_dim + spec.n_actions) if spec.stack else spec.obs_dim  # the features' width
    table = {
        **grid_arrays(Discretizer.from_ranges(-np.ones(d), np.ones(d), 2)),
        "policy": np.zeros(2**d, np.int32),
    }
    stacked = stack_agents([a | table for a in agents])  # a policy to pass over: epsilon = 1
    keys = jnp.stack([trial_keys(s)["mpen_data"] for s in SEEDS])
    keys, start_keys = jax.vmap(jax.random.split, out_axes=1)(keys)
    state, buf = ag.start_batch(spec, stacked, start_keys)
    return jax.tree.map(np.asarray, ag.explore(spec, stacked, state, buf, keys, n, 1.0)[3])


@pytest.mark.parametrize(
    "spec",
    [
        ag.AgentSpec("full", 0, False),  # the true state, the run's distractors not seen
        ag.AgentSpec("partial", 0, False, distractors=2),  # observed-nfq's features, with distractors
        ag.AgentSpec("partial", 1, False, distractors=2, stack=2),  # stack-nfq's
    ],
    ids=["full", "partial+distractors", "stack"],
)
def test_shared_rows_are_what_the_agent_itself_would_record(spec):
    """The shared rows, read through an agent's own features, equal the records of that agent exploring
    its own plant (its view, its distractors) at random from the same keys: same plant steps, same
    features, and the last row's next features the ones after it."""
    agents = raw_agents(spec.obs_dim, len(SEEDS))
    if spec.stack:
        width = spec.stack * (spec.obs_dim + spec.n_actions)
        agents = [a | {"stack_mean": np.zeros(width), "stack_proj": np.eye(width)} for a in agents]
    prior = shared_prior(spec, agents, SEEDS, N, distractors=2)
    ref = own_exploration(spec, agents, N)
    for i, rec in enumerate(prior):
        for key in ("x", "action", "reward", "terminal", "state", "obs", "x_next"):
            np.testing.assert_array_equal(rec[key], ref[key][i], err_msg=key)
        np.testing.assert_array_equal(rec["first"], np.r_[True, ref["terminal"][i][:-1]])
        assert rec["terminal"].any()  # the rows span several episodes


def test_shared_rows_are_the_networks_training_rows():
    """The network conditions' first data (mpen.initial=random) are the same plant steps."""
    spec = ag.AgentSpec("full", 0, False)
    prior = shared_prior(spec, raw_agents(4, len(SEEDS)), SEEDS, N, distractors=1)
    net = initial_rollouts(SEEDS, N, "partial", 1)
    for i, rec in enumerate(prior):
        np.testing.assert_array_equal(rec["state"], net["state"][i])
        np.testing.assert_array_equal(rec["action"], net["action"][i])
        np.testing.assert_array_equal(rec["obs"], net["state"][i])  # the full view shows the state


def tiny(prior: str, **protocol) -> ExperimentConfig:
    cfg = dataclasses.replace(TINY, protocol=dataclasses.replace(TINY.protocol, prior=prior, **protocol))
    return dataclasses.replace(cfg, conditions=("full", "mpen"), trials=len(SEEDS))


def test_full_and_mpen_see_the_same_random_rows_and_count_them():
    """Under protocol.prior=random the table on the true state and the MPEN condition carry the same prior
    digest (the MPEN's from its network data, full's from its own records), the full table plans on those
    rows first (random_steps=0 allowed), and every curve point counts them; without, full has none."""
    cfg = override(tiny("random", random_steps=0), "mpen:protocol.random_steps", "200")  # mpen's table: none
    check_settings(cfg)
    full = run_condition("full", SEEDS, cfg)
    mpen = run_condition("mpen", SEEDS, cfg)
    n = TINY.mpen.transitions
    for f, m in zip(full, mpen, strict=True):
        assert f.extra["prior"] == m.extra["prior"] | {"planner": True}  # mpen.table_seed is off
        assert f.extra["prior"]["kind"] == "random" and f.extra["prior"]["transitions"] == n
        assert [p["transitions"] for p in f.curve] == [0, 200, 400, 600]
        assert all(p["transitions_total"] == p["transitions"] + n for p in f.curve + m.curve)
    assert full[0].extra["prior"]["digest"] != full[1].extra["prior"]["digest"]  # per seed its own rows
    plain = run_condition("full", SEEDS[:1], tiny("none"))[0]
    assert plain.extra["prior"] == {"kind": "none", "transitions": 0}
    assert all(p["transitions_total"] == p["transitions"] for p in plain.curve)
    assert plain.curve[0]["transitions"] == 200  # its first plan after the random steps
    doc = {
        "conditions": {
            k: {"trials": [r.to_dict() for r in v]} for k, v in (("full", full), ("plain", [plain]))
        }
    }
    rows = {r["condition"]: r["before_online"] for r in summary_rows(doc, cap=TINY.protocol.eval_cap)}
    assert rows == {"full": n, "plain": 0}  # the summary table says what came before the online protocol
    assert (
        curve_label("full", 2, n, "transitions") == "full (mean of 2; 600 transitions before the online ones)"
    )
    assert curve_label("full", 2, n, "transitions_total") == "full (mean of 2)"  # counted on that axis
    assert figure_png(doc, TINY.protocol.eval_cap, "transitions_total")[:4] == b"\x89PNG"


def test_prior_random_is_one_for_the_whole_run():
    """The rows must be the same for every condition: settings that change them are refused for one
    condition alone, non-random network data are refused, and the prior itself belongs to the whole run."""
    cfg = tiny("random")
    with pytest.raises(ValueError, match=r"mpen\.transitions is set for 'mpen' alone"):
        check_settings(override(cfg, "mpen:mpen.transitions", "500"))
    with pytest.raises(ValueError, match=r"mpen\.initial=random"):
        check_settings(override(cfg, "mpen.initial", "behaviour"))
    with pytest.raises(ValueError, match="whole run"):
        override(cfg, "full:protocol.prior", "none")
    with pytest.raises(ValueError, match=r"protocol\.prior"):
        ProtocolConfig(prior="logged")
    with pytest.raises(ValueError, match=r"random_steps=0"):
        check_settings(override(tiny("none"), "protocol.random_steps", "0"))


def test_the_efficient_preset_gives_every_condition_the_same_rows():
    cfg = apply_preset(ExperimentConfig(), "efficient")
    check_settings(cfg)
    assert cfg.protocol.prior == "random"
    ns = {cfg.for_condition(c).mpen.transitions for c in cfg.conditions}
    budgets = {cfg.for_condition(c).protocol.budget for c in cfg.conditions}
    assert ns == {2_000} and budgets == {48_000}  # 50,000 plant transitions in all for each


def test_the_efficient_quick_run_is_the_pipeline_beside_the_floor_and_the_raw_observation():
    """The README's main job (--preset efficient --quick): the same settings on fewer trials and data."""
    cfg = quick(apply_preset(ExperimentConfig(), "efficient"))
    check_settings(cfg)  # the raw observation's table plans first on the shared rows too
    assert cfg.conditions == ("mpen-lqr", "full-lqr", "observed") and cfg.trials == 3
    assert cfg.protocol.budget == 1_000 and cfg.protocol.prior == "random" and cfg.mpen.transitions == 2_000
    lqr = cfg.for_condition("mpen-lqr")
    assert lqr.mpen.retrain_every == -2 and lqr.mpen.network.observation_weight == 0.1
    assert quick(ExperimentConfig()).trials == 5  # the other presets keep the generic reduced run
