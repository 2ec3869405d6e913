"""The closed loop of the network conditions (issue 12): the retraining schedule and its bookkeeping, the
re-encoding and grid refit after a retraining, the state diagnostics against a hand computation,
determinism with the loop on, and the count of every plant transition on the curve."""

from __future__ import annotations

import dataclasses

import jax
import numpy as np
import pytest
from conftest import TINY

from mpen.data.windows import Normalizer
from mpen.experiments.closed_loop import StateLog, padded_rows, retrain_schedule
from mpen.experiments.conditions import mpen_state, run_condition
from mpen.experiments.conditions.mpen_state import MPENSettings
from mpen.models.checkpoint import MPENModel
from mpen.models.recall import OnlineFilter
from mpen.models.settings import MPEN_LATER_FIELDS, TRAIN_LATER_FIELDS
from mpen.models.training import TrainConfig
from mpen.rl.table import TableConfig, fit_grid
from mpen.stages import table as table_stage

# the shapes of the other condition tests (compiled programs are shared), with the closed loop on:
# retraining at 200 and 400 online transitions (800 is past the budget)
MPEN = dataclasses.replace(TINY.mpen, retrain_every=-2, retrain_start=200)
CFG = dataclasses.replace(TINY, mpen=MPEN)


def run(name, seeds=(0,), **kw):
    return [r.to_dict() for r in run_condition(name, list(seeds), dataclasses.replace(CFG, **kw))]


def test_retrain_schedule_geometric_every_and_explicit():
    # re-plan points: 200, 400, ..., 1800, and the budget 1900
    assert retrain_schedule((), -2, 300, 200, 200, 1900) == (400, 600, 1200)  # 300 moved up; 2400 out
    assert retrain_schedule((), 500, 1, 200, 200, 1900) == (600, 1000, 1600)  # 500, 1000, 1500
    assert retrain_schedule((250, 1900), 0, 1, 200, 200, 1900) == (400, 1900)
    assert retrain_schedule((), 0, 1, 200, 200, 1900) == ()
    with pytest.raises(ValueError, match="geometric"):
        retrain_schedule((), -1, 300, 200, 200, 1900)
    with pytest.raises(ValueError):
        MPENSettings(retrain_every=-1)


def test_retrainings_pad_to_eighths_of_the_capacity():
    assert [padded_rows(r, 75_000) for r in (27_000, 28_125, 28_126, 74_000, 75_000)] == [
        28_125,
        28_125,
        37_500,
        75_000,
        75_000,
    ]
    assert padded_rows(80_000, 75_000) == 80_000 and padded_rows(27_000, 0) == 0


@pytest.fixture(scope="module")
def table_loop():
    """One closed-loop run of ``mpen``, with every refresh's input and output and every plan's grid kept."""
    mp = pytest.MonkeyPatch()
    seen: dict = {"refresh": [], "plans": []}
    make = mpen_state.make_retrainer

    def spying_make(*args, **kwargs):
        refresh = make(*args, **kwargs)

        def spy(done, records):
            agents, grids, out = refresh(done, records)
            seen["refresh"].append((done, records, agents, grids, out))
            return agents, grids, out

        return spy

    plan = table_stage.plan_table

    def spying_plan(d, grid, table, n_actions):
        seen["plans"].append((len(d["x"]), grid))
        return plan(d, grid, table, n_actions)

    mp.setattr(mpen_state, "make_retrainer", spying_make)
    mp.setattr(table_stage, "plan_table", spying_plan)
    try:
        res = run("mpen")
    finally:
        mp.undo()
    return res, seen


def test_retraining_bookkeeping_counts(table_loop):
    (res,), seen = table_loop
    assert [d for d, *_ in seen["refresh"]] == [200, 400]
    log = res["mpen"]["retraining"]
    assert [e["transitions"] for e in log] == [200, 400]
    assert [e["rows"] for e in log] == [600 + 200, 600 + 400], "the first data are kept"
    assert all(1 <= e["epochs"] <= MPEN.retrain_epochs for e in log)
    assert [p["transitions"] for p in res["curve"]] == [200, 400, 600]
    assert [p["transitions_total"] for p in res["curve"]] == [800, 1000, 1200]
    r2 = res["mpen"]["state_r2"]  # first training, both retrainings, the end of the run
    assert [e["transitions"] for e in r2] == [0, 200, 400, 600]
    assert [e["transitions_total"] for e in r2] == [600, 800, 1000, 1200]
    for e in r2:
        assert set(e["linear"]) == set(e["nonlinear"]) == {"x", "x_dot", "theta", "theta_dot"}
        assert all(np.isfinite(v) and v <= 1 for v in [*e["linear"].values(), *e["nonlinear"].values()])
    assert [e["rows"] for e in r2] == [600, 200, 400, 600]  # the first data, then the agent's own
    mse = res["mpen"]["reward_mse"]
    assert [e["transitions"] for e in mse] == [0, 200, 400, 600]
    assert all(len(e["mse"]) == MPEN.network.future + 1 and min(e["mse"]) >= 0 for e in mse)


def test_reencoding_after_a_retraining_equals_a_fresh_recall(table_loop):
    """Every record's state after a retraining is what the new network recalls step by step (the online
    filter), and x_next is the next row's state."""
    _, seen = table_loop
    _, records, agents, _, out = seen["refresh"][-1]
    (rec,), (agent,), (new,) = records, agents, out
    cfg = MPEN.network
    model = MPENModel(cfg, agent["mpen"], Normalizer(agent["mean"], agent["std"]), [0, 1, 2])
    filt = OnlineFilter(model)
    want = []
    for j in range(len(rec["obs"])):
        if rec["first"][j]:
            filt.reset()
        want.append(filt.update(rec["obs"][j], None if rec["first"][j] else int(rec["action"][j - 1])))
    np.testing.assert_allclose(new["x"], np.array(want), atol=1e-5)
    np.testing.assert_array_equal(new["x_next"][:-1], new["x"][1:])
    assert not np.allclose(new["x"], rec["x"], atol=1e-3), "the retraining changed the state"
    np.testing.assert_array_equal(new["action"], rec["action"])


def test_grid_is_refitted_on_the_visited_states_and_planned_with(table_loop):
    _, seen = table_loop
    for done, _, _, (grid,), (new,) in seen["refresh"]:
        ref = fit_grid(new["x"], 8, TableConfig())
        np.testing.assert_allclose(grid.edges, ref.edges)
        used = [g for n, g in seen["plans"] if n == done]  # the plan right after the retraining
        assert used and np.array_equal(used[0].edges, grid.edges)
    first = [g for n, g in seen["plans"] if n == 200]
    assert len(first) == 1  # the first plan already follows the retraining at 200


def test_same_seed_same_results_with_the_loop_on(table_loop):
    (res,), _ = table_loop
    assert run("mpen") == [res]


def test_no_schedule_no_retraining_and_the_same_first_point():
    (off,) = run("mpen", mpen=dataclasses.replace(MPEN, retrain_every=0))
    assert "retraining" not in off["mpen"]
    assert [e["transitions"] for e in off["mpen"]["state_r2"]] == [0, 600]
    assert [p["transitions_total"] for p in off["curve"]] == [800, 1000, 1200]


def test_mpen_nfq_loop_with_state_and_observation(monkeypatch):
    """After a retraining the Q networks start afresh (initialized at the start and after each retraining)."""
    from mpen.rl import nfq

    inits = []
    init = nfq.init_batch
    monkeypatch.setattr(nfq, "init_batch", lambda *a, **k: inits.append(a[1]) or init(*a, **k))
    mpen = dataclasses.replace(MPEN, features="state+obs", retrain_every=0, retrain_at=(400,))
    (res,) = run("mpen-nfq", mpen=mpen)
    assert inits == [MPEN.network.state_dim + 3] * 2, "state and observation, initialized twice"
    monkeypatch.undo()
    assert [e["transitions"] for e in res["mpen"]["retraining"]] == [400]
    assert [e["transitions"] for e in res["mpen"]["state_r2"]] == [0, 400, 600]
    assert [p["transitions_total"] for p in res["curve"]] == [800, 1000, 1200]
    assert run("mpen-nfq", mpen=mpen) == [res]


def test_mpen_rcnn_rounds_retrain_through_the_loop_and_log_the_state():
    (res,) = run("mpen-rcnn")
    assert [p["transitions_total"] for p in res["curve"]] == [600, 800]
    assert [e["transitions"] for e in res["rcnn"]["retraining"]] == [200]
    assert [e["transitions"] for e in res["mpen"]["state_r2"]] == [0, 200]
    assert [e["transitions_total"] for e in res["mpen"]["state_r2"]] == [600, 800]


@pytest.mark.parametrize("name, offline", [("full", 0), ("stack", 600)])
def test_every_curve_point_counts_all_plant_transitions(name, offline):
    (res,) = run(name)
    assert [p["transitions_total"] - p["transitions"] for p in res["curve"]] == [offline] * 3


def _hand_blocks(first: np.ndarray, block: int) -> np.ndarray:
    held, b, pos = np.zeros(len(first), bool), -1, 0
    for j, f in enumerate(first):
        pos = 0 if f or j == 0 else pos + 1
        if f or j == 0 or pos % block == 0:
            b += 1
        held[j] = b % 2 == 1
    return held


def _hand_r2(pred: np.ndarray, y: np.ndarray) -> np.ndarray:
    return 1 - ((y - pred) ** 2).sum(0) / ((y - y.mean(0)) ** 2).sum(0)


def test_state_log_against_a_hand_computation():
    rng = np.random.default_rng(4)
    n, rows, k, block = 1_300, 900, 5, 60
    states = rng.normal(size=(n, 3))
    truth = np.c_[states @ rng.normal(size=(3, 2)), np.sin(2 * states[:, :2])] + 0.1 * rng.normal(size=(n, 4))
    first = rng.random(n) < 0.01
    log = StateLog(1, rows=rows, offline=7, reward=False, k=k, block=block)
    log.record(0, 50, states, truth, first)
    (entry,) = log.state_r2[0]
    assert entry["transitions"] == 50 and entry["transitions_total"] == 57 and entry["rows"] == rows
    s, y, f = states[-rows:], truth[-rows:], first[-rows:].copy()
    f[0] = True
    held = _hand_blocks(f, block)
    fit, test = ~held, held
    a = np.c_[s[fit], np.ones(fit.sum())]
    coef = np.linalg.solve(a.T @ a, a.T @ y[fit])
    lin = _hand_r2(np.c_[s[test], np.ones(test.sum())] @ coef, y[test])
    mu, sd = s[fit].mean(0), s[fit].std(0)
    zt, zq = (s[fit] - mu) / sd, (s[test] - mu) / sd
    d = ((zq[:, None, :] - zt[None, :, :]) ** 2).sum(-1)
    near = np.argsort(d, axis=1, kind="stable")[:, :k]
    knn = _hand_r2(y[fit][near].mean(1), y[test])
    names = ("x", "x_dot", "theta", "theta_dot")
    np.testing.assert_allclose([entry["linear"][m] for m in names], lin, atol=1e-8)
    np.testing.assert_allclose([entry["nonlinear"][m] for m in names], knn, atol=1e-8)
    assert min(knn[2:]) > max(lin[2:]), "the nonlinear read-out sees what the linear one cannot"
    assert log.reward_mse == [[]]
    off = StateLog(1, rows=0)  # rows=0: diagnostics off
    off.record(0, 0, states, truth, first)
    assert off.state_r2 == [[]] and off.entries(0) == {"state_r2": [], "reward_mse": []}


def test_state_log_reward_error_on_the_held_out_blocks_by_hand():
    from mpen.experiments.protocol import random_transitions
    from mpen.models import mpen as net
    from mpen.models.mpen import init_params, windows_for

    cfg = MPEN.network
    (data,) = random_transitions([2], 700)
    w = windows_for(cfg, data, Normalizer.fit(data.obs), 3)
    params = init_params(jax.random.PRNGKey(1), cfg)
    states = np.random.default_rng(0).normal(size=(data.n, 4))
    log = StateLog(1, rows=500, block=50)
    first = data.position == 0
    log.record(0, 3, states, states, first, params, w)
    (entry,) = log.reward_mse[0]
    f = first[-500:].copy()
    f[0] = True
    rows = data.n - 500 + np.flatnonzero(_hand_blocks(f, 50))
    se, cnt = np.zeros(cfg.future + 1), np.zeros(cfg.future + 1)
    predict = jax.jit(net.predict)
    for r in rows:
        pred = np.asarray(predict(params, w.obs[r], w.prev_action[r], w.valid[r], w.future_action[r]))
        se += w.mask[r] * (pred - w.reward[r]) ** 2
        cnt += w.mask[r]
    np.testing.assert_allclose(entry["mse"], se / np.maximum(cnt, 1), rtol=1e-4)
    assert entry["transitions"] == 3


def test_replayed_features_are_what_the_agent_computed_online(table_loop):
    """``deploy=fqe`` rates a policy planned before a retraining on its own features of the records: the
    replay of the records through its filter gives what it computed as it acted."""
    from mpen.experiments.agent import AgentSpec, replay_features
    from mpen.experiments.protocol import stack_agents

    _, seen = table_loop
    (_, _, agents, _, _), (_, (rec,), *_) = seen["refresh"]  # the network of the first retraining
    spec = AgentSpec("partial", MPEN.network.past, True)
    x = replay_features(
        spec, stack_agents(agents), rec["obs"][None], rec["action"][None].astype(np.int32), rec["first"][None]
    )
    np.testing.assert_allclose(np.asarray(x[0]), rec["x"], atol=1e-5)


def _doc(curves: list[list[tuple[int, int, float]]], r2: list[list[tuple[int, float]]]) -> dict:
    trials = []
    for curve, entries in zip(curves, r2, strict=True):
        points = [
            {
                "transitions": n,
                "transitions_total": m,
                "balanced_mean": b,
                "balanced_min": b,
                "balanced_median": b,
                "solved_runs": float(b >= 100),
            }
            for n, m, b in curve
        ]
        solved = next((p["transitions"] for p in points if p["balanced_min"] >= 100), None)
        states = [
            {
                "transitions": m - 10,
                "transitions_total": m,
                "linear": dict.fromkeys(("x", "x_dot", "theta", "theta_dot"), v / 2),
                "nonlinear": dict.fromkeys(("x", "x_dot", "theta", "theta_dot"), v),
            }
            for m, v in entries
        ]
        trial = {"seed": len(trials), "curve": points, "solved_at": solved}
        trials.append(trial | {"mpen": {"state_r2": states}})
    return {"conditions": {"mpen": {"trials": trials}}}


def test_summary_axis_and_state_r2_figure(tmp_path):
    from mpen.experiments.results import state_r2_medians, summary_rows, write_all

    late, early = [(10, 110, 5.0), (20, 120, 100.0)], [(10, 110, 100.0), (20, 120, 100.0)]
    never = [(10, 110, 1.0), (20, 120, 2.0)]
    doc = _doc([late, early, never], [[(100, 0.2), (120, 0.4)], [(100, 0.6), (120, 0.8)], [(100, 0.1)]])
    online, total = summary_rows(doc, 100), summary_rows(doc, 100, "transitions_total")
    assert online[0]["median_transitions_to_solve"] == 20  # of 20, 10 and never
    assert total[0]["median_transitions_to_solve"] == 120 and total[0]["axis"] == "transitions_total"
    med = state_r2_medians(doc["conditions"]["mpen"])
    np.testing.assert_array_equal(med["transitions_total"], [100, 120])
    np.testing.assert_allclose(med["nonlinear"]["x"], [0.2, 0.6])  # medians of (0.2, 0.6, 0.1) and (0.4, 0.8)
    np.testing.assert_allclose(med["linear"]["theta"], [0.1, 0.3])
    write_all(tmp_path, doc, 100, "transitions_total")
    assert (tmp_path / "state_r2.png").read_bytes()[:4] == b"\x89PNG"
    assert "transitions_total" in (tmp_path / "curves.csv").read_text().splitlines()[0]
    for t in doc["conditions"]["mpen"]["trials"]:
        t["mpen"]["state_r2"] = []
    write_all(tmp_path, doc, 100)
    assert not (tmp_path / "state_r2.png").exists(), "no diagnostics, no (stale) figure"


def test_network_keys_of_networks_trained_before_the_options_stay():
    import hashlib
    import json
    from dataclasses import asdict

    m = MPENSettings()
    from mpen.models import training

    old = {"transitions": m.transitions, "network": asdict(m.network), "training": asdict(m.training)}
    old["training_version"] = training.TRAINING_VERSION
    for part, later in (("network", MPEN_LATER_FIELDS), ("training", TRAIN_LATER_FIELDS)):
        for name in later:  # added after the first cached networks (input_clip, input_noise, ...)
            del old[part][name]
    digest = hashlib.sha256(json.dumps(old, sort_keys=True).encode()).hexdigest()[:16]
    assert mpen_state.network_key(m, 3) == f"{digest}-seed3"
    clipped = dataclasses.replace(m.network, input_clip=3)
    keys = {
        mpen_state.network_key(dataclasses.replace(m, initial="persistent"), 3),
        mpen_state.network_key(m, 3, start_spread=1.0),
        mpen_state.network_key(dataclasses.replace(m, network=clipped), 3),
        mpen_state.network_key(dataclasses.replace(m, training=TrainConfig(input_noise=0.1)), 3),
        mpen_state.network_key(dataclasses.replace(m, retrain_every=-2), 3),  # the loop leaves the first one
    }
    assert len(keys) == 5 and f"{digest}-seed3" in keys


def test_the_cache_misses_when_the_training_code_changes(tmp_path, monkeypatch):
    """A cached network is reused under the same training code, and trained afresh once TRAINING_VERSION
    changes (the cache never hands out a network that older training code made)."""
    from mpen.models import training

    m = dataclasses.replace(TINY.mpen, transitions=300, training=TrainConfig(max_epochs=1, batch_size=64))
    first = mpen_state.train_condition_mpens([5], m, cache_dir=tmp_path)
    calls = []
    real = mpen_state.train_mpens
    monkeypatch.setattr(mpen_state, "train_mpens", lambda *a, **k: calls.append(1) or real(*a, **k))
    again = mpen_state.train_condition_mpens([5], m, cache_dir=tmp_path)
    assert calls == [] and again.trained[0].val_loss == first.trained[0].val_loss
    monkeypatch.setattr(training, "TRAINING_VERSION", training.TRAINING_VERSION + 1)
    mpen_state.train_condition_mpens([5], m, cache_dir=tmp_path)
    assert calls == [1] and len(list(tmp_path.iterdir())) == 2


def test_mpen_lqr_refits_its_regulator_on_the_retrained_states():
    """mpen-lqr with the closed loop: after each retraining the regulator is fitted on the records as the
    new network re-encoded them, the network's 600 transitions first (its records are seeded)."""
    from mpen.stages import lqr as lqr_stage
    from mpen.stages.online import joined_rows, planning_rows

    mp = pytest.MonkeyPatch()
    seen: dict = {"refresh": [], "plans": []}
    make, replan = mpen_state.make_retrainer, lqr_stage.Online.replan

    def spying_make(*args, **kwargs):
        refresh = make(*args, **kwargs)

        def spy(done, records):
            result = refresh(done, records)
            seen["refresh"].append((done, result[2]))
            return result

        return spy

    def spying_replan(self, done, point, data):
        seen["plans"].append((done, [np.array(planning_rows(joined_rows(d))["x"]) for d in data]))
        return replan(self, done, point, data)

    mp.setattr(mpen_state, "make_retrainer", spying_make)
    mp.setattr(lqr_stage.Online, "replan", spying_replan)
    try:
        (res,) = run("mpen-lqr", protocol=dataclasses.replace(CFG.protocol, random_steps=0))
    finally:
        mp.undo()
    assert [d for d, _ in seen["refresh"]] == [200, 400]
    assert [e["transitions"] for e in res["mpen"]["retraining"]] == [200, 400]
    plans = dict(seen["plans"])
    for done, (rec,) in seen["refresh"]:
        (x,) = plans[done]
        assert len(x) == 600 + done
        np.testing.assert_array_equal(x, np.asarray(rec["x"]))  # the re-encoded states, not the old ones
    assert not np.allclose(plans[200][0][:600], plans[0][0][:600])  # the retraining changed the states
