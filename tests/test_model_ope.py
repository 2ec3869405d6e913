"""Model-based off-policy evaluation (`mpen.rl.model_ope`, `mpen evaluate-policy --method model`): the
model's input windows against a loop, rollouts through an exact model against the policy stepped by hand
in float64, the estimate against the simulator's truth on a small case, and the command line."""

from __future__ import annotations

import dataclasses
import json

import jax.numpy as jnp
import numpy as np
import pytest
from conftest import assert_refused, invoke
from scipy.stats import spearmanr
from test_offpolicy import FULL, QUALITIES, full_log

from mpen.data.io import Columns, DataError, read_dataset
from mpen.data.simulate import discounted_return, run_lengths, simulate_cartpole
from mpen.offpolicy import choose, evaluate_with_model, model_log, policy_to_log_actions
from mpen.rl import model_ope as mo

TINY = ["--bootstrap", "2", "--model-steps", "300", "--method", "model"]


def test_windows_hold_the_earlier_rows_and_nothing_before_an_episode():
    rng = np.random.default_rng(0)
    first = np.array([1, 0, 0, 0, 1, 0, 1, 0, 0], bool)
    log = mo.Log(rng.normal(size=(9, 2)), rng.integers(0, 3, 9), np.zeros(9), np.zeros(9, bool), first, 3)
    cfg = mo.ModelEvalConfig(lags=2)
    z, a, valid = mo.log_windows(log, log.obs, cfg.lags)
    ep = np.cumsum(first) - 1
    for i in range(9):
        for j, k in enumerate((2, 1, 0)):  # oldest first
            ok = i - k >= 0 and ep[i - k] == ep[i]
            assert valid[i, j] == ok
            np.testing.assert_array_equal(z[i, j], log.obs[i - k] if ok else 0.0)
            np.testing.assert_array_equal(a[i, j], np.eye(3)[log.action[i - k]] if ok else 0.0)
    x = mo.features(z, a, valid)
    assert x.shape == (9, 3 * 2 + 3 * 3 + 2)
    assert log.has_next.tolist() == [1, 1, 1, 0, 1, 0, 1, 1, 0]


def exact_model(cfg: mo.ModelEvalConfig, a_now: np.ndarray, a_prev: np.ndarray, b: np.ndarray, c: np.ndarray):
    """A fitted model whose network is the linear system z' = z + A z + A1 z_prev + B a (one lag), reward
    c . z and a failure probability of 1 / (1 + e^3) per step, in unit scalings."""
    zdim, n_act = a_now.shape[0], b.shape[1]
    n_in = 2 * zdim + 2 * n_act + 1
    w = np.zeros((n_in, zdim + 2))
    w[zdim : 2 * zdim, :zdim] = a_now.T  # the current row (the window is oldest first)
    w[:zdim, :zdim] = a_prev.T
    w[2 * zdim + n_act : 2 * zdim + 2 * n_act, :zdim] = b.T  # the action applied now
    w[zdim : 2 * zdim, zdim] = c
    net = mo._init(mo.jax.random.PRNGKey(0), n_in, zdim + 2, cfg.hidden)
    net["out"] = {"w": jnp.zeros_like(net["out"]["w"]), "b": jnp.zeros(zdim + 2).at[-1].set(-3.0)}
    net["skip"] = {"w": jnp.asarray(w, jnp.float32)}
    nets = mo.jax.tree.map(lambda v: v[None], net)
    ones, zeros = np.ones(zdim), np.zeros(zdim)
    return mo.Fitted(cfg, nets, np.ones((1, 3), np.int64), zeros, ones, ones, 0.0, 1.0, n_act, zdim)


def test_rollouts_through_an_exact_model_are_the_policy_stepped_by_hand():
    """The batched closed loop (the policy's own windows, the model's lagged inputs, the action mapping,
    discount and survival) against the deployable policy's act() on the same linear system in float64."""
    rng = np.random.default_rng(1)
    zdim = 4
    a_now = 0.05 * rng.normal(size=(zdim, zdim))
    a_prev = 0.02 * rng.normal(size=(zdim, zdim))
    b = 0.05 * rng.normal(size=(zdim, 3))
    c = rng.normal(size=zdim)
    cfg = mo.ModelEvalConfig(gamma=0.9, lags=1, horizon=60)
    fitted = exact_model(cfg, a_now, a_prev, b, c)
    policy = QUALITIES["weak angular velocity gain"]
    to_model = np.array([2, 0, 1])  # the log's action order differs from the policy's
    starts = rng.normal(scale=0.5, size=(3, zdim))
    got = mo.rollout_values(fitted, starts, policy, to_model)
    survive = 1.0 - 1.0 / (1.0 + np.exp(3.0))
    for e, s0 in enumerate(starts):
        policy.reset()
        z, z_prev, last, value = s0.astype(np.float64), None, None, 0.0
        for t in range(cfg.horizon):
            action = policy.act(z, last)
            i = policy.action_index(action)
            value += cfg.gamma**t * survive**t * float(c @ z)
            step = a_now @ z + (a_prev @ z_prev if z_prev is not None else 0.0) + b[:, to_model[i]]
            z_prev, z, last = z, z + step, action
        assert got[0, e] == pytest.approx(value, rel=1e-4, abs=1e-4)


def test_model_estimates_cover_the_truth_and_rank_the_policies():
    """The small truth check of test_offpolicy, by rollouts through models of the log instead of FQE."""
    gamma, cap = 0.95, 300
    log = full_log(40, 20, seed=5)
    cfg = mo.ModelEvalConfig(gamma=gamma, bootstrap=3, steps=4000, batch_size=128)
    res = evaluate_with_model(list(QUALITIES.values()), log, cfg, seed=0)
    truth = [
        discounted_return(run_lengths(p, 100, cap, 7, "full"), gamma, cap).mean() for p in QUALITIES.values()
    ]
    inside = [r["ci_low"] - 0.02 <= t <= r["ci_high"] + 0.02 for r, t in zip(res, truth, strict=True)]
    assert sum(inside) >= 3, (res, truth)
    rho = spearmanr([r["value"] for r in res], truth).statistic
    assert rho >= 0.8 - 1e-9, (res, truth)
    assert all(r["episodes"] == 60 and r["method"] == "model" and r["replicates"] == 3 for r in res)
    assert all(-1.0 <= r["ci_low"] <= r["ci_high"] <= 0.0 for r in res)
    # the choice needs only the sign of a large difference: 500 steps (a quarter of 2,000) still put the
    # controller at 0.0 on [0, 0] and always-left near -0.6, so keeping always-left still fails
    quick = mo.ModelEvalConfig(gamma=gamma, bootstrap=2, steps=500, batch_size=128)
    _, record = choose(QUALITIES["always left"], QUALITIES["controller"], log, quick)
    assert record["kept"] == "candidate" and record["candidate"]["method"] == "model"


def test_a_model_of_the_log_refuses_what_it_cannot_know():
    df = simulate_cartpole(5, 0, 0.3, 50, 0, "full")
    df = df[df["action"] != 2]  # the log never pushes right
    log = read_dataset(df, Columns(FULL, ("action",), "reward", "episode", "t", "terminal"))
    with pytest.raises(DataError, match="never takes the action 2"):
        evaluate_with_model([QUALITIES["controller"]], log, mo.ModelEvalConfig(steps=5, bootstrap=0))
    with pytest.raises(ValueError, match=r"model\.lags must be at least 0"):
        mo.ModelEvalConfig(lags=-1)
    one_row = mo.Log(np.zeros((1, 4)), np.zeros(1, int), np.zeros(1), np.zeros(1, bool), np.ones(1, bool), 3)
    with pytest.raises(ValueError, match="at least two rows"):
        mo.fit(mo.ModelEvalConfig(steps=5), one_row)
    whole = full_log(3, 0, seed=1)
    assert model_log(whole, 3).n_actions == 3
    policy = QUALITIES["controller"]
    to_log = policy_to_log_actions(policy, whole)  # the policy's action i is the log's to_log[i]
    assert [whole.action_labels[j] for j in to_log] == policy.action_labels


def test_evaluate_policy_by_a_model_of_the_log(fitted, table_policy, tmp_path):
    args = ["evaluate-policy", "--data", fitted["csv"], "--policy", table_policy, "--gamma", "0.9", *TINY]
    out = tmp_path / "j.json"
    res = invoke(*args, "--out", out)
    assert res.exit_code == 0, res.stderr
    doc = json.loads(out.read_text())
    assert doc["method"] == "model" and doc["replicates"] == 2 and doc["outside"] is None
    assert doc["settings"]["steps"] == 300 and doc["settings"]["lags"] == 1
    assert -1.0 <= doc["ci_low"] <= doc["ci_high"] <= 0.0 and -1.0 <= doc["value"] <= 0.0
    assert "feasible values" not in res.stderr
    again = tmp_path / "k.json"
    invoke(*args, "--out", again)
    assert json.loads(again.read_text())["value"] == doc["value"]  # same seed, same estimate
    halted = tmp_path / "h.json"  # a tight support: the rollouts halt, the estimate can only fall
    assert invoke(*args, "--set", "model.halt=0.01", "--out", halted).exit_code == 0
    h = json.loads(halted.read_text())
    assert h["settings"]["halt"] == 0.01 and doc["settings"]["halt"] == mo.ModelEvalConfig().halt
    assert h["value"] <= doc["value"] and h["value"] == pytest.approx(-1.0, abs=0.05)  # halted at once
    for change, match in (
        (["--method", "mc"], r"must be one of auto, fqe, model"),
        (["--model-steps", "0"], r"--model-steps must be at least 1"),
        (["--features", "state+obs"], r"--features is fitted Q evaluation's \(--method fqe\)"),
        (["--model-lags", "-1"], r"--model-lags must be at least 0"),
        (["--set", "model.halt=-1"], r"model\.halt must be a finite number >= 0"),
    ):
        res = invoke(*args, *change, "--out", tmp_path / "x.json")
        assert_refused(res, match, tmp_path / "x.json")


def test_the_default_estimate_of_a_policy_is_the_model_method_halting_off_the_log(
    fitted, table_policy, tmp_path
):
    """No --method (evaluate-policy) or --eval-method (plan --incumbent): auto, the model method for a policy
    directory, its rollouts halting off the log's support by default, said in one line; as --method model."""
    quick = ["--bootstrap", "2", "--model-steps", "300"]
    args = ["evaluate-policy", "--data", fitted["csv"], "--policy", table_policy, "--gamma", "0.9", *quick]
    res = invoke(*args, "--out", tmp_path / "auto.json")
    assert res.exit_code == 0, res.stderr
    said = " ".join(res.stderr.split())
    default = mo.ModelEvalConfig().halt
    assert default > 0, "the default estimate halts off the log"
    assert "estimate: model (auto: the policy is rolled out through one-step models of the log)" in said
    assert f"rollouts halt {default:g} support radii off the log" in said
    assert "one-step models of the log, then the rollouts" in said  # its progress (stderr not a terminal)
    auto = json.loads((tmp_path / "auto.json").read_text())
    assert auto["method"] == "model" and auto["settings"]["halt"] == default
    assert invoke(*args, "--method", "model", "--out", tmp_path / "model.json").exit_code == 0
    assert json.loads((tmp_path / "model.json").read_text())["value"] == auto["value"]
    base = ["plan", "--data", fitted["csv"], "--model", fitted["model"], "--out", tmp_path / "same", *quick]
    res = invoke(*base, "--incumbent", table_policy)
    assert res.exit_code == 0, res.stderr
    assert "--incumbent estimate: model (auto" in " ".join(res.stderr.split())
    record = json.loads((tmp_path / "same" / "policy.json").read_text())["meta"]["deployment"]
    assert record["candidate"]["method"] == "model" and record["settings"]["halt"] == default


def test_plan_with_an_incumbent_by_a_model_of_the_log(fitted, table_policy, tmp_path):
    base = ["plan", "--data", fitted["csv"], "--model", fitted["model"], "--out", tmp_path / "same"]
    quick = ["--eval-method", "model", "--bootstrap", "2", "--model-steps", "300"]
    res = invoke(*base, "--incumbent", table_policy, *quick)
    assert res.exit_code == 0, res.stderr
    record = json.loads((tmp_path / "same" / "policy.json").read_text())["meta"]["deployment"]
    assert record["kept"] == "incumbent" and record["candidate"]["method"] == "model"


def test_a_rollout_that_leaves_the_log_halts_at_the_lowest_value():
    """model.halt: the halted rollouts against the policy stepped by hand with a brute-force nearest logged
    row of the action taken (the support radius: the 99th percentile of the logged rows' distances to their
    nearest same-action neighbour); the rows a policy never leaves keep the plain rollout's value."""
    rng = np.random.default_rng(2)
    zdim = 4
    a_now = 0.08 * rng.normal(size=(zdim, zdim))
    a_prev = np.zeros((zdim, zdim))
    b = 0.3 * rng.normal(size=(zdim, 3))
    c = rng.normal(size=zdim)
    starts = rng.normal(scale=0.5, size=(3, zdim))
    n = 300  # the log: rows near the starts, every action, so the rollouts start inside and drift out
    log_obs = starts[rng.integers(0, 3, n)] + 0.3 * rng.normal(size=(n, zdim))
    first = np.r_[True, np.zeros(n - 1, bool)]
    log = mo.Log(log_obs, rng.integers(0, 3, n), np.zeros(n), np.zeros(n, bool), first, 3)
    policy = QUALITIES["weak angular velocity gain"]
    to_model = np.array([2, 0, 1])
    survive = 1.0 - 1.0 / (1.0 + np.exp(3.0))
    low = -1.5
    counts = []  # per halt, the halting step of every rollout
    for halt in (0.5, 2.0, 16.0):
        cfg = mo.ModelEvalConfig(gamma=0.9, lags=1, horizon=40, halt=halt)
        fitted = exact_model(cfg, a_now, a_prev, b, c)
        sup = mo.support(fitted, log, low)
        for a in range(3):
            rows = log_obs[log.action == a]
            d = np.linalg.norm(rows[:, None] - rows[None], axis=2) + np.diag(np.full(len(rows), np.inf))
            assert sup.radius[a] == pytest.approx(np.quantile(d.min(1), mo.SUPPORT_QUANTILE))
        got = mo.rollout_values(fitted, starts, policy, to_model, sup)
        halted = []
        for e, s0 in enumerate(starts):
            policy.reset()
            z, last, value = s0.astype(np.float64), None, 0.0
            for t in range(cfg.horizon):
                action = policy.act(z, last)
                j = to_model[policy.action_index(action)]
                nearest = np.linalg.norm(log_obs[log.action == j] - z, axis=1).min()
                if nearest > halt * sup.radius[j]:
                    value += cfg.gamma**t * survive**t * low
                    halted.append(t)
                    break
                value += cfg.gamma**t * survive**t * float(c @ z)
                z, last = z + a_now @ z + b[:, j], action
            assert got[0, e] == pytest.approx(value, rel=1e-4, abs=1e-4), (halt, e)
        counts.append(halted)
    steps = np.array(counts)  # (halts, starts): the step at which each rollout halted
    assert steps.shape == (3, 3) and (steps[0] >= 1).all(), "the starts lie inside the log's support"
    assert (np.diff(steps, axis=0) >= 0).all() and steps[-1].min() > steps[0].max(), "wider, later"
    far = mo.ModelEvalConfig(gamma=0.9, lags=1, horizon=40, halt=1e9)
    fitted = exact_model(far, a_now, a_prev, b, c)
    np.testing.assert_array_equal(
        mo.rollout_values(fitted, starts, policy, to_model, mo.support(fitted, log, low)),
        mo.rollout_values(fitted, starts, policy, to_model),
    )


def test_one_pass_over_several_halts_equals_each_halt_alone():
    """rollout_values_by_halt steps the policy and the models once for every halt; each halt's values are
    those of rollout_values with that halt alone, to the last digit, also where the halts stop at different
    steps (every rollout halted early at 0.5, none at 0; a horizon long enough for the 1e-9 stop)."""
    rng = np.random.default_rng(4)
    zdim = 4
    a_now = 0.08 * rng.normal(size=(zdim, zdim))
    b = 0.3 * rng.normal(size=(zdim, 3))
    c = rng.normal(size=zdim)
    starts = rng.normal(scale=0.5, size=(3, zdim))
    n = 300
    log_obs = starts[rng.integers(0, 3, n)] + 0.3 * rng.normal(size=(n, zdim))
    first = np.r_[True, np.zeros(n - 1, bool)]
    log = mo.Log(log_obs, rng.integers(0, 3, n), np.zeros(n), np.zeros(n, bool), first, 3)
    policy = QUALITIES["weak angular velocity gain"]
    to_model = np.array([2, 0, 1])
    halts = [0.0, 0.5, 2.0, 16.0]
    cfg = mo.ModelEvalConfig(gamma=0.9, lags=1, horizon=400)
    fitted = exact_model(cfg, a_now, np.zeros((zdim, zdim)), b, c)
    sup = mo.support(fitted, log, -1.5)
    together = mo.rollout_values_by_halt(fitted, starts, policy, to_model, halts, sup)
    assert together.shape == (4, 1, 3)
    for h, got in zip(halts, together, strict=True):
        alone = mo.rollout_values(
            fitted, starts, policy, to_model, dataclasses.replace(sup, halt=h) if h else None
        )
        np.testing.assert_array_equal(got, alone)
    assert len({tuple(v.ravel()) for v in together}) == 4, "every halt counts the rollouts differently"
    with pytest.raises(ValueError, match="needs the log's support"):
        mo.rollout_values_by_halt(fitted, starts, policy, to_model, [1.0])


def test_the_model_method_reports_its_fit_then_every_rollout_step():
    """progress(done, total) of evaluate_with_model: the models' Adam steps, then each policy's rollout
    steps (a rollout that ends early jumps to its end), one total throughout, and the same estimates with
    or without it."""
    log = full_log(10, 5, seed=3)
    cfg = mo.ModelEvalConfig(gamma=0.9, steps=30, bootstrap=1, horizon=25)
    policies = [QUALITIES["controller"], QUALITIES["always left"]]
    seen: list[tuple[int, int]] = []
    reported = evaluate_with_model(policies, log, cfg, progress=lambda k, n: seen.append((k, n)))
    total = cfg.steps + 2 * cfg.n_steps
    assert {n for _, n in seen} == {total}
    done = [k for k, _ in seen]
    assert done == sorted(done) and done[-1] == total
    assert len(set(done)) == len(done), "each count once (a plain-line bar prints its last line per call)"
    assert cfg.steps in done and cfg.steps + cfg.n_steps in done  # the fit's end, the first policy's end
    quiet = evaluate_with_model(policies, log, cfg)
    assert [r["value"] for r in reported] == [r["value"] for r in quiet]
