"""Tests for the online protocol: curve bookkeeping, solved_at, determinism, greedy evaluation against a
NumPy simulation, exploration records and random transitions."""

from __future__ import annotations

import dataclasses
import itertools
import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import load_script

from mpen.envs import cartpole
from mpen.experiments import agent as ag
from mpen.experiments.protocol import (
    Hooks,
    Inputs,
    ProtocolConfig,
    episode_ages,
    planning_rows,
    random_transitions,
    raw_agents,
    run_online,
    stack_agents,
)
from mpen.rl.discretize import Discretizer
from mpen.rl.table import TableConfig, grid_arrays
from mpen.stages import nfq as nfq_stage
from mpen.stages import table as table_stage

FULL = ag.AgentSpec("full", 0, False)
PC = ProtocolConfig(budget=500, random_steps=200, replan_every=200, eval_runs=3, eval_cap=500)
TABLE = table_stage.online(TableConfig())  # the paper's stage with its defaults
SEEDS = [0, 1]


def curve_key(results):
    return [r.to_dict() for r in results]


@pytest.fixture(scope="module")
def online():
    return run_online(FULL, raw_agents(4, 2), SEEDS, PC, TABLE)


@pytest.mark.slow
def test_curve_lengths_and_transition_counts(online):
    assert [r.seed for r in online] == SEEDS
    for r in online:
        # a point after the random phase, after every re-plan, and a last one at the budget
        assert [p["transitions"] for p in r.curve] == [200, 400, 500]
        for p in r.curve:
            assert set(p) >= {
                "transitions",
                "balanced_mean",
                "balanced_min",
                "balanced_median",
                "solved_runs",
            }
            assert 0 <= p["balanced_min"] <= p["balanced_median"] <= PC.eval_cap
            assert p["balanced_min"] <= p["balanced_mean"] <= PC.eval_cap
            assert isinstance(p["balanced_min"], int)
            assert p["solved_runs"] in (0.0, 1 / 3, 2 / 3, 1.0)
        d = r.to_dict()
        assert set(d) >= {"seed", "curve", "solved_at"}


def _check_solved_at(results, cap):
    for r in results:
        first = next((p["transitions"] for p in r.curve if p["balanced_min"] >= cap), None)
        assert r.solved_at == first
        for p in r.curve:
            assert (p["solved_runs"] == 1.0) == (p["balanced_min"] >= cap)


def test_solved_at_semantics(online):
    _check_solved_at(online, PC.eval_cap)


def test_solved_at_with_a_reachable_cap(online):
    """Evaluation never feeds back into exploration, so a lower cap only clips the balanced steps. With the
    cap at the best minimum trial 0 reached, solved_at is the first point whose every run reached it."""
    cap = max(p["balanced_min"] for p in online[0].curve)
    pc = ProtocolConfig(budget=500, random_steps=200, replan_every=200, eval_runs=3, eval_cap=cap)
    res = run_online(FULL, raw_agents(4, 2), SEEDS, pc, TABLE)
    _check_solved_at(res, cap)
    assert res[0].solved_at is not None
    for r, ref in zip(res, online, strict=True):
        assert [p["balanced_min"] for p in r.curve] == [min(p["balanced_min"], cap) for p in ref.curve]
        assert [p["transitions"] for p in r.curve] == [p["transitions"] for p in ref.curve]
        for p, q in zip(r.curve, ref.curve, strict=True):
            assert p["balanced_mean"] <= q["balanced_mean"]
            assert (p["solved_runs"] == 1.0) == (q["balanced_min"] >= cap)


def test_same_seeds_identical_results(online):
    again = run_online(FULL, raw_agents(4, 2), SEEDS, PC, TABLE)
    assert curve_key(again) == curve_key(online)


def test_evaluation_beside_learning_equals_evaluation_at_each_point(online, monkeypatch):
    """The curve points' evaluations run in a thread of their own beside the learning that follows them;
    run at their points instead (OVERLAP_EVALUATION off), every record is the same, keys in the same order,
    and progress reports every point once, in order."""
    from mpen.experiments import protocol

    seen = []

    def progress(done, summary):
        seen.append(done)

    monkeypatch.setattr(protocol, "OVERLAP_EVALUATION", False)
    serial = run_online(FULL, raw_agents(4, 2), SEEDS, PC, TABLE, hooks=Hooks(progress=progress))
    assert [json.dumps(r.to_dict()) for r in serial] == [json.dumps(r.to_dict()) for r in online]
    assert seen == [200, 400, 500]
    monkeypatch.setattr(protocol, "OVERLAP_EVALUATION", True)
    seen.clear()
    overlapped = run_online(FULL, raw_agents(4, 2), SEEDS, PC, TABLE, hooks=Hooks(progress=progress))
    assert [json.dumps(r.to_dict()) for r in overlapped] == [json.dumps(r.to_dict()) for r in online]
    assert seen == [200, 400, 500]


def test_other_seeds_other_results(online):
    other = run_online(FULL, raw_agents(4, 2), [5, 6], PC, TABLE)
    assert [r.curve for r in other] != [r.curve for r in online]


def test_vote_acts_on_the_majority_of_the_last_plans(monkeypatch, online):
    """protocol.vote=3: every evaluated (and explored) policy is the majority of the last three plans, ties to
    the newest; vote=1 is the protocol as before."""
    from mpen.rl.table import majority_policy
    from mpen.stages import table as table_stage

    planned, acted = [], []
    plan = table_stage.plan_table

    def spying_plan(*args, **kwargs):
        out = plan(*args, **kwargs)
        planned.append(np.asarray(out[1].policy))
        return out

    evaluate = ag.evaluate

    def spying_evaluate(spec, agents, *args):
        acted.append(np.asarray(agents["policy"]))
        return evaluate(spec, agents, *args)

    monkeypatch.setattr(table_stage, "plan_table", spying_plan)
    monkeypatch.setattr(ag, "evaluate", spying_evaluate)
    voted = run_online(FULL, raw_agents(4, 2), SEEDS, PC, table_stage.online(TableConfig(), vote=3))
    per_trial = [planned[i::2] for i in range(2)]  # the protocol plans trial 0, then trial 1, per point
    assert len(acted) == len(per_trial[0]) == len(voted[0].curve) >= 3
    for point, policies in enumerate(acted):
        for i in range(2):
            want = majority_policy(per_trial[i][max(0, point - 2) : point + 1], cartpole.N_ACTIONS)
            assert np.array_equal(policies[i], want)
    newest = [[per_trial[i][p] for i in range(2)] for p in range(len(acted))]
    differs = [not np.array_equal(a[i], n[i]) for a, n in zip(acted, newest, strict=True) for i in range(2)]
    assert any(differs), "the vote never changed the newest plan"
    assert curve_key(voted)[0]["curve"][:1] == curve_key(online)[0]["curve"][:1]  # the first plan alone
    monkeypatch.undo()
    assert curve_key(run_online(FULL, raw_agents(4, 2), SEEDS, PC, TABLE)) == curve_key(online)


@pytest.mark.slow
def test_trial_independent_of_other_trials(online):
    alone = run_online(FULL, raw_agents(4, 1), [1], PC, TABLE)
    assert curve_key(alone) == curve_key(online[1:])


# --------------------------------------------------------------------------------------------------------
# greedy evaluation against a NumPy simulation


def angle_agent(policy_for_sign: tuple[int, int]) -> dict:
    """A table agent whose grid splits only the pole angle at 0 (the other edges are out of reach)."""
    edges = np.full((4, 1), 1e6)
    edges[2, 0] = 0.0
    policy = np.zeros(16, np.int32)
    for i in range(16):
        policy[i] = policy_for_sign[(i >> 1) & 1]  # bit of dimension 2 (C order, 2 bins per dim)
    return {
        "mean": np.zeros(4),
        "std": np.ones(4),
        "mpen": {},
        **grid_arrays(Discretizer(edges)),
        "policy": policy,
    }


def numpy_balanced(policy_for_sign, start, cap):
    s = np.asarray(start, np.float64)
    for n in range(cap):
        s, _, term = cartpole.step_numpy(s, policy_for_sign[int(s[2] > 0)])
        if term:
            return n
    return cap


def test_evaluate_matches_numpy_simulation():
    policies = [(0, 2), (2, 0), (1, 1)]  # push toward the fall, push away from it, never push
    agents = stack_agents([angle_agent(p) for p in policies])
    runs, cap = 12, 50
    keys = jax.random.split(jax.random.PRNGKey(11), len(policies) * runs).reshape(len(policies), runs, 2)
    steps = np.asarray(ag.evaluate(FULL, agents, keys, cap))
    assert steps.shape == (3, runs)
    want = np.array(
        [
            [numpy_balanced(p, cartpole.reset(keys[i, j]), cap) for j in range(runs)]
            for i, p in enumerate(policies)
        ]
    )
    np.testing.assert_array_equal(steps, want)
    # the test is informative: some runs reach the cap, some fail before; pushing away fails soonest
    assert (steps == cap).any() and (steps < cap).any()
    assert steps[1].max() < min(steps[0].mean(), steps[2].mean())


def pd_agent(gains: tuple[float, float]) -> dict:
    """A table agent that pushes right when g0 angle + g1 angular velocity > 0 (the grid's one used
    direction is that combination, through the rotation)."""
    agent = angle_agent((0, 2))
    rotation = np.eye(4)
    rotation[:, 2] = [0.0, 0.0, gains[0], gains[1]]
    agent["rotation"] = rotation
    return agent


def numpy_pd_balanced(gains, start, cap):
    s = np.asarray(start, np.float64)
    for n in range(cap):
        s, _, term = cartpole.step_numpy(s, 2 if gains[0] * s[2] + gains[1] * s[3] > 0 else 0)
        if term:
            return n
    return cap


def test_evaluate_drops_finished_trials_and_equals_the_joint_program(monkeypatch):
    """Finished runs leave the batch between segments (trials, and runs within a trial); the steps stay those
    of the one-program evaluation and of a NumPy simulation."""
    agents = stack_agents(
        [
            angle_agent((2, 0)),
            pd_agent((18.0, 3.0)),
            angle_agent((1, 1)),
            angle_agent((0, 2)),
            pd_agent((18.0, 0.5)),
        ]
    )
    runs, cap = 4, 4_000
    keys = jax.random.split(jax.random.PRNGKey(4), 5 * runs).reshape(5, runs, 2)
    sizes = []
    until = ag._eval_until

    def spy(spec, agent, state, *rest):
        sizes.append(tuple(jax.tree.leaves(state)[0].shape[:2]))
        return until(spec, agent, state, *rest)

    monkeypatch.setattr(ag, "_eval_until", spy)
    steps = ag.evaluate(FULL, agents, keys, cap)
    monkeypatch.undo()
    joint = np.asarray(ag.evaluate_joint(FULL, agents, keys, cap))
    # bit for bit to the cap under XLA's own code generation; under the suite's faster one (scripts/test:
    # the older loop emitters) programs of other batch shapes may round differently, and the chaotic pole
    # then parts some thousands of steps in: there equal up to the end of the third segment (3,584 steps,
    # two segment boundaries and a shrunken batch)
    upto = 3_584 if "use_fusion_emitters=false" in os.environ.get("XLA_FLAGS", "") else cap
    np.testing.assert_array_equal(np.minimum(steps, upto), np.minimum(joint, upto))
    short = 300  # float32 and float64 trajectories part after several hundred steps (the pole is chaotic)
    for i, gains in {1: (18.0, 3.0), 4: (18.0, 0.5)}.items():
        want = [numpy_pd_balanced(gains, cartpole.reset(keys[i, j]), short) for j in range(runs)]
        np.testing.assert_array_equal(np.minimum(steps[i], short), want)
    # informative: the batch shrank in trials and in runs while some runs balanced past the first segment
    assert sizes[0] == (5, runs) and min(t for t, _ in sizes) < 5 and min(k for _, k in sizes) < runs, sizes
    assert steps.max() > ag.EVAL_FIRST_SEGMENT and steps[[0, 2, 3]].max() < ag.EVAL_FIRST_SEGMENT


def test_evaluate_fresh_starts_follow_keys():
    agents = stack_agents([angle_agent((0, 2))])
    keys = jax.random.split(jax.random.PRNGKey(2), 12).reshape(1, 12, 2)
    a = np.asarray(ag.evaluate(FULL, agents, keys, 40))
    b = np.asarray(ag.evaluate(FULL, agents, keys, 40))
    np.testing.assert_array_equal(a, b)
    assert len(np.unique(a)) > 1


# --------------------------------------------------------------------------------------------------------
# exploration records


@pytest.fixture(scope="module")
def explored():
    """Five chunks of 200 epsilon=1 steps for two trials, with the agent shapes run_online uses."""
    grid = Discretizer.from_ranges(-np.ones(4), np.ones(4), 8)
    agent = {"mean": np.zeros(4), "std": np.ones(4), "mpen": {}, **grid_arrays(grid)}
    agents = stack_agents([{**agent, "policy": np.zeros(grid.n_states, np.int32)}] * 2)
    keys = jax.random.split(jax.random.PRNGKey(7), 2)
    keys, start_keys = jax.vmap(jax.random.split, out_axes=1)(keys)
    state, buf = ag.start_batch(FULL, agents, start_keys)
    recs = []
    for _ in range(5):
        state, buf, keys, rec = ag.explore(FULL, agents, state, buf, keys, 200, 1.0)
        recs.append(jax.tree.map(np.asarray, rec))
    greedy = ag.explore(FULL, agents, state, buf, keys, 200, 0.0)[3]
    return jax.tree.map(lambda *xs: np.concatenate(xs, axis=1), *recs), jax.tree.map(np.asarray, greedy)


def test_explore_epsilon_one_is_uniform(explored):
    rec, _ = explored
    actions = rec["action"].ravel()
    assert len(actions) == 2000
    counts = np.bincount(actions, minlength=3)
    assert counts.sum() == 2000 and len(counts) == 3
    # 2000 uniform draws: each count is 667 +- 21 (one sd); the greedy policy would always give 0
    assert np.all(np.abs(counts - 2000 / 3) < 110), counts
    # epsilon = 0 follows the (all-zero) greedy policy
    _, greedy = explored
    assert np.all(greedy["action"] == 0)


def test_explore_terminal_exactly_where_the_simulator_fails(explored):
    rec, _ = explored
    for i in range(2):
        states, actions, term = rec["state"][i], rec["action"][i], rec["terminal"][i]
        n = len(actions)
        assert 20 < term.sum() < 300
        for t in range(n):
            nxt, r, failed = cartpole.step_numpy(states[t], int(actions[t]))
            assert bool(term[t]) == failed, t
            assert rec["reward"][i][t] == r
            if t + 1 < n:
                if failed:  # a fresh start follows a failure
                    assert np.all(np.abs(states[t + 1]) <= cartpole.DEFAULT_PARAMS.reset_bound)
                else:  # the state carries on, also across chunk boundaries
                    np.testing.assert_allclose(states[t + 1], nxt, rtol=1e-5, atol=1e-5)
        # raw features and observations of the full view are the state itself
        np.testing.assert_allclose(rec["x"][i], states, atol=1e-6)
        np.testing.assert_array_equal(rec["obs"][i], states)


def test_random_transitions_episodes_end_at_failures():
    (d,) = random_transitions([3], 400, view="full")
    assert d.n == 400 and d.obs_dim == 4 and not d.continuous_actions
    ends = np.r_[d.episode_starts[1:], d.n] - 1
    # every episode but possibly the last ends with a failure, and only failures end episodes
    np.testing.assert_array_equal(np.flatnonzero(d.terminal), ends[: int(d.terminal.sum())])
    assert np.all(d.terminal[ends[:-1]])
    assert d.terminal.sum() >= 5
    np.testing.assert_array_equal(d.reward, np.where(d.terminal, -1.0, 0.0))
    assert set(np.unique(d.action)) == {0, 1, 2}
    for t in range(d.n):
        nxt, _, failed = cartpole.step_numpy(d.obs[t], int(d.action[t]))
        assert failed == d.terminal[t]
        if t + 1 < d.n and not failed:
            assert d.episode[t + 1] == d.episode[t]
            np.testing.assert_allclose(d.obs[t + 1], nxt, rtol=1e-5, atol=1e-5)
    # first rows of episodes are fresh starts
    assert np.all(np.abs(d.obs[d.episode_starts]) <= cartpole.DEFAULT_PARAMS.reset_bound)


def test_random_transitions_partial_view_and_seeds():
    a, b = random_transitions([3, 4], 100, view="partial")
    a2, _ = random_transitions([3, 4], 100, view="partial")
    assert a.obs_dim == 3
    np.testing.assert_array_equal(a.obs, a2.obs)
    np.testing.assert_array_equal(a.action, a2.action)
    assert not np.array_equal(a.action, b.action)


# --------------------------------------------------------------------------------------------------------
# protocol settings that cannot work


def _raise_after(n):
    calls = []

    def progress(done):
        calls.append(done)
        if len(calls) > n:
            raise RuntimeError(f"protocol makes no progress: points at {calls}")

    return progress


@pytest.mark.filterwarnings("ignore::RuntimeWarning")
@pytest.mark.parametrize(
    "bad",
    [{"replan_every": 0}, {"eval_runs": 0}, {"random_steps": -1}, {"explore_cap": -1}, {"q_snapshots": 0}],
    ids=lambda d: next(iter(d)),
)
def test_invalid_protocol_settings_rejected_upfront(bad):
    with pytest.raises(ValueError, match="|".join(bad)):
        ProtocolConfig(
            **{**dict(budget=400, random_steps=200, replan_every=200, eval_runs=3, eval_cap=50), **bad}
        )


def test_explore_zero_steps_records_are_aligned():
    agents = stack_agents([angle_agent((0, 2))])
    state, buf = ag.start_batch(FULL, agents, jax.random.split(jax.random.PRNGKey(0), 1))
    rec = ag.explore(FULL, agents, state, buf, jax.random.split(jax.random.PRNGKey(1), 1), 0, 1.0)[3]
    assert rec["x_next"].shape == rec["x"].shape


def _block_ends(rec):
    return np.asarray(rec["terminal"]) | np.asarray(rec["truncated"])


def test_explore_cap_cuts_episodes_and_carries_their_age_across_blocks():
    cap = 25
    agents = stack_agents([angle_agent((0, 2))] * 2)  # balances for a while: episodes outlive the cap
    keys = jax.random.split(jax.random.PRNGKey(3), 2)
    keys, start_keys = jax.vmap(jax.random.split, out_axes=1)(keys)
    state, buf = ag.start_batch(FULL, agents, start_keys)
    zero = jnp.zeros(2, jnp.int32)
    whole = jax.tree.map(np.asarray, ag.explore(FULL, agents, state, buf, keys, 120, 0.1, cap, zero)[3])
    # the same steps in two blocks, the episodes' age carried as run_online carries it
    s1, b1, k1, r1 = ag.explore(FULL, agents, state, buf, keys, 70, 0.1, cap, zero)
    r1 = jax.tree.map(np.asarray, r1)
    age = episode_ages(np.zeros(2, np.int32), _block_ends(r1))
    r2 = jax.tree.map(np.asarray, ag.explore(FULL, agents, s1, b1, k1, 50, 0.1, cap, jnp.asarray(age))[3])
    for k in whole:
        np.testing.assert_array_equal(whole[k], np.concatenate([r1[k], r2[k]], axis=1), err_msg=k)
    for i in range(2):
        states, actions, term, cut = (whole[k][i] for k in ("state", "action", "terminal", "truncated"))
        assert cut.sum() >= 2 and not np.any(cut & term)
        length = 0
        for t in range(len(actions)):
            length += 1
            nxt, _, failed = cartpole.step_numpy(states[t], int(actions[t]))
            assert bool(term[t]) == failed
            assert bool(cut[t]) == (not failed and length == cap), t  # cut exactly when it ran cap steps
            if term[t] or cut[t]:
                length = 0
                if t + 1 < len(actions):  # a fresh start follows
                    assert np.all(np.abs(states[t + 1]) <= cartpole.DEFAULT_PARAMS.reset_bound)
            elif t + 1 < len(actions):
                np.testing.assert_allclose(states[t + 1], nxt, rtol=1e-5, atol=1e-5)
    # without a cap: the same first steps up to the first cut, no "truncated" records
    plain = jax.tree.map(np.asarray, ag.explore(FULL, agents, state, buf, keys, 120, 0.1)[3])
    assert "truncated" not in plain
    first_cut = int(np.flatnonzero(whole["truncated"][0])[0])
    np.testing.assert_array_equal(plain["state"][0, : first_cut + 1], whole["state"][0, : first_cut + 1])


def test_episode_ages_count_the_steps_since_the_last_end():
    ends = np.array([[0, 0, 0, 0], [0, 1, 0, 0], [0, 0, 0, 1]], bool)
    np.testing.assert_array_equal(episode_ages(np.array([5, 5, 5]), ends), [9, 2, 0])


@pytest.mark.slow
def test_run_online_with_explore_cap_plans_without_the_cut_rows():
    from mpen.rl.nfq import NFQConfig

    cfg = NFQConfig(gamma=0.95, hidden=(8,), iterations=2, steps=10, scaling="whiten")
    protocol = dataclasses.replace(Q_PC, explore_cap=40)
    res, records = _records_at_end(protocol, cfg)
    _, default_records = _records_at_end(Q_PC, cfg)
    assert all("truncated" not in r for r in default_records)
    for r, rec in zip(res, records, strict=True):
        ends = _block_ends(rec)
        first = np.asarray(rec["first"], bool)
        np.testing.assert_array_equal(first, np.r_[True, ends[:-1]])  # a cut starts a new episode
        starts = np.r_[np.flatnonzero(first), len(first)]
        assert np.diff(starts).max() <= 40 and rec["truncated"].sum() >= 1
        kept = planning_rows(rec)
        assert len(kept["x"]) == len(rec["x"]) - rec["truncated"].sum() and not kept["truncated"].any()
        assert [p["transitions"] for p in r.curve] == [p["transitions"] for p in res[0].curve]


@pytest.mark.slow
def test_q_snapshots_act_on_the_last_fits_together():
    from mpen.rl.nfq import NFQConfig

    cfg = NFQConfig(
        gamma=0.95, hidden=(8,), iterations=2, steps=10, scaling="whiten", ensemble=2, pessimism=1
    )
    protocol = dataclasses.replace(Q_PC, budget=800, deploy="trial")
    one = run_online(Q_SPEC, raw_agents(4, 2), SEEDS, protocol, nfq_stage.online(cfg))
    two = run_online(Q_SPEC, raw_agents(4, 2), SEEDS, protocol, nfq_stage.online(cfg, snapshots=2))
    # before a second fit the first one stands in for it: the same members' mean and spread, the same policy
    assert [r.curve[0] for r in one] == [r.curve[0] for r in two]
    assert [r.curve for r in one] != [r.curve for r in two]  # then two fits act together
    with pytest.raises(ValueError, match="ensemble"):
        run_online(
            Q_SPEC,
            raw_agents(4, 2),
            SEEDS,
            protocol,
            nfq_stage.online(dataclasses.replace(cfg, ensemble=1, pessimism=0), snapshots=2),
        )


def test_budget_below_random_steps_is_rejected():
    with pytest.raises(ValueError, match="budget"):
        ProtocolConfig(budget=100, random_steps=200, replan_every=200, eval_runs=3, eval_cap=500)


def test_stack_agents_adds_trial_axis():
    a = {"mean": np.zeros(4), "policy": np.arange(3, dtype=np.int32), "mpen": {}}
    st = stack_agents([a, a])
    assert st["mean"].shape == (2, 4)
    assert st["policy"].dtype == jnp.int32


# --------------------------------------------------------------------------------------------------------
# deployment rules


Q_SPEC = ag.AgentSpec("full", 0, False, controller="q")
Q_PC = ProtocolConfig(budget=1400, random_steps=200, replan_every=200, eval_runs=2, eval_cap=300)


def _records_at_end(protocol, nfq_cfg):
    """Run full-nfq and capture every record through a refresh hook at the budget."""
    captured = {}

    def refresh(done, records):
        captured["records"] = records
        return raw_agents(4, len(SEEDS)), [None] * len(SEEDS), records

    res = run_online(
        Q_SPEC,
        raw_agents(4, len(SEEDS)),
        SEEDS,
        protocol,
        nfq_stage.online(nfq_cfg),
        hooks=Hooks(refresh=refresh, refresh_at=(protocol.budget,)),
    )
    return res, captured["records"]


@pytest.fixture(scope="module")
def deploy_runs():
    from mpen.rl.nfq import NFQConfig

    cfg = NFQConfig(gamma=0.95, hidden=(8,), iterations=2, steps=10, scaling="whiten")
    latest = _records_at_end(Q_PC, cfg)
    trial = _records_at_end(dataclasses.replace(Q_PC, deploy="trial"), cfg)
    sticky = _records_at_end(dataclasses.replace(Q_PC, deploy="trial", deploy_ties="deployed"), cfg)
    return latest, trial, sticky


@pytest.mark.slow
def test_explore_failures_count_the_failures_of_each_block(deploy_runs):
    (res, records), _, _ = deploy_runs
    edges = [p["transitions"] for p in res[0].curve]
    for r, rec in zip(res, records, strict=True):
        term = np.asarray(rec["terminal"], bool)
        counts = [int(term[a:b].sum()) for a, b in itertools.pairwise(edges)]
        assert [p["explore_failures"] for p in r.curve[:-1]] == counts
        assert "explore_failures" not in r.curve[-1] and "deployed" not in r.curve[0]


@pytest.mark.slow
@pytest.mark.parametrize("ties", ["newest", "deployed"])
def test_trial_rule_deploys_the_policy_whose_block_failed_least(deploy_runs, ties):
    (latest, _), (trial, _), (sticky, _) = deploy_runs
    for a, b in zip(latest, trial if ties == "newest" else sticky, strict=True):
        # exploration follows the newest policy under every rule: the same blocks, the same failures
        assert [p["explore_failures"] for p in a.curve[:-1]] == [p["explore_failures"] for p in b.curve[:-1]]
        fails = [p["explore_failures"] for p in b.curve[:-1]]
        deployed_fail = None
        for k, p in enumerate(b.curve):
            if k == 0:
                assert p["deployed"] == "newest"
                continue
            tried = fails[k - 1]
            if deployed_fail is None:  # the first tried policy is the one deployed so far
                deployed_fail = tried
            take = tried <= deployed_fail if ties == "newest" else tried < deployed_fail
            assert p["deployed"] == ("tried" if take else "kept")
            deployed_fail = tried if take else deployed_fail


@pytest.mark.slow
def test_replayed_ties_kept_deploys_what_a_real_run_deploys(deploy_runs):
    # studies/stable_control/replay_deploy.py rebuilds deploy_ties=deployed from a default run: the same
    # policies
    replay = load_script("studies/stable_control/replay_deploy.py")
    _, (trial, _), (sticky, _) = deploy_runs
    for a, b in zip(trial, sticky, strict=True):
        kept = replay.ties_kept_index(a.curve)
        assert kept == replay.deployed_index(b.curve)
        base = replay.deployed_index(a.curve)
        for j, (p, i, k) in enumerate(zip(replay.replay_ties_kept(a.curve), base, kept, strict=True)):
            if i == k:  # the same policy as run: its own evaluation
                assert p == a.curve[j]


def test_trial_ties_rule_is_checked():
    with pytest.raises(ValueError, match=r"protocol\.deploy_ties"):
        ProtocolConfig(deploy="trial", deploy_ties="oldest")


def test_fqe_rule_runs_and_reports_both_values():
    from mpen.rl.fqe import FQEConfig
    from mpen.rl.nfq import NFQConfig

    pc = dataclasses.replace(Q_PC, budget=600, deploy="fqe")
    res = run_online(
        Q_SPEC,
        raw_agents(4, 1),
        [3],
        pc,
        nfq_stage.online(NFQConfig(gamma=0.9, hidden=(8,), iterations=2, steps=10)),
        Inputs(fqe=FQEConfig(gamma=0.9, hidden=(8,), iterations=3, steps=5)),
    )
    notes = [p["deployed"] for p in res[0].curve]
    assert notes[0] == "newest" and set(notes[1:]) <= {"newest", "kept"}
    for p in res[0].curve[1:]:
        assert -1 / (1 - 0.9) <= p["fqe"]["newest"] <= 0 and -1 / (1 - 0.9) <= p["fqe"]["deployed"] <= 0


def test_unknown_deploy_rule_is_refused():
    with pytest.raises(ValueError, match=r"protocol\.deploy"):
        ProtocolConfig(deploy="best")


def test_a_stage_of_another_controller_is_refused():
    """The agent acts by spec.controller and the stage re-plans its arrays: a mismatch is refused at once."""
    with pytest.raises(ValueError, match="re-plans a 'table' controller; the agent acts by 'q'"):
        run_online(Q_SPEC, raw_agents(4, 1), [0], Q_PC, TABLE)
