"""Planning for continuous actions on a discrete action set (the Industrial Benchmark, tiny): the set and the
nearest-action map against independent references, the deployed policy's 3-D actions in the env (table,
nfq, recurrent control, model-predictive control), the index-to-action round trip, and refusal of bad
action sets (policy.json, options)."""

from __future__ import annotations

import dataclasses
import itertools
import json
from pathlib import Path

import gymnasium
import jax
import numpy as np
import pytest
from typer.testing import CliRunner

import mpen
from mpen.cli import app
from mpen.data.io import Columns, read_dataset
from mpen.data.simulate import write_dataset
from mpen.data.simulate_ib import simulate_ib
from mpen.deploy.policy import (
    CONFIG,
    PolicyFileError,
    PolicyInputError,
    head_outputs,
    load_policy,
    save_policy,
)
from mpen.models.checkpoint import save_model
from mpen.models.rcnn import ControlConfig
from mpen.models.training import TrainConfig
from mpen.pipeline import fit, plan
from mpen.rl.nfq import NFQConfig
from mpen.rl.table import TableConfig
from mpen.stages.common import action_grid, nearest_action, recalled_states
from mpen.stages.mpc import Settings as MPCSettings
from mpen.stages.rcnn import _lead

OBS = ("p", "v", "g", "h", "f", "c")
ACT = ("delta_v", "delta_g", "delta_h")
COLS = Columns(OBS, ACT, "reward", "episode", "t")
COLUMNS = ["--obs", ",".join(OBS), "--action", ",".join(ACT), "--reward", "reward"]
COLUMNS += ["--episode", "episode", "--time", "t"]


def invoke(*args):
    return CliRunner().invoke(app, [str(a) for a in args])


@pytest.fixture(scope="module")
def ib(tmp_path_factory):
    base = tmp_path_factory.mktemp("ibplan")
    df = simulate_ib(4, 40, [10.0, 90.0], 0)
    write_dataset(base / "ib.csv", df)
    data = read_dataset(base / "ib.csv", COLS)
    model = fit(data, {"past": 2, "future": 2, "state_dim": 2}, TrainConfig(max_epochs=2, batch_size=64))
    save_model(base / "model", model)
    nfq = plan(model, data, "nfq", NFQConfig(iterations=2, steps=5), seed=0)
    table = plan(model, data, "fixed", TableConfig(bins=2, method="fixed"))
    seeing = plan(model, data, "nfq", NFQConfig(iterations=2, steps=5), seed=0, observation=True)
    rcnn = plan(model, data, "rcnn", ControlConfig(steps=5, batch_size=16), seed=0)
    save_policy(base / "rcnn", rcnn)
    save_policy(base / "mpc", plan(model, data, "mpc"))
    save_policy(base / "nfq", nfq)
    save_policy(base / "table", table)
    save_policy(base / "nfq-obs", seeing)
    return {"base": base, "df": df, "data": data, "model": model}


def test_action_grid_is_the_product_set_in_index_order():
    grid = action_grid([-1.0, 0.0, 1.0], 3)
    expected = np.array(list(itertools.product([-1.0, 0.0, 1.0], repeat=3)))
    np.testing.assert_array_equal(grid, expected)
    with pytest.raises(ValueError, match="distinct finite"):
        action_grid([0.0, 0.0], 2)
    with pytest.raises(ValueError, match="actions"):
        action_grid([0.0, 1.0], 10)  # 1,024 actions: more than MAX_ACTIONS


def test_nearest_action_is_per_dimension_rounding_on_a_grid():
    rng = np.random.default_rng(0)
    a = rng.uniform(-1, 1, (5000, 3))
    digits = np.rint(a).astype(int) + 1  # the nearest of -1, 0, 1 in every dimension
    np.testing.assert_array_equal(nearest_action(a, action_grid([-1.0, 0.0, 1.0], 3)), digits @ [9, 3, 1])
    # an arbitrary set: brute force over its rows
    aset = rng.normal(size=(7, 3))
    brute = [int(np.argmin([np.sum((x - r) ** 2) for r in aset])) for x in a[:300]]
    np.testing.assert_array_equal(nearest_action(a[:300], aset), brute)


@pytest.mark.parametrize("name", ["nfq", "table", "nfq-obs", "rcnn", "mpc"])
def test_deployed_policy_emits_valid_3d_actions_in_the_env(ib, name):
    policy = load_policy(ib["base"] / name)
    assert policy.action_labels is None and policy.n_actions == 27
    np.testing.assert_array_equal(policy.action_set, action_grid([-1.0, 0.0, 1.0], 3))
    assert json.loads((ib["base"] / name / CONFIG).read_text())["action_set"] == policy.action_set.tolist()
    env = gymnasium.make("mpen/IndustrialBenchmark-v0", setpoint=50)
    obs, _ = env.reset(seed=3)
    policy.reset()
    chosen = set()
    for _ in range(30):
        a = policy.act(obs)
        assert (
            isinstance(a, np.ndarray) and a.shape == (3,) and env.action_space.contains(a.astype(np.float32))
        )
        k = policy.action_index(a)
        np.testing.assert_array_equal(policy.action_set[k], a)
        if name in ("nfq", "rcnn"):  # the emitted action is the row of the largest output of the state
            assert k == int(np.argmax(head_outputs(policy.controller.head, policy.state)))
        elif name == "nfq-obs":  # ... of the state and the normalized observation
            x = np.r_[policy.state, (obs - policy.net.mean) / policy.net.std]
            assert k == int(np.argmax(head_outputs(policy.controller.head, x)))
        elif name == "mpc":  # ... the first action of the best plan: each action once, then (0, 0, 0)
            assert policy.controller.plans[:, 1:].tolist() == [[policy.action_index(np.zeros(3))] * 2] * 27
            w = policy._filter.window()
            assert k == int(np.argmax(policy.controller.scores(*(x[None] for x in w))[0]))
        else:
            assert k == int(policy.controller.table[policy.state_index])
        chosen.add(k)
        obs, *_ = env.step(a)
    # the index-to-action map round-trips for every action, and refuses others
    for k in range(policy.n_actions):
        assert policy.action_index(policy.action(k)) == k
    with pytest.raises(PolicyInputError, match="not in this policy's action set"):
        policy.action_index([0.5, 0.0, 0.0])
    with pytest.raises(PolicyInputError, match="this policy expects 3"):
        policy.action_index([1.0, 0.0])


@pytest.mark.parametrize("name", ["nfq", "nfq-obs", "mpc"])
def test_predict_with_logged_actions_equals_acting_row_by_row(ib, name):
    policy = load_policy(ib["base"] / name)
    ep = ib["df"][ib["df"].episode == 1]
    obs, acts = ep[list(OBS)].to_numpy(), ep[list(ACT)].to_numpy()
    batch = policy.predict(obs, actions=acts)
    assert batch.shape == (len(ep), 3)
    policy.reset()
    for t in range(len(ep)):
        np.testing.assert_array_equal(
            policy.act(obs[t], last_action=None if t == 0 else acts[t - 1]), batch[t]
        )
    # and the states behind it are the model's recall of the logged (continuous) actions
    states = recalled_states(ib["model"], ib["data"])[ib["data"].transitions.episode == 1]
    np.testing.assert_allclose(policy.state, states[-1], atol=1e-5)


def test_nfq_plans_every_logged_action_as_its_nearest(ib):
    policy = load_policy(ib["base"] / "nfq")
    logged = ib["df"].groupby("episode").head(39)[list(ACT)].to_numpy()  # rows with a successor
    counts = np.bincount((np.rint(logged).astype(int) + 1) @ [9, 3, 1], minlength=27)
    assert policy.meta["action_counts"] == counts.tolist()


def _edit(src: Path, dst: Path, change) -> Path:
    dst.mkdir()
    for f in src.iterdir():
        (dst / f.name).write_bytes(f.read_bytes())
    doc = json.loads((dst / CONFIG).read_text())
    change(doc)
    (dst / CONFIG).write_text(json.dumps(doc))
    return dst


BAD_SETS = {
    "short row": lambda d: d["action_set"].__setitem__(3, [1.0, 0.0]),
    "text": lambda d: d["action_set"].__setitem__(3, [1.0, "0", 0.0]),
    "bool": lambda d: d["action_set"].__setitem__(3, [True, 0.0, 0.0]),
    "duplicate": lambda d: d["action_set"].__setitem__(3, d["action_set"][4]),
    "one action": lambda d: d.__setitem__("action_set", [[0.0, 0.0, 0.0]]),
    "missing": lambda d: d.pop("action_set"),
    "not a list": lambda d: d.__setitem__("action_set", {"a": 1}),
    "fewer than outputs": lambda d: d["action_set"].pop(),
    "more than outputs": lambda d: d["action_set"].append([0.5, 0.5, 0.5]),
    "beside labels": lambda d: d.__setitem__("action_labels", [0, 1, 2]),
    "unknown input": lambda d: d.__setitem__("controller_input", "observation"),
    "input of another shape": lambda d: d.__setitem__(
        "controller_input", "state" if d.get("controller_input") else "state+observation"
    ),
}


@pytest.mark.parametrize("kind", list(BAD_SETS))
@pytest.mark.parametrize("name", ["nfq", "table", "nfq-obs", "rcnn", "mpc"])
def test_a_bad_action_set_is_refused(ib, tmp_path, name, kind):
    bad = _edit(ib["base"] / name, tmp_path / "bad", BAD_SETS[kind])
    with pytest.raises(PolicyFileError, match="incomplete or invalid"):
        load_policy(bad)


def test_cli_plans_continuous_actions_on_given_levels_and_refuses_bad_ones(ib, tmp_path):
    base = ib["base"]
    args = ["plan", "--data", base / "ib.csv", "--model", base / "model", *COLUMNS, "--method", "nfq"]
    args += ["--iterations", "2", "--steps", "5"]
    res = invoke(
        *args, "--action-levels", "-1,1", "--ensemble", "2", "--pessimism", "1", "--out", tmp_path / "p"
    )
    assert res.exit_code == 0, res.stderr
    policy = mpen.load_policy(tmp_path / "p")
    np.testing.assert_array_equal(policy.action_set, action_grid([-1.0, 1.0], 3))
    assert policy.controller.head["layers"]["l0"]["w"].shape[0] == 2 and policy.controller.head[
        "pessimism"
    ].tolist() == [1.0]
    refusals = {
        "outside": (["--action-levels", "-2,0,2"], "leaves the logged range"),
        "text": (["--action-levels", "-1,x"], "--action-levels expects comma-separated numbers"),
        "nan": (["--action-levels", "nan,1"], "finite numbers"),
        "rcnn outside": (["--method", "rcnn", "--action-levels", "-2,0,2"], "leaves the logged range"),
        "rcnn members": (
            ["--method", "rcnn", "--members"],
            "rcnn.members needs a model fitted with restarts",
        ),
        "nfq members": (["--members"], "--members: not an option of --method nfq"),
        "table sees no observation": (["--method", "fixed", "--with-observation"], "--with-observation: not"),
        "pessimism alone": (["--pessimism", "1"], "nfq.pessimism needs an ensemble"),
        "pessimism inf": (["--ensemble", "2", "--pessimism", "inf"], "--pessimism must be finite"),
        "mpc members": (["--method", "mpc", "--members"], "mpc.members needs a model fitted with restarts"),
        "mpc steps": (["--method", "mpc", "--steps", "3"], "--steps: not an option of --method mpc"),
        "mpc candidates": (["--method", "mpc", "--candidates", "all"], "candidates must be one of"),
        "mpc rest": (["--method", "mpc", "--rest-action", "0.5,0,0"], "is not in the action set"),
        "mpc rest text": (["--method", "mpc", "--rest-action", "zero"], "comma-separated numbers"),
        "mpc gamma": (["--method", "mpc", "--gamma", "1.5"], "--gamma must be in (0, 1]"),
    }
    for name, (extra, match) in refusals.items():
        cmd = (
            [*args[:-4], *extra]
            if name in ("rcnn outside", "rcnn members", "table sees no observation") or name.startswith("mpc")
            else [*args, *extra]
        )
        res = invoke(*cmd, "--out", tmp_path / name)
        assert res.exit_code == 2, (name, res.stderr)
        # one line names the problem (a note on the columns read may come before it), no traceback
        assert match in res.stderr.strip().splitlines()[-1] and "Traceback" not in res.stderr, (
            name,
            res.stderr,
        )
        assert not (tmp_path / name).exists()
    res = invoke(
        *args[:-4], "--method", "mpc", "--candidates", "held", "--horizon", "2", "--out", tmp_path / "m"
    )
    assert res.exit_code == 0, res.stderr
    assert "27 plans of 2 steps, scored by 1 network at every step" in res.stderr
    assert mpen.load_policy(tmp_path / "m").controller.plans.tolist() == [[k, k] for k in range(27)]


def test_rcnn_through_the_members_of_a_mean_forecast(ib):
    """rcnn with members: trained through every restart's network, acting on the kept one's state; refused
    for a model without members, and pessimism without members is refused."""
    data = ib["data"]
    two = fit(
        data,
        {"past": 2, "future": 2, "state_dim": 2},
        TrainConfig(max_epochs=2, batch_size=64),
        restarts=2,
        forecast="mean",
    )
    cc = ControlConfig(steps=5, batch_size=16, members=True, pessimism=1.0)
    policy = plan(two, data, "rcnn", cc, seed=0)
    assert policy.meta["rcnn"]["members"] and policy.meta["rcnn"]["pessimism"] == 1.0
    members = [jax.tree.map(lambda v, i=i: v[i], two.forecast_members) for i in range(2)]
    assert _lead(two.params, members) == two.meta["restarts"]["chosen"]  # the kept restart leads
    assert policy.act(ib["df"][list(OBS)].to_numpy()[0]).tolist() in policy.action_set.tolist()
    with pytest.raises(ValueError, match=r"rcnn\.members needs a model fitted with restarts"):
        plan(ib["model"], data, "rcnn", cc, seed=0)
    with pytest.raises(ValueError, match=r"rcnn\.pessimism needs members"):
        plan(two, data, "rcnn", ControlConfig(steps=5, pessimism=1.0), seed=0)
    # mpc through both networks, continuous actions: each network's forecasts are its own (the networks'
    # rollouts are checked against the JAX network in test_mpc), and the score is their mean less one sd
    mpc = plan(two, data, "mpc", MPCSettings(candidates="held", members=True, pessimism=1.0)).controller
    assert mpc.n_members == 2 and np.array_equal(mpc.action_inputs, policy.action_set)
    window = [np.asarray(x)[None] for x in (np.zeros((3, 6)), np.zeros((3, 3)), np.r_[0.0, 0.0, 1.0])]
    window[0][0, -1] = (ib["df"][list(OBS)].to_numpy()[0] - two.obs_normalizer.mean) / two.obs_normalizer.std
    sums = mpc.forecasts(*window)[:, 0].sum(-1)  # (M, C)
    for i in range(2):
        alone = dataclasses.replace(mpc, members=jax.tree.map(lambda v, i=i: v[i : i + 1], mpc.members))
        np.testing.assert_allclose(alone.forecasts(*window)[0, 0].sum(-1), sums[i], rtol=1e-12)
    assert not np.allclose(sums[0], sums[1])
    np.testing.assert_allclose(mpc.scores(*window)[0], sums.mean(0) - sums.std(0), rtol=1e-12)
