"""The conditions beyond the table: fitted Q iteration (full-nfq, observed-nfq, mpen-nfq) and recurrent
control (mpen-rcnn) and model-predictive control (mpen-mpc) through `run_condition`: bookkeeping,
determinism, and a small learning check."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from conftest import TINY as CFG
from conftest import TINY_PROTOCOL as PC
from conftest import TINY_RCNN as RCNN

from mpen.experiments.conditions import CONDITIONS, PAPER_CONDITIONS, run_condition
from mpen.experiments.conditions.control import MPCSettings
from mpen.experiments.protocol import ProtocolConfig
from mpen.rl.nfq import NFQConfig

SEEDS = [0, 1]


def run(name, seeds=SEEDS, **kw):
    return [r.to_dict() for r in run_condition(name, seeds, dataclasses.replace(CFG, **kw))]


def test_new_conditions_are_listed_but_not_run_by_default():
    assert {"full-nfq", "observed-nfq", "stack-nfq", "mpen-nfq", "mpen-rcnn", "mpen-mpc"} <= set(CONDITIONS)
    assert PAPER_CONDITIONS == ("full", "observed", "mpen")


@pytest.mark.parametrize("name", ["full-nfq", "observed-nfq", "stack-nfq", "mpen-nfq", "dcrnn-nfq"])
def test_nfq_conditions_follow_the_online_protocol(name):
    res = run(name)
    assert [r["seed"] for r in res] == SEEDS
    for r in res:
        assert [c["transitions"] for c in r["curve"]] == [200, 400, 600]
        assert all(0 <= c["balanced_min"] <= c["balanced_mean"] <= PC.eval_cap for c in r["curve"])
    assert res == run(name), "same seeds, same results"
    assert run(name, seeds=[2, 1])[1]["curve"] == res[1]["curve"], "a trial does not depend on the others"


def test_mpen_rcnn_rounds_count_every_transition():
    res = run("mpen-rcnn")
    for r in res:
        assert [c["transitions"] for c in r["curve"]] == [600, 800]
        assert [c["round"] for c in r["curve"]] == [0, 1]
        assert r["rcnn"]["transitions_total"] == 800
        assert r["mpen"]["epochs"] >= 1
    assert res == run("mpen-rcnn")
    once = run("mpen-rcnn", rcnn=dataclasses.replace(RCNN, rounds=0))
    assert [len(r["curve"]) for r in once] == [1, 1]
    assert once[0]["curve"][0] == res[0]["curve"][0], "round 0 is the pure batch policy"


def test_mpen_mpc_rounds_count_every_transition_and_retrain_the_network():
    mpc = MPCSettings(rounds=1, round_transitions=200)
    res = run("mpen-mpc", mpc=mpc)
    for r in res:
        assert [c["transitions"] for c in r["curve"]] == [600, 800]
        assert [c["round"] for c in r["curve"]] == [0, 1]
        assert r["mpc"] | {"retraining": None} == {
            "rounds": 1, "transitions_total": 800, "plans": 3, "horizon": CFG.mpen.network.future + 1,
            "candidates": "nudge", "retraining": None,
        }  # fmt: skip
        assert [e["transitions"] for e in r["mpc"]["retraining"]] == [200]
        assert len(r["mpen"]["state_r2"]) == 2, "diagnosed after the first training and the retraining"
    assert res == run("mpen-mpc", mpc=mpc), "same seeds, same results"
    once = run("mpen-mpc", mpc=dataclasses.replace(mpc, rounds=0))
    assert [len(r["curve"]) for r in once] == [1, 1] and "retraining" not in once[0]["mpc"]
    assert once[0]["curve"][0] == res[0]["curve"][0], "round 0 is the MPEN of the random data"
    with pytest.raises(ValueError, match="rest_action"):
        run("mpen-mpc", mpc=MPCSettings(rest_action=3))
    for bad in ({"candidates": "all"}, {"gamma": 0.0}, {"rounds": -1}, {"epsilon": 2.0}):
        with pytest.raises(ValueError):
            MPCSettings(**bad)


@pytest.mark.slow
def test_full_nfq_learns_to_balance_on_a_small_budget():
    # fitted Q iteration on the true state: within 3,000 transitions the greedy policy of every trial
    # balances at least 5x as long as uniformly random actions (about 20 steps) at its best curve point, and
    # 7x on average over four trials (one trial's best point moves by 3x with the last bits of its floats:
    # 486 at XLA's default optimization, 158 at the tests' lowest, so four trials and no single-trial bar).
    # Ten fitted-Q iterations per re-fit instead of 20 halve the test's time (the fits are most of it), and
    # a cap of 500 steps cannot change the verdict (every bar is below it). 3,000 transitions instead of
    # 5,000 take about 60 % of the time: the first three points are the same, and the best ones were
    # [500, 296, 146, 152] (mean 274) at the tests' optimization, [500, 325, 138, 152] (279) at XLA's default
    protocol = ProtocolConfig(budget=3_000, replan_every=1_000, eval_runs=3, eval_cap=500)
    cfg = dataclasses.replace(CFG, protocol=protocol, nfq=NFQConfig(gamma=0.99, iterations=10))
    res = run_condition("full-nfq", [5, 6, 7, 8], cfg)
    best = [max(c["balanced_median"] for c in r.curve) for r in res]
    print("best medians", best)
    assert min(best) >= 100 and np.mean(best) >= 140, best


def test_summary_counts_trials_that_stay_solved():
    from mpen.experiments.results import summary_rows

    def trial(mins, solved_at):
        curve = [
            {"transitions": i, "balanced_mean": m, "balanced_min": m, "solved_runs": 0.0}
            for i, m in enumerate(mins)
        ]
        return {"seed": 0, "curve": curve, "solved_at": solved_at}

    doc = {
        "conditions": {
            "c": {"trials": [trial([5, 10, 10, 5], 1), trial([5, 5, 5, 10], 3), trial([5] * 4, None)]}
        }
    }
    row = summary_rows(doc, cap=10)[0]
    assert row["solved_fraction"] == pytest.approx(2 / 3)
    assert row["final_solved_fraction"] == pytest.approx(1 / 3)
    assert row["kept_solved"] == pytest.approx((2 / 3 + 1.0) / 2)


@pytest.mark.parametrize(
    ("name", "own", "other"), [("mpen", "table_seed", "q_seed"), ("mpen-nfq", "q_seed", "table_seed")]
)
def test_the_network_data_seed_the_records_of_their_own_stage_only(name, own, other):
    # table_seed puts the network's 600 random transitions into the table, q_seed into the Q data
    plain = run(name, seeds=[0])
    seeded = run(name, seeds=[0], mpen=dataclasses.replace(CFG.mpen, **{own: True}))
    untouched = run(name, seeds=[0], mpen=dataclasses.replace(CFG.mpen, **{other: True}))
    assert untouched[0]["curve"] == plain[0]["curve"]
    assert seeded[0]["curve"] != plain[0]["curve"]
    assert [c["transitions_total"] for c in seeded[0]["curve"]] == [800, 1000, 1200]  # counted once


def test_both_control_conditions_share_one_rounds_group():
    """rcnn.* and mpc.* take the closed-loop rounds from one settings group, each refusing in its own name."""
    from mpen.experiments.settings import MPCSettings, RCNNSettings, Rounds

    for cls, key in ((RCNNSettings, "rcnn"), (MPCSettings, "mpc")):
        assert issubclass(cls, Rounds)
        assert {"rounds", "round_transitions", "epsilon"} <= set(cls.__dataclass_fields__)
        with pytest.raises(ValueError, match=rf"{key}\.rounds must be >= 0"):
            cls(rounds=-1)
        with pytest.raises(ValueError, match=rf"{key}\.epsilon must be in \[0, 1\]"):
            cls(epsilon=2.0)


def test_the_online_and_the_plan_mpc_settings_share_one_plans_group():
    """mpc.candidates, mpc.horizon and mpc.gamma are defined and checked once (stages.settings.MPCPlans), for
    `mpen plan --method mpc` and the online mpen-mpc alike; each keeps its own rest action (a label there, an
    index here) and the online one its rounds."""
    from mpen.experiments.settings import MPCSettings, Rounds
    from mpen.stages.settings import MPCPlans, MPCPlanSettings

    for cls in (MPCSettings, MPCPlanSettings):
        assert issubclass(cls, MPCPlans)
        for name in ("candidates", "horizon", "gamma"):
            assert cls.__dataclass_fields__[name] is MPCPlans.__dataclass_fields__[name]
        with pytest.raises(ValueError, match=r"mpc\.horizon must be in \[1, "):
            cls(horizon=-1)
        with pytest.raises(ValueError, match=r"mpc\.gamma must be in \(0, 1\]"):
            cls(gamma=0.0)
        with pytest.raises(ValueError, match="candidates must be one of"):
            cls(candidates="all")
    with pytest.raises(ValueError, match=r"mpc\.rounds must be >= 0"):  # the rounds group checks its own
        MPCSettings(rounds=-1)
    assert issubclass(MPCSettings, Rounds) and not issubclass(MPCPlanSettings, Rounds)
    # the dotted keys keep their order (run digests hash the settings as written)
    assert [f.name for f in dataclasses.fields(MPCSettings)] == [
        "rounds", "round_transitions", "epsilon", "candidates", "horizon", "gamma", "rest_action",
    ]  # fmt: skip
