"""Off-policy evaluation of deployable policies: the estimate against the simulator's truth on a small case,
the batched rollouts against the one-by-one reference, `mpen evaluate-policy` (output and refusals) and
`mpen plan --incumbent`."""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import MAPPING, assert_refused, invoke
from scipy.stats import spearmanr

from mpen.data.io import Columns, read_dataset
from mpen.data.simulate import (
    CONTROLLER_GAINS,
    balanced_steps,
    discounted_return,
    run_lengths,
    simulate_cartpole,
)
from mpen.deploy.controllers import NetworkController
from mpen.deploy.policy import Policy, RecallNet, load_policy, save_policy
from mpen.offpolicy import choose, evaluate_policies, policy_log
from mpen.rl.fqe import FQEConfig

FULL = ("x", "x_dot", "theta", "theta_dot")
TINY_FQE = ["--bootstrap", "3", "--fqe-iterations", "20", "--fqe-steps", "5"]
TINY = [*TINY_FQE, "--method", "fqe"]  # evaluate-policy's (its default for a policy is the model method)


def linear_policy(gains: np.ndarray, bias: float = 0.0) -> Policy:
    """A policy on the full state without memory: push right when gains . tanh(0.1 z) + bias > 0, else
    left (the recall is tanh of a tenth of the observation; the controller a linear network)."""
    z = len(gains)
    w = np.zeros((z + z + 3 + 1, z))
    w[z : 2 * z] = 0.1 * np.eye(z)
    net = RecallNet({"past": {"out": {"w": w, "b": np.zeros(z)}}}, 0, z, 3, z, np.zeros(z), np.ones(z))
    head = {
        "mean": np.zeros(z),
        "std": np.ones(z),
        "layers": {"l0": {"w": np.stack([-gains, 0 * gains, gains], 1), "b": np.array([-bias, -1e3, bias])}},
    }
    return Policy(net, [0, 1, 2], list(FULL), NetworkController(head))


G = np.asarray(CONTROLLER_GAINS, np.float64)
QUALITIES = {  # from balancing for good to failing at once (truths at gamma 0.95: 0, -0.25, -0.58, -0.65)
    "controller": linear_policy(G),
    "weak angular velocity gain": linear_policy(G * np.array([1, 1, 1, 0.3])),
    "weaker angular velocity gain": linear_policy(G * np.array([1, 1, 1, 0.1])),
    "always left": linear_policy(G, bias=-1e3),
}


def full_log(random_eps: int, greedy_eps: int, seed: int):
    df = simulate_cartpole(random_eps, greedy_eps, 0.3, 200, seed, "full")
    return read_dataset(df, Columns(FULL, ("action",), "reward", "episode", "t", "terminal"))


def test_batched_rollouts_match_the_one_by_one_reference():
    for policy in QUALITIES.values():
        fast = run_lengths(policy, 6, 150, seed=3, view="full")
        slow = balanced_steps(policy, 6, 150, seed=3, view="full")
        np.testing.assert_array_equal(fast, slow)
    np.testing.assert_allclose(discounted_return(np.array([0, 3, 10]), 0.9, 10), [-1.0, -0.729, 0.0])


def test_stacked_features_hold_the_previous_row_and_nothing_before_an_episode():
    log = full_log(3, 1, seed=2)
    policy = QUALITIES["controller"]
    t = log.transitions
    plain = policy_log(policy, log, "state")
    stack = policy_log(policy, log, "state+stack")
    x = stack["x"]
    assert x.shape[1] == 4 + 4 + 4 + 3 + 1
    np.testing.assert_array_equal(x[:, :4], plain["x"])
    first = np.zeros(t.n, bool)
    first[t.episode_starts] = True
    keep = ~np.r_[first[1:], True] | t.terminal  # rows with a successor or a failure
    rows = np.flatnonzero(keep)
    z = policy.net.normalize(t.obs)
    for k, i in enumerate(rows):
        np.testing.assert_allclose(x[k, 4:8], z[i])
        if first[i]:
            assert not x[k, 8:].any()
        else:
            np.testing.assert_allclose(x[k, 8:12], z[i - 1])
            assert x[k, 12 + t.action[i - 1]] == 1 and x[k, 15] == 1


def test_estimates_cover_the_truth_and_rank_the_policies():
    """The small truth check: FQE on a held-out log against Monte Carlo rollouts of the same policies."""
    gamma, cap = 0.95, 300
    log = full_log(40, 20, seed=5)
    cfg = FQEConfig(gamma=gamma, bootstrap=4, steps=8)
    res = evaluate_policies(list(QUALITIES.values()), log, cfg, seed=0)
    truth = [
        discounted_return(run_lengths(p, 100, cap, 7, "full"), gamma, cap).mean() for p in QUALITIES.values()
    ]
    assert truth[0] > truth[1] + 0.15 > truth[3] + 0.45  # the policies differ in quality
    inside = [r["ci_low"] - 0.02 <= t <= r["ci_high"] + 0.02 for r, t in zip(res, truth, strict=True)]
    assert sum(inside) >= 3, (res, truth)
    rho = spearmanr([r["value"] for r in res], truth).statistic
    assert rho >= 0.8 - 1e-9, (res, truth)  # with 4 policies: at most one neighbouring pair swapped
    assert all(r["episodes"] == 60 and r["method"] == "fqe" and r["gamma"] == gamma for r in res)


def test_the_incumbent_is_kept_unless_the_candidate_is_better_beyond_doubt():
    log = full_log(30, 10, seed=8)
    # 2 resamples and 5 Adam steps per iteration (a fifth of 4 and 10): the controller never fails (0.0 on
    # [0, 0]) and always-left still comes out at about -0.23 on [-0.66, -0.03], so each choice has a margin
    cfg = FQEConfig(gamma=0.95, bootstrap=2, steps=5)
    good, bad = QUALITIES["controller"], QUALITIES["always left"]
    kept, record = choose(bad, good, log, cfg)
    assert record["kept"] == "candidate" and kept.controller is good.controller
    assert record["candidate"]["ci_low"] > record["incumbent"]["value"]
    assert kept.meta["deployment"] == record
    kept, record = choose(good, bad, log, cfg)
    assert record["kept"] == "incumbent" and kept.controller is good.controller


def test_evaluate_policy_writes_the_estimate(fitted, table_policy, tmp_path):
    args = ["evaluate-policy", "--data", fitted["csv"], "--policy", table_policy, "--gamma", "0.9"]
    res = invoke(*args)
    assert res.exit_code == 2  # --out is required
    out = tmp_path / "j.json"
    res = invoke(*args, "--out", out, *TINY)
    assert res.exit_code == 0, res.stderr
    doc = json.loads(out.read_text())
    assert {"gamma", "value", "ci_low", "ci_high", "episodes", "method"} <= set(doc)
    assert doc["gamma"] == 0.9 and doc["method"] == "fqe" and doc["replicates"] == 3
    assert doc["episodes"] == fitted["df"]["episode"].nunique()
    assert -1.0 <= doc["ci_low"] <= doc["ci_high"] <= 0.0 and -1.0 <= doc["value"] <= 0.0
    assert 0.0 <= doc["outside"] <= 1.0
    assert f"feasible values on {100 * doc['outside']:.0f} % of the rows" in " ".join(res.stderr.split())
    again = tmp_path / "k.json"
    invoke(*args, "--out", again, *TINY)
    assert json.loads(again.read_text())["value"] == doc["value"]  # same seed, same estimate


@pytest.mark.parametrize(
    "change, match",
    [
        ({"--gamma": "1.0"}, r"--gamma must be in \(0, 1\)"),
        ({"--gamma": "0"}, r"--gamma must be in \(0, 1\)"),
        ({"--data": "missing.csv"}, r"missing\.csv"),
        ({"--policy": "nowhere"}, r"policy directory .*nowhere not found"),
        ({"--obs": "x,x_dot"}, r"takes 3 observation columns"),
        ({"--reward": "rewrd"}, r"rewrd"),
        ({"--out": "j.csv"}, r"use a \.json file"),
        ({"--bootstrap": "-1"}, r"--bootstrap must be at least 0"),
    ],
)
def test_evaluate_policy_refuses_bad_input(fitted, table_policy, tmp_path, change, match):
    args = {"--data": str(fitted["csv"]), "--policy": str(table_policy), "--gamma": "0.9"}
    args["--out"] = str(tmp_path / "j.json")
    for k, v in change.items():
        args[k] = str(tmp_path / v) if k in ("--data", "--policy", "--out") else v
    res = invoke("evaluate-policy", *TINY, *[x for kv in args.items() for x in kv])  # the last one given wins
    assert_refused(res, match, tmp_path / "j.json", tmp_path / "j.csv")


def test_evaluate_policy_refuses_a_policy_of_other_observations(fitted, tmp_path):
    """A policy on the full state and a log of the partial view: the widths disagree."""
    save_policy(tmp_path / "full", QUALITIES["controller"])
    args = [
        "--data",
        fitted["csv"],
        "--policy",
        tmp_path / "full",
        "--gamma",
        "0.9",
        "--out",
        tmp_path / "j.json",
    ]
    res = invoke("evaluate-policy", *args, *MAPPING, *TINY)
    assert_refused(res, r"takes 4 observation columns", tmp_path / "j.json")


def test_plan_with_an_incumbent_keeps_it_or_replaces_it(fitted, table_policy, tmp_path):
    base = ["plan", "--data", fitted["csv"], "--model", fitted["model"], *TINY_FQE, "--eval-method", "fqe"]
    res = invoke(*base, "--out", tmp_path / "same", "--incumbent", table_policy)
    assert res.exit_code == 0, res.stderr
    kept = json.loads((tmp_path / "same" / "policy.json").read_text())["meta"]["deployment"]
    assert kept["kept"] == "incumbent"  # the same planner on the same data: not better beyond doubt
    assert kept["candidate"]["ci_low"] <= kept["incumbent"]["value"]
    np.testing.assert_array_equal(
        load_policy(tmp_path / "same").controller.table, load_policy(table_policy).controller.table
    )
    worst = load_policy(table_policy)
    worst.controller.table[:] = 0  # always push left
    save_policy(tmp_path / "left", worst)
    res = invoke(
        *base,
        "--method",
        "nfq",
        "--iterations",
        "5",
        "--out",
        tmp_path / "new",
        "--incumbent",
        tmp_path / "left",
    )
    assert res.exit_code == 0, res.stderr
    doc = json.loads((tmp_path / "new" / "policy.json").read_text())
    assert doc["controller"] == "network" and doc["meta"]["deployment"]["kept"] == "candidate"
    res = invoke(*base, "--out", tmp_path / "x", "--incumbent", tmp_path / "nowhere")
    assert_refused(res, r"not found", tmp_path / "x")


@pytest.fixture(scope="module")
def logged_choices_log(fitted, table_policy, tmp_path_factory):
    """The fitted log, its episodes' rows interleaved (sorted by time step: read back episode by episode),
    with a column "other" that holds the table policy's action at every row: another policy given only by
    its logged choices."""
    import pandas as pd

    policy = load_policy(table_policy)
    df = fitted["df"].sort_values(["t", "episode"], kind="stable").reset_index(drop=True)
    data = read_dataset(
        df, Columns(("x", "x_dot", "theta"), ("action",), "reward", "episode", "t", "terminal")
    )
    starts = np.zeros(data.transitions.n, bool)
    starts[data.transitions.episode_starts] = True
    labels = [data.action_labels[a] for a in data.transitions.action]
    states = policy.recall(data.transitions.obs, labels, starts)
    chosen = policy.logged_choices(data.transitions.obs, labels, starts, states=states)
    other = np.empty(len(df), object)
    other[data.rows] = [policy.action_labels[i] for i in chosen]
    df["other"] = pd.Series(other).astype(df["action"].dtype)
    path = tmp_path_factory.mktemp("logged") / "log.csv"
    df.to_csv(path, index=False)
    return path


def test_logged_choices_are_evaluated_as_the_policy_that_made_them(
    fitted, table_policy, logged_choices_log, tmp_path
):
    """--choices: the table policy's own actions in a column of the (shuffled) log, on the model's recall,
    give the estimate of the policy directory itself, to the last digit (same states, same actions)."""
    common = ["evaluate-policy", "--data", logged_choices_log, "--gamma", "0.9", *TINY_FQE]
    res = invoke(*common, "--method", "fqe", "--policy", table_policy, "--out", tmp_path / "policy.json")
    assert res.exit_code == 0, res.stderr
    # no --method: auto, which is fqe for logged choices
    res = invoke(*common, "--model", fitted["model"], "--choices", "other", "--out", tmp_path / "logged.json")
    assert res.exit_code == 0, res.stderr
    assert "estimate: fqe (auto: logged choices cannot act" in " ".join(res.stderr.split())
    by_policy = json.loads((tmp_path / "policy.json").read_text())
    logged = json.loads((tmp_path / "logged.json").read_text())
    assert logged["choices"] == "other" and "policy" not in logged and logged["method"] == "fqe"
    for key in ("value", "ci_low", "ci_high", "episodes", "transitions"):
        assert logged[key] == by_policy[key], key


@pytest.mark.parametrize(
    "extra, match",
    [
        (["--choices", "other"], r"--choices needs --model"),
        (["--choices", "other", "--model", "MODEL", "--method", "model"], r"--method fqe"),
        (["--choices", "nothing", "--model", "MODEL"], r"no column 'nothing'"),
        (["--choices", "theta", "--model", "MODEL"], r"a column the model reads"),
        (["--choices", "reward", "--model", "MODEL"], r"row \d+ holds .*not an action of the log"),
        (["--choices", "other", "--model", "MODEL", "--policy", "POLICY"], r"give --policy, or --choices"),
        ([], r"give --policy, or --choices"),
        (["--policy", "POLICY", "--model", "MODEL"], r"--model is for --choices"),
    ],
)
def test_logged_choices_refuse_bad_input(fitted, table_policy, logged_choices_log, tmp_path, extra, match):
    swap = {"MODEL": str(fitted["model"]), "POLICY": str(table_policy)}
    args = ["evaluate-policy", "--data", logged_choices_log, "--gamma", "0.9", "--out", tmp_path / "j.json"]
    res = invoke(*args, *TINY, *[swap.get(a, a) for a in extra])
    assert_refused(res, match, tmp_path / "j.json")


def test_evaluate_policy_sets_any_field_of_the_method(fitted, table_policy, tmp_path):
    """--set KEY=VALUE (or METHOD.KEY) over FQEConfig / ModelEvalConfig, after the options; bad keys and
    values refused in one line with nothing written."""
    args = ["evaluate-policy", "--data", fitted["csv"], "--policy", table_policy, "--gamma", "0.9", *TINY]
    res = invoke(*args, "--out", tmp_path / "a.json", "--set", "fqe.hidden=8", "--set", "learning_rate=0.002")
    assert res.exit_code == 0, res.stderr
    doc = json.loads((tmp_path / "a.json").read_text())
    assert doc["settings"]["hidden"] == [8] and doc["settings"]["learning_rate"] == 0.002
    res = invoke(*args, "--out", tmp_path / "b.json", "--set", "bootstrap=2")  # after --bootstrap 3
    assert res.exit_code == 0 and json.loads((tmp_path / "b.json").read_text())["replicates"] == 2
    for bad, match in [
        ("fqe.hiden=8", r"unknown setting 'fqe.hiden'; did you mean 'fqe.hidden'"),
        ("hidden=0", r"fqe.hidden must be positive"),
        ("model.lags=2", r"unknown setting 'fqe.model.lags'"),
    ]:
        res = invoke(*args, "--out", tmp_path / "c.json", "--set", bad)
        assert_refused(res, match, tmp_path / "c.json")
    model = ["--method", "model", "--model-steps", "20", "--set", "model.lags=0", "--set", "hidden=8"]
    res = invoke(*args, *model, "--out", tmp_path / "m.json")
    assert res.exit_code == 0, res.stderr
    settings = json.loads((tmp_path / "m.json").read_text())["settings"]
    assert settings["lags"] == 0 and settings["hidden"] == [8]  # the model method's own fields


def test_a_logged_policy_is_refused_by_the_model_method_before_any_fit(fitted, logged_choices_log):
    """Logged choices exist at the log's rows only: rolling them out through a model is refused at once
    (from Python as from the command line), never run on the wrong states."""
    from mpen.models.checkpoint import load_model
    from mpen.offpolicy import estimate, logged_policy
    from mpen.pipeline import read_for_model
    from mpen.rl.model_ope import ModelEvalConfig

    model = load_model(fitted["model"])
    data = read_for_model(logged_choices_log, model)
    import pandas as pd

    policy = logged_policy(model, data, pd.read_csv(logged_choices_log)["other"], "other")
    with pytest.raises(ValueError, match="cannot act on the model's simulated states"):
        estimate([policy], data, ModelEvalConfig(steps=1))
