"""studies/offline_peer: the logs, the frames a memoryless peer learns from and acts on, and the study's
pipeline end to end on a tiny log (mpen's side and the logging controller; d3rlpy stays optional)."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import numpy as np
import pytest
from conftest import load_script
from frames import N_ACTIONS, Stacked, frames, stack
from logs import KINDS, make_log, obs_columns

STUDY = Path(__file__).resolve().parents[1] / "studies" / "offline_peer"
OFFLINE_PYTHON = Path(__file__).resolve().parents[1] / ".venv-offline" / "bin" / "python"


def test_logs_have_their_size_and_behaviour():
    for kind in ("random", "pd-d16"):
        log = make_log(kind, 11, transitions=1_500)
        assert len(log) == 1_500 and list(log.columns[2:5]) == ["x", "x_dot", "theta"]
        assert set(obs_columns(kind)) <= set(log.columns)
        assert len(obs_columns(kind)) == 3 + KINDS[kind].distractors
    pd_log, random_log = make_log("pd", 11, transitions=1_500), make_log("random", 11, transitions=1_500)
    assert (pd_log["behaviour"] == "controller").all() and (random_log["behaviour"] == "random").all()
    assert pd_log.groupby("episode").size().median() > 5 * random_log.groupby("episode").size().median()
    np.testing.assert_array_equal(make_log("pd", 11, 700), pd_log.iloc[:700])  # a prefix: same seed, same log


def test_a_continuous_policy_sees_the_frames_of_its_vectors():
    """frames.stack with continuous action vectors (the Industrial Benchmark's 3): the plant policy of
    ``action_dim`` 3 keeps the frames it was trained on, and acts with the learner's vectors."""
    rng = np.random.default_rng(0)
    n, d = 120, 6
    obs = rng.normal(size=(n, d)).astype(np.float32)
    actions = rng.uniform(-1, 1, size=(n, 3)).astype(np.float32)
    first = np.zeros(n, bool)
    first[[0, 40, 41, 90]] = True  # a one-row episode among them
    for k in (1, 3):
        x = stack(obs, actions, first, k)
        assert x.shape == (n, d + (k - 1) * (d + 3))
        replay = Replay(list(actions))
        policy = Stacked(replay, k, d, action_dim=3)
        for i in range(n):
            if first[i]:
                policy.reset()
            np.testing.assert_array_equal(policy.act(obs[i]), actions[i])
        np.testing.assert_array_equal(np.array(replay.seen), x)
    x3 = stack(obs, actions, first, 3)
    np.testing.assert_array_equal(x3[42, d : 2 * d + 3], np.r_[obs[41], actions[41]])
    np.testing.assert_array_equal(x3[42, 2 * d + 3 :], 0.0)  # row 40 is another episode's


class Replay:
    """A fake learner: records what it is shown and answers with the logged actions, in order."""

    def __init__(self, actions):
        self.actions, self.seen = list(actions), []

    def predict(self, x):
        self.seen.append(x[0])
        return np.array([self.actions[len(self.seen) - 1]])


def test_the_plant_policy_sees_the_frames_it_was_trained_on():
    log = make_log("pd", 3, transitions=600)
    obs, action = log[obs_columns("pd")].to_numpy(np.float32), log["action"].to_numpy()
    first = (log["t"] == 0).to_numpy()
    for k in (1, 2, 4):
        x = frames(obs, action, first, k)
        assert x.shape == (600, 3 + (k - 1) * (3 + N_ACTIONS))
        replay = Replay(action)
        policy = Stacked(replay, k, 3)
        for i in range(600):
            if first[i]:
                policy.reset()
            assert policy.act(obs[i]) == action[i]
        np.testing.assert_array_equal(np.array(replay.seen), x)
    x2 = frames(obs, action, first, 2)
    i = int(np.flatnonzero(~first)[0])
    np.testing.assert_array_equal(x2, stack(obs, np.eye(N_ACTIONS)[action], first, 2))
    np.testing.assert_array_equal(x2[i, 3:6], obs[i - 1])
    np.testing.assert_array_equal(x2[i, 6:], np.eye(3)[action[i - 1]])
    assert not x2[first][:, 3:].any(), "nothing before an episode's first row"


def test_the_study_runs_end_to_end_on_a_tiny_log(tmp_path):
    run = load_script("studies/offline_peer/run.py")
    args = ["--out", tmp_path, "--seeds", "2", "--kinds", "pd", "--mpen", "mpen table", "--d3rlpy", ""]
    args += ["--transitions", "2000", "--runs", "3", "--cap", "300"]
    args += ["--fit-extra", "--max-epochs 3 --past 3 --future 4 --batch-size 64"]
    assert run.main([str(a) for a in args]) == 0
    rows = json.loads((tmp_path / "results.json").read_text())
    assert [r["method"] for r in rows] == ["behaviour", "mpen table"]
    for r in rows:
        assert r["runs"] == 3 and len(r["steps"]) == 3 and all(0 <= s <= 300 for s in r["steps"])
    assert "| behaviour |" in (tmp_path / "table.md").read_text()
    assert run.main([str(a) for a in args]) == 0, "a finished run resumes with nothing left to do"
    # the estimates of the same run: the mpen policy's truth from its plant runs, `mpen evaluate-policy`'s
    # estimate beside it, and the summary (without d3rlpy, which needs its own environment)
    estimates = load_script("studies/offline_peer/estimates.py")
    more = ["--run", tmp_path, "--cap", "300", "--runs", "3", "--gamma", "0.95"]
    more += ["--fit-extra", "--max-epochs 3 --past 3 --future 4 --batch-size 64"]
    # the command's default method (the model method, halting), on a small budget
    assert estimates.main([str(a) for a in [*more, "--evaluate", "--bootstrap 2 --model-steps 200"]]) == 0
    doc = json.loads((tmp_path / "estimates.json").read_text())
    (row,) = doc["rows"]
    (cell,) = [r for r in rows if r["method"] == "mpen table"]
    assert row["method"] == "mpen table" and row["gamma"] == 0.95
    assert row["truth"] == np.mean([-(0.95**s) if s < 300 else 0.0 for s in cell["steps"]])
    assert -1 <= row["ci_low"] <= row["estimate"] <= row["ci_high"] <= 0 and row["d3rlpy_fqe"] is None
    assert doc["all"]["policies"] == 1 and doc["all"]["coverage"] in (0.0, 1.0)
    assert "| all | 1 |" in (tmp_path / "estimates.md").read_text()
    # the model method at several halts on one fit (halt_dev.py): halt 0 is `mpen evaluate-policy --method
    # model` itself, the same estimate to the last digit
    halt_dev = load_script("studies/offline_peer/halt_dev.py")
    quick = ["--run", tmp_path, "--halts", "0,3", "--gamma", "0.95", "--cap", "300"]
    assert halt_dev.main([str(a) for a in [*quick, "--bootstrap", "2", "--model-steps", "200"]]) == 0
    (log_doc,) = json.loads((tmp_path / "halt-dev.json").read_text())["logs"]
    plain, halted = log_doc["rows"]["0.0"][0], log_doc["rows"]["3.0"][0]
    assert plain["truth"] == row["truth"] and halted["method"] == "mpen table"
    from mpen.deploy.policy import load_policy
    from mpen.offpolicy import evaluate_with_model, read_for_policy
    from mpen.rl.model_ope import ModelEvalConfig

    policy = load_policy(tmp_path / "cells" / "pd-2" / "policy-mpen-table")
    data = read_for_policy(tmp_path / "logs" / "pd-2.csv", policy)
    (direct,) = evaluate_with_model(
        [policy], data, ModelEvalConfig(gamma=0.95, bootstrap=2, steps=200, halt=0.0)
    )
    assert (plain["estimate"], plain["ci_low"], plain["ci_high"]) == (
        direct["value"], direct["ci_low"], direct["ci_high"],
    )  # fmt: skip
    assert -1 <= halted["ci_low"] <= halted["estimate"] <= halted["ci_high"] <= 0
    # estimates.py --model-together: every policy of a log on one model fit, the same as halt_dev.py's
    for halt, expected in (("0", plain), ("3", halted)):
        name = f"est-model-{halt}"
        opts = [*more, "--model-together", "--halt", halt, "--model-bootstrap", "2", "--model-steps", "200"]
        assert estimates.main([str(a) for a in [*opts, "--name", name]]) == 0
        (together,) = json.loads((tmp_path / f"{name}.json").read_text())["rows"]
        assert together["halt"] == float(halt)
        assert {k: together[k] for k in expected} == expected
    # halt_dev.py --d3rlpy-from: an exported d3rlpy policy (hand-made here: it pushes by the sign of the
    # first observation) joins the log's policies, with its plant runs' truth, rolled out as estimates.py
    # rolls it out
    from numpy_q import QPolicy, RolloutPolicy, log_actions

    exports = tmp_path / "exp" / "pd-2"
    exports.mkdir(parents=True)
    w = np.zeros((3, 3))
    w[0, 0], w[2, 0] = -1.0, 1.0
    np.savez(exports / "d3rlpy_DQN_k1.npz", **{
        "q.0._encoder._layers.0.weight": np.eye(3), "q.0._encoder._layers.0.bias": np.zeros(3),
        "q.0._fc.weight": w, "q.0._fc.bias": np.array([0.0, 0.1, 0.0]),
    })  # fmt: skip
    steps = [12, 40, 300]
    (exports / "d3rlpy_DQN_k1-raw.json").write_text(
        json.dumps({"algo": "DQN", "stack": 1, "steps": steps, "median": 40.0})
    )
    opts = ["--d3rlpy-from", "exp", "--name", "with-d3rlpy", "--bootstrap", "2", "--model-steps", "200"]
    assert halt_dev.main([str(a) for a in [*quick, *opts]]) == 0
    (log_doc,) = json.loads((tmp_path / "with-d3rlpy.json").read_text())["logs"]
    mine, theirs = log_doc["rows"]["0.0"]
    assert mine == plain and theirs["method"] == "d3rlpy DQN k=1" and theirs["kind"] == "pd"
    assert theirs["truth"] == estimates.truth(steps, 0.95, 300)
    from frames import N_ACTIONS

    from mpen.offpolicy import fit_log_models

    models = fit_log_models(data, estimates.model_settings(0.95, bootstrap=2, model_steps=200))
    rollout = RolloutPolicy(QPolicy.load(exports / "d3rlpy_DQN_k1.npz"), 1, N_ACTIONS)
    direct = models.estimate(rollout, log_actions(data.action_labels), halt=0.0)
    assert (theirs["estimate"], theirs["ci_low"], theirs["ci_high"]) == (
        direct["value"], direct["ci_low"], direct["ci_high"],
    )  # fmt: skip


def test_the_claim_script_runs_the_study_and_writes_one_result(tmp_path):
    """claim.py (a claim's script for `mpen claims run`): a block of log seeds through run.py and
    estimates.py into one result file whose summaries follow from the study's own files."""
    claim = load_script("studies/offline_peer/claim.py")
    fit = "--fit-extra '--max-epochs 3 --past 3 --future 4 --batch-size 64'"
    args = ["--seeds", "3-3", "--out", tmp_path, "--d3rlpy", "", "--estimated", "", "--cap", "300"]
    args += ["--run-extra", f"--kinds pd --mpen 'mpen table' --transitions 2000 --runs 3 {fit}"]
    args += ["--estimates-extra", f"--cap 300 --runs 3 {fit} --model-bootstrap 2 --model-steps 200"]
    assert claim.main([str(a) for a in args]) == 0
    doc = json.loads((tmp_path / "result.json").read_text())
    rows = json.loads((tmp_path / "results.json").read_text())
    medians = {r["method"]: r["median"] for r in rows}
    assert doc["seeds"] == [3] and doc["estimates"]["all"]["policies"] == 1
    assert doc["estimates"]["all"]["misordered_pairs"] == len(doc["estimates"]["all"]["misordered"]) == 0
    assert doc["estimates"]["all"] == json.loads((tmp_path / "estimates.json").read_text())["all"]
    log = doc["policies"]["logs"]["pd-3"]
    assert log["behaviour"] == medians["behaviour"] and log["mpen"] == {"mpen table": medians["mpen table"]}
    variant = doc["policies"]["variants"]["mpen table"]
    assert variant["at_least_best_d3rlpy"] == 1.0 and variant["logs"] == 1  # no d3rlpy policy to beat
    assert variant["above_behaviour"] == float(medians["mpen table"] > medians["behaviour"])
    assert variant["at_cap"] == float(medians["mpen table"] >= 300)
    assert doc["policies"]["kinds"] == {"pd": {"variants": doc["policies"]["variants"]}}  # one kind here
    # --no-estimates: the plant's side alone (the cells are there: nothing runs again)
    assert claim.main([str(a) for a in [*args, "--no-estimates"]]) == 0
    again = json.loads((tmp_path / "result.json").read_text())
    assert "estimates" not in again and again["policies"] == doc["policies"]
    assert claim.block("5200-5204") == [5200, 5201, 5202, 5203, 5204] and claim.block("7") == [7]


def test_the_numpy_q_policy_is_the_greedy_action_of_its_networks():
    """numpy_q.QPolicy on hand-made one-layer networks: DQN's argmax of the critics' mean, BCQ's argmax among
    the actions the imitator finds at least `flexibility` times as probable as its favourite."""
    from numpy_q import QPolicy

    def net(prefix, w1, w_out):  # one ReLU layer (identity on positive inputs), then the head
        return {
            f"{prefix}_encoder._layers.0.weight": np.asarray(w1, float),
            f"{prefix}_encoder._layers.0.bias": np.zeros(len(w1)),
            f"{prefix}_fc.weight": np.asarray(w_out, float),
            f"{prefix}_fc.bias": np.zeros(len(w_out)),
        }

    eye = np.eye(3)
    x = np.array([[1.0, 0.2, 0.5], [0.1, 0.3, 2.0], [0.0, 0.0, 0.0]])
    two = net("q.0.", eye, eye) | net("q.1.", eye, [[0, 0, 0], [4, 0, 0], [0, 0, 0]])  # critic 1: a1 = 4 x0
    q = QPolicy(two)
    np.testing.assert_allclose(q.values(x), (x + x[:, [0]] * np.array([0, 4, 0])) / 2)
    assert q.predict(x).tolist() == [1, 2, 0]  # a tie (all zero) goes to the first action, as in torch
    # BCQ: the imitator's logits are x scaled by 10: only actions within log(0.3) of the top stay allowed
    bcq = QPolicy(net("q.0.", eye, eye) | net("imitator.", eye, 10 * eye), flexibility=0.3)
    allowed = 10 * x - 10 * x.max(axis=1, keepdims=True) > np.log(0.3)
    q_norm = x - x.min(axis=1, keepdims=True) + 1e-5
    assert bcq.predict(x).tolist() == (q_norm * allowed).argmax(axis=1).tolist() == [0, 2, 0]


@pytest.mark.skipif(not OFFLINE_PYTHON.exists(), reason="needs studies/offline_peer/venv.sh's environment")
def test_the_numpy_q_policy_acts_as_d3rlpy_does(tmp_path):
    """Every exported algorithm's NumPy policy against d3rlpy's own predict on 2,000 inputs (briefly trained
    networks on a tiny log, in the offline environment; skipped where it is missing, as in CI)."""
    code = f"""
import sys; sys.path.insert(0, {str(STUDY)!r})
import numpy as np, d3rlpy, torch
from d3rlpy_run import export, fit, make
from numpy_q import QPolicy
rng = np.random.default_rng(0)
obs = rng.normal(size=(400, 5)).astype(np.float32)
term = np.zeros(400, np.float32); term[99::100] = 1
ds = d3rlpy.dataset.MDPDataset(observations=obs, actions=rng.integers(0, 3, 400), rewards=-term,
    terminals=term, action_space=d3rlpy.ActionSpace.DISCRETE, action_size=3)
x = rng.normal(scale=2.0, size=(2000, 5)).astype(np.float32)
for name in ("DQN", "DoubleDQN", "DiscreteCQL", "DiscreteBCQ"):
    algo = make(name, 1, "none"); fit(algo, ds, 30)
    path = {str(tmp_path)!r} + f"/{{name}}.npz"; export(algo, path)
    got, want = QPolicy.load(path).predict(x), algo.predict(x)
    assert (got == want).mean() >= 0.999, (name, (got == want).mean())
    print(name, "ok", len(set(want.tolist())))
"""
    done = subprocess.run([str(OFFLINE_PYTHON), "-c", code], capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.count(" ok ") == 4, done.stdout


def test_a_stacked_policy_rolls_out_through_a_model_as_it_acts_on_the_plant():
    """numpy_q.RolloutPolicy in the model method's rollouts (an exact linear model of test_model_ope) against
    the plant-side frames.Stacked stepped by hand on the same system: the same actions, so the same value."""
    from numpy_q import RolloutPolicy
    from test_model_ope import exact_model

    from mpen.rl import model_ope as mo

    class Linear:  # a deterministic policy of its frames: misplaced frames give other actions
        def __init__(self, w):
            self.w = w

        def predict(self, x):
            return np.argmax(x @ self.w, axis=1)

    rng = np.random.default_rng(4)
    zdim = 3
    a_now, a_prev = 0.05 * rng.normal(size=(zdim, zdim)), np.zeros((zdim, zdim))
    b, c = 0.2 * rng.normal(size=(zdim, 3)), rng.normal(size=zdim)
    starts = rng.normal(scale=0.5, size=(2, zdim))
    cfg = mo.ModelEvalConfig(gamma=0.9, lags=1, horizon=12)
    fitted = exact_model(cfg, a_now, a_prev, b, c)
    survive = 1.0 - 1.0 / (1.0 + np.exp(3.0))
    for k in (1, 3):
        w = rng.normal(size=(zdim + (k - 1) * (zdim + N_ACTIONS), N_ACTIONS))
        got = mo.rollout_values(fitted, starts, RolloutPolicy(Linear(w), k, N_ACTIONS), np.arange(3))
        for e, s0 in enumerate(starts):
            plant = Stacked(Linear(w), k, zdim)
            z, value = s0.astype(np.float64), 0.0
            for t in range(cfg.horizon):
                a = plant.act(z)
                value += cfg.gamma**t * survive**t * float(c @ z)
                z = z + a_now @ z + b[:, a]
            assert got[0, e] == pytest.approx(value, rel=1e-4, abs=1e-4), (k, e)


def test_the_halt_rule_takes_the_most_goals_met_and_the_larger_halt_on_a_tie():
    halt_dev = load_script("studies/offline_peer/halt_dev.py")

    def summ(coverage, width, rho, misordered=0):
        return {
            "all": {
                "coverage": coverage,
                "median_width": width,
                "spearman": rho,
                "misordered": [()] * misordered,
            }
        }

    assert halt_dev.goals_met(summ(0.8, 0.2, 0.8)["all"]) == 4
    assert halt_dev.goals_met(summ(0.79, 0.21, None, 1)["all"]) == 0
    runs = {"0.0": summ(0.9, 0.7, 0.5, 2), "2.0": summ(0.5, 0.1, 0.9), "3.0": summ(0.85, 0.19, 0.9)}
    assert halt_dev.chosen_halt(runs) == 3.0
    runs["6.0"] = summ(0.95, 0.18, 0.97)  # also all four: the larger halt wins the tie
    assert halt_dev.chosen_halt(runs) == 6.0


def test_the_claims_shares_per_log_kind():
    """claim.policies: a variant's shares over all logs and per kind, from made-up cells."""
    claim = load_script("studies/offline_peer/claim.py")

    def row(log, kind, method, median):
        return {"log": log, "kind": kind, "method": method, "median": median}

    rows = [
        row("pd-1", "pd", "behaviour", 500), row("pd-1", "pd", "m", 100_000),
        row("pd-1", "pd", "d3rlpy CQL k=1", 600),
        row("random-1", "random", "behaviour", 20), row("random-1", "random", "m", 50),
        row("random-2", "random", "behaviour", 20), row("random-2", "random", "m", 100_000),
    ]  # fmt: skip
    doc = claim.policies(rows, cap=100_000)
    assert doc["variants"]["m"]["at_cap"] == pytest.approx(2 / 3) and doc["variants"]["m"]["logs"] == 3
    pd, rand = doc["kinds"]["pd"]["variants"]["m"], doc["kinds"]["random"]["variants"]["m"]
    assert pd["at_cap"] == 1.0 and pd["at_least_best_d3rlpy"] == 1.0 and pd["above_behaviour"] == 1.0
    assert rand["at_cap"] == 0.5 and rand["above_behaviour"] == 1.0 and rand["median_steps"] == 50_025


def test_the_ib_claim_script_runs_mpen_defaults_and_the_behaviour_on_a_tiny_log(tmp_path):
    """ib_claim.py on one tiny mixed IB log without d3rlpy: the log is the kind it names (held steerings
    half the time), mpen's defaults choose mpc, and the result's shares follow from the cells."""
    ib_claim = load_script("studies/offline_peer/ib_claim.py")
    args = [
        "--seeds",
        "9",
        "--kinds",
        "mixed",
        "--out",
        tmp_path,
        "--d3rlpy",
        "",
        "--episodes",
        "3",
        "--workers",
        "2",
    ]
    args += ["--log-steps", "60", "--episodes-per-setpoint", "2", "--episode-steps", "20"]
    assert ib_claim.main([str(a) for a in [*args, "--fit-extra", "--max-epochs 1"]]) == 0
    import pandas as pd

    log = pd.read_csv(tmp_path / "cells" / "mixed-9" / "log.csv")
    held = (log[["delta_v", "delta_g", "delta_h"]].abs().sum(axis=1) == 0).mean()
    assert len(log) == 180 and 0.35 < held < 0.65
    doc = json.loads((tmp_path / "result.json").read_text())
    entry = doc["logs"]["mixed-9"]
    cells = {
        n: json.loads((tmp_path / "cells" / "mixed-9" / f"{n}.json").read_text())
        for n in ("mpen", "behaviour")
    }
    assert entry["mpen"] == cells["mpen"]["mean"] and entry["behaviour"] == cells["behaviour"]["mean"]
    assert entry["mpen_method"] == "mpc" and entry["best_d3rlpy"] is None
    mpen_at, behaviour_at = entry["setpoints"]["mpen"], entry["setpoints"]["behaviour"]
    assert doc["shares"] == {
        "logs": 1,
        "at_least_best_d3rlpy": 1.0,
        "above_behaviour": float(entry["mpen"] > entry["behaviour"]),
        "at_least_best_d3rlpy_every_setpoint": 1.0,
        "above_behaviour_every_setpoint": float(all(mpen_at[p] > behaviour_at[p] for p in mpen_at)),
    }
    assert doc["kinds"] == {"mixed": doc["shares"]}
    with pytest.raises(SystemExit, match="--kinds"):
        ib_claim.main([str(a) for a in [*args[:4], "--kinds", "pd", "--out", tmp_path]])


def test_the_ib_claims_shares_compare_mpen_with_the_best_d3rlpy_policy():
    ib_claim = load_script("studies/offline_peer/ib_claim.py")

    def cell(mean):
        return {"mean": mean, "setpoints": {"10": {"mean": mean}}}

    logs = {
        "random-1": {"behaviour": cell(-290), "mpen": cell(-160), "d3rlpy CQL k=1": cell(-177),
                     "d3rlpy IQL k=1": cell(-150)},
        "mixed-1": {"behaviour": cell(-200), "mpen": cell(-170), "d3rlpy CQL k=1": cell(-180)},
    }  # fmt: skip
    doc = ib_claim.result(logs)
    assert doc["logs"]["random-1"]["best_d3rlpy"] == {"method": "d3rlpy IQL k=1", "mean": -150}
    assert doc["shares"] == {
        "logs": 2, "at_least_best_d3rlpy": 0.5, "above_behaviour": 1.0,
        "at_least_best_d3rlpy_every_setpoint": 0.5, "above_behaviour_every_setpoint": 1.0,
    }  # fmt: skip
    logs["mixed-1"]["mpen"]["setpoints"]["50"] = {"mean": -300}  # one setpoint below CQL and the behaviour
    logs["mixed-1"]["d3rlpy CQL k=1"]["setpoints"]["50"] = {"mean": -190}
    logs["mixed-1"]["behaviour"]["setpoints"]["50"] = {"mean": -250}
    again = ib_claim.result(logs)["shares"]
    assert again["at_least_best_d3rlpy"] == 0.5 and again["at_least_best_d3rlpy_every_setpoint"] == 0.0
    assert again["above_behaviour"] == 1.0 and again["above_behaviour_every_setpoint"] == 0.5
    assert doc["kinds"]["random"]["at_least_best_d3rlpy"] == 0.0 and doc["kinds"]["mixed"]["logs"] == 1
    assert ib_claim.parse_d3rlpy("CQL:1, IQL:2,TD3PlusBC") == [("CQL", 1), ("IQL", 2), ("TD3PlusBC", 1)]
    assert "| random-1 | -160.0 (-160.0) |" in ib_claim.table(doc)


def test_the_estimate_summary_counts_a_failing_policy_rated_above_a_balancing_one():
    estimates = load_script("studies/offline_peer/estimates.py")

    def row(method, steps, truth, estimate, log="pd-1"):
        return {
            "method": method,
            "log": log,
            "kind": "pd",
            "median_steps": steps,
            "truth": truth,
            "estimate": estimate,
            "ci_low": estimate - 0.1,
            "ci_high": estimate + 0.1,
        }

    rows = [
        row("fails", 50, -0.6, -0.1),
        row("balances", 5000, -0.01, -0.2),
        row("other log", 50, -0.6, -0.1, "pd-2"),
    ]
    s = estimates.summary(rows)
    assert s["misordered"] == [("fails", "balances", "pd-1")] and s["misordered_pairs"] == 1
    assert s["coverage"] == pytest.approx(0.0) and s["median_width"] == pytest.approx(0.2)


@pytest.mark.heavy
def test_two_workers_compute_the_same_cells_as_one(tmp_path):
    """run.py and estimates.py --workers 2: each log in its own process, the same cells and rows as one
    process working through the logs in turn (a minute or two: fresh processes per log; the mechanism
    itself is checked in CI by the next test)."""
    run = load_script("studies/offline_peer/run.py")
    estimates = load_script("studies/offline_peer/estimates.py")
    fit = ["--fit-extra", "--max-epochs 2 --past 3 --future 4 --batch-size 64"]
    rows = {}
    for workers in (1, 2):
        out = tmp_path / f"w{workers}"
        args = ["--out", out, "--seeds", "2,3", "--kinds", "random", "--mpen", "mpen table", "--d3rlpy", ""]
        args += ["--transitions", "800", "--runs", "1", "--cap", "100", *fit, "--workers", workers]
        assert run.main([str(a) for a in args]) == 0
        more = ["--run", out, "--cap", "100", "--runs", "1", *fit, "--model-together"]
        more += ["--model-bootstrap", "1", "--model-steps", "50", "--workers", workers]
        assert estimates.main([str(a) for a in more]) == 0
        cells = json.loads((out / "results.json").read_text())
        rows[workers] = (
            [{k: v for k, v in c.items() if not k.endswith("_s")} for c in cells],
            json.loads((out / "estimates.json").read_text())["rows"],
        )
    assert {r["log"] for r in rows[2][0]} == {"random-2", "random-3"} and len(rows[2][1]) == 2
    assert rows[1] == rows[2]


def test_per_log_runs_the_script_once_per_log_and_stops_on_a_failure(tmp_path):
    per_log = load_script("studies/offline_peer/per_log.py")
    argv = ["--a", "1", "--seeds=2", "--kinds", "pd", "x"]
    assert per_log.without(argv, "--seeds", "--kinds") == ["--a", "1", "x"]
    script = tmp_path / "s.py"
    script.write_text(
        "import sys, pathlib\nname = sys.argv[-1]\npathlib.Path(sys.argv[1], name).write_text(name)\n"
        "sys.exit(3 if name == 'bad' else 0)\n"
    )
    per_log.run_per_log(script, [str(tmp_path)], [["a"], ["b"], ["c"]], workers=2)
    assert sorted(p.name for p in tmp_path.iterdir() if p.suffix != ".py") == ["a", "b", "c"]
    with pytest.raises(SystemExit, match="bad exited 3"):
        per_log.run_per_log(script, [str(tmp_path)], [["ok"], ["bad"]], workers=2)
