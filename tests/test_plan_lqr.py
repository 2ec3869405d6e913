"""`mpen plan --method lqr`: the linear-regulator controller of the deployable policy acts as the
experiments' agent rule, saves and loads with the policy directory's checks; a regulator planned on a log of
random actions through a fitted MPEN balances the partially observed cart-pole far longer than no force or
random actions, and the same regulator comes out for the action labels and for forces in newtons; the
regulated columns and set-points; the CLI's refusals (one line, nothing written)."""

from __future__ import annotations

import functools
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd
import pytest
from conftest import MAPPING, assert_refused, invoke

import mpen
from mpen.data.io import Columns
from mpen.data.simulate import RandomPolicy, balanced_steps, simulate_cartpole, write_dataset
from mpen.data.windows import Normalizer
from mpen.deploy.policy import (
    WEIGHTS,
    LinearController,
    Policy,
    PolicyFileError,
    RecallNet,
    load_policy,
    save_policy,
)
from mpen.models.checkpoint import MPENModel, save_model
from mpen.models.mpen import MPENConfig, init_params
from mpen.stages import lqr as lqr_stage

OBS = ("x", "x_dot", "theta")
CART_POLE_COST = "x=1,x_dot=1,theta=10"  # the experiments' lqr.observation_weights


def random_params(cfg: MPENConfig, seed: int) -> dict:
    """Random weights of the network's shapes (traced, not initialized: no compilation)."""
    shapes = jax.eval_shape(lambda: init_params(jax.random.PRNGKey(0), cfg))
    rng = np.random.default_rng(seed)
    return jax.tree.map(lambda x: (0.5 * rng.normal(size=x.shape)).astype(np.float32), shapes)


@functools.cache
def random_model(labels: tuple, seed: int = 0, state_dim: int = 3) -> MPENModel:
    """An MPEN of random weights with action labels ``labels`` (cached: JAX's initialization is slow)."""
    cfg = MPENConfig(obs_dim=3, action_dim=len(labels), past=3, future=3, state_dim=state_dim)
    params = random_params(cfg, seed)
    norm = Normalizer(np.zeros(3), np.array([0.3, 0.4, 0.08]))
    cols = Columns(OBS, ("action",), "reward", "episode", "t", "terminal")
    return MPENModel(cfg, params, norm, list(labels), meta={"columns": cols.to_dict()})


def lqr_policy(model: MPENModel, controller: LinearController) -> Policy:
    return Policy(
        net=RecallNet.from_model(model), action_labels=list(model.action_labels), obs_names=list(OBS),
        controller=controller, meta={"method": "lqr"},
    )  # fmt: skip


RULE = jax.jit(
    jax.vmap(lqr_stage.linear_action, in_axes=(None, None, None, 0, None))
)  # the agent's, per state


@pytest.mark.parametrize("forces", [(-10.0, 0.0, 10.0), (3.0, -1.0, 0.0, 0.5), (-0.5, 0.5)])
def test_the_policy_acts_as_the_agents_linear_action(forces):
    """Random gains, biases, dead bands and states: the NumPy controller and the policy's state rule pick
    the action of the experiments' JAX rule (u near 0 or near the dead band left out: float32 there)."""
    rng = np.random.default_rng(len(forces))
    f = np.asarray(forces)
    model = random_model(tuple(range(len(f))), state_dim=4)
    checked, seen = 0, set()
    for _ in range(20):
        gain, bias = rng.normal(size=4) * rng.uniform(0.1, 10), float(rng.normal() * 3)
        deadband = float(rng.choice([0.0, rng.uniform(0.01, 3.0)]))
        reg = LinearController(gain=gain, bias=bias, forces=f, deadband=deadband)
        policy = lqr_policy(model, reg)
        states = rng.normal(size=(50, 4)) * rng.uniform(0.1, 3)
        u = bias - states @ gain
        clear = (np.abs(u) > 1e-4) & (np.abs(np.abs(u) - deadband) > 1e-4)
        want = np.asarray(
            RULE(jnp.asarray(gain, jnp.float32), jnp.asarray(f, jnp.float32), jnp.float32(deadband),
                 jnp.asarray(states, jnp.float32), jnp.float32(bias))
        )  # fmt: skip
        got = policy.action_indices(states)
        np.testing.assert_array_equal(got[clear], want[clear])
        one = [policy.action_index(policy.action_for_state(s)) for s in states]
        np.testing.assert_array_equal(np.asarray(one)[clear], want[clear])
        checked += int(clear.sum())
        seen |= set(got.tolist())
    reachable = {int(np.argmax(f)), int(np.argmin(f)), int(np.argmin(np.abs(f)))}
    assert checked > 900 and seen == reachable  # the pushes and the action nearest no force


def test_round_trip_and_act_on_the_recalled_state(tmp_path):
    model = random_model(("left", "none", "right"), seed=1)
    forces = np.array([-10.0, 0.0, 10.0])
    reg = LinearController(gain=np.array([2.0, -1.0, 0.5]), bias=0.3, forces=forces, deadband=0.5)
    policy = lqr_policy(model, reg)
    save_policy(tmp_path / "p", policy)
    back = load_policy(tmp_path / "p")
    doc = json.loads((tmp_path / "p" / "policy.json").read_text())
    assert back.kind == doc["controller"] == "lqr"
    np.testing.assert_array_equal(back.controller.gain, reg.gain)
    np.testing.assert_array_equal(back.controller.forces, reg.forces)
    assert (back.controller.bias, back.controller.deadband) == (reg.bias, reg.deadband)
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(60, 3)) * [0.3, 0.4, 0.08]
    acts = rng.choice(["left", "none", "right"], size=60)
    np.testing.assert_array_equal(back.predict(obs, acts), policy.predict(obs, acts))
    back.reset()
    for z in obs[:10]:  # act: the rule on the state the policy recalled
        label = back.act(z)
        u = reg.bias - back.state @ reg.gain
        assert label == ("none" if abs(u) < 0.5 else "right" if u > 0 else "left")


def _tamper(path: Path, kind: str) -> None:
    from safetensors.numpy import load_file, save_file

    t = load_file(str(path / WEIGHTS))
    doc = json.loads((path / "policy.json").read_text())
    if kind == "gain-shape":
        t["lqr.gain"] = np.zeros(7)
    elif kind == "oversized-forces":
        t["lqr.forces"] = np.arange(5000.0)
    elif kind == "nan-bias":
        t["lqr.bias"] = np.array([np.nan])
    elif kind == "inf-gain":
        t["lqr.gain"] = np.array([1.0, np.inf, 0.0])
    elif kind == "negative-deadband":
        t["lqr.deadband"] = np.array([-1.0])
    elif kind == "same-forces":
        t["lqr.forces"] = np.array([1.0, 1.0, 2.0])
    elif kind == "missing-gain":
        del t["lqr.gain"]
    elif kind == "extra-tensor":
        t["lqr.other"] = np.zeros(2)
    elif kind == "no-labels":
        doc["action_labels"] = None
        doc["action_set"] = [[-1.0, 0.0, 1.0], [0.0, 1.0, 0.0]]
    save_file(t, str(path / WEIGHTS))
    (path / "policy.json").write_text(json.dumps(doc))


TAMPERED = {
    "gain-shape": "lqr.gain has shape",
    "oversized-forces": "lqr.forces has shape",
    "nan-bias": "lqr.bias holds NaN or inf",
    "inf-gain": "lqr.gain holds NaN or inf",
    "negative-deadband": "dead band must be >= 0",
    "same-forces": "action values must be distinct",
    "missing-gain": "weights lack 'lqr.gain'",
    "extra-tensor": "unexpected lqr weights",
    "no-labels": "among action labels",
}


@pytest.mark.parametrize("kind", list(TAMPERED))
def test_load_refuses_a_damaged_lqr_policy(tmp_path, kind):
    model = random_model((0, 1, 2))
    reg = LinearController(gain=np.ones(3), bias=0.0, forces=np.array([-1.0, 0.0, 1.0]), deadband=0.05)
    save_policy(tmp_path / "p", lqr_policy(model, reg))
    _tamper(tmp_path / "p", kind)
    with pytest.raises(PolicyFileError, match=TAMPERED[kind]) as info:
        load_policy(tmp_path / "p")
    assert "\n" not in str(info.value)


def test_load_refuses_weights_beyond_the_size_limit(tmp_path, monkeypatch):
    model = random_model((0, 1, 2))
    reg = LinearController(gain=np.ones(3), bias=0.0, forces=np.array([-1.0, 0.0, 1.0]), deadband=0.0)
    save_policy(tmp_path / "p", lqr_policy(model, reg))
    monkeypatch.setattr("mpen.deploy.policy.MAX_WEIGHTS_BYTES", 100)
    with pytest.raises(PolicyFileError, match=r"has \d+ bytes; the limit is 100"):
        load_policy(tmp_path / "p")


# --------------------------------------------------------------------------------------------------------
# end to end: simulate, fit, plan --method lqr, run the policy on the plant

CAP, RUNS = 2_000, 10


class NoForce:
    """The middle action (no force) at every step: the plant left to itself."""

    def reset(self) -> None:
        pass

    def act(self, observation, last_action=None) -> int:
        return 1


def balanced(policy, runs: int = RUNS, seed: int = 7) -> list[int]:
    """Balanced steps per run of ``policy`` on the partially observed cart-pole, from the same fresh starts
    for every policy."""
    return balanced_steps(policy, runs, CAP, seed=seed).tolist()


# about 2,100 rows of random actions; an MPEN 24 wide with the observation head (as mpen-lqr's), on fewer lags
# and epochs than the defaults for the test's time; seeds 0, 1 and 2 all balance (median 300 to 2,000 steps)
EPISODES, SEED = 90, 0
NET = ["--hidden-dim", 24, "--observation-weight", 0.1, "--past", 5, "--future", 10, "--max-epochs", 60]


@pytest.fixture(scope="module")
def cart_pole(tmp_path_factory) -> dict:
    """A log of random actions on the partially observed cart-pole and an MPEN fitted on it by `mpen fit`."""
    base = tmp_path_factory.mktemp("lqr")
    df = simulate_cartpole(EPISODES, 0, max_steps=500, seed=SEED)
    write_dataset(base / "log.csv", df)
    res = invoke("fit", "--data", base / "log.csv", *MAPPING, *NET, "--seed", SEED, "--out", base / "model")
    assert res.exit_code == 0, (res.stdout, res.stderr, res.exception)
    return {"dir": base, "csv": base / "log.csv", "model": base / "model", "rows": len(df)}


@pytest.mark.slow
def test_planned_regulator_balances_far_longer_than_no_force(cart_pole):
    out = cart_pole["dir"] / "policy"
    res = invoke(
        "plan", "--data", cart_pole["csv"], "--model", cart_pole["model"], "--out", out, "--method", "lqr",
        "--regulate", CART_POLE_COST,
    )  # fmt: skip
    assert res.exit_code == 0, (res.stdout, res.stderr, res.exception)
    assert "lqr policy in" in res.stderr
    policy = mpen.load_policy(out)
    meta = policy.meta
    assert policy.kind == "lqr" and meta["stabilizing"] and meta["closed_loop_radius"] < 1
    assert meta["lqr"]["regulate"] == {"x": 1.0, "x_dot": 1.0, "theta": 10.0}
    assert meta["lqr"]["action_values"] == {"0": -1.0, "1": 0.0, "2": 1.0}
    assert meta["rows"] == cart_pole["rows"]
    steps, idle, rand = balanced(policy), balanced(NoForce()), balanced(RandomPolicy(0))
    print(f"lqr policy: {sorted(steps)}; no force: {sorted(idle)}; random: {sorted(rand)}")
    # measured on these starts: median 303.5 (XLA's default compilation) and 266 (the suite's fast
    # compilation of scripts/test, whose network differs in its last bits), no force 42.5: a regulator that
    # pushes the wrong way fails within about 20 steps
    assert np.median(steps) > 3 * max(np.median(idle), np.median(rand))
    assert np.min(steps) > max(np.max(idle), np.max(rand))


def test_the_scale_of_the_action_values_does_not_change_the_regulator(cart_pole):
    """Labels 0, 1, 2 (values -1, 0, 1) and the values -10, 0, 10: the same regulator in other units (the
    fit runs in gaps between values), so the same choices on every row of the log (one-step fits: fast)."""
    policies = []
    for name, values in (("labels", ()), ("newtons", ("--action-values", "0=-10,1=0,2=10"))):
        out = cart_pole["dir"] / name
        res = invoke(
            "plan", "--data", cart_pole["csv"], "--model", cart_pole["model"], "--out", out,
            "--method", "lqr", "--fit-horizon", 1, "--regulate", CART_POLE_COST, *values,
        )  # fmt: skip
        assert res.exit_code == 0, (res.stdout, res.stderr, res.exception)
        policies.append(mpen.load_policy(out))
    unit, newton = policies
    np.testing.assert_allclose(newton.controller.gain, 10 * unit.controller.gain, rtol=1e-9)
    np.testing.assert_array_equal(newton.controller.forces, [-10.0, 0.0, 10.0])
    assert newton.controller.deadband == pytest.approx(10 * unit.controller.deadband) == pytest.approx(0.5)
    df = pd.read_csv(cart_pole["csv"])
    starts = df["episode"].ne(df["episode"].shift()).to_numpy()
    choices = [p.logged_choices(df[list(OBS)].to_numpy(), df["action"].to_numpy(), starts) for p in policies]
    np.testing.assert_array_equal(*choices)
    assert len(np.unique(choices[0])) >= 2


def _string_label_model(tmp_path: Path) -> tuple[Path, Path]:
    """A log with action labels left/none/right and a (random) model of them."""
    df = simulate_cartpole(6, 0, max_steps=60, seed=3)
    df["action"] = np.asarray(["left", "none", "right"], dtype=object)[df["action"].to_numpy()]
    write_dataset(tmp_path / "log.csv", df)
    save_model(tmp_path / "model", random_model(("left", "none", "right")))
    return tmp_path / "log.csv", tmp_path / "model"


VALUES = ("--action-values", "left=-1,none=0,right=1")
REFUSALS = {
    "labels": ((), r"action labels \(left, none, right\) are not numbers: give each its input value"),
    "values": (("--action-values", "left=-1,none=0"), "needs a value for every action label; 'right'"),
    "column": (
        (*VALUES, "--regulate", "x=1,angle=10"),
        r"'angle' is not an observation column of the model \(x, x_dot, theta\)",
    ),
    "horizon": ((*VALUES, "--fit-horizon", 101), r"--fit-horizon\) must be in \[1, 100\], got 101"),
    "weight": ((*VALUES, "--regulate", "x=one"), "--regulate: x=one is not a number"),
    "option": (("--gamma", 0.9), "--gamma: not an option of --method lqr"),
}


@pytest.mark.parametrize("case", list(REFUSALS))
def test_cli_refusals_write_nothing(tmp_path, case):
    options, match = REFUSALS[case]
    log, model = _string_label_model(tmp_path)
    out = tmp_path / "policy"
    res = invoke("plan", "--data", log, "--model", model, "--out", out, "--method", "lqr", *options)
    assert_refused(res, match, out)


def test_no_stabilizing_regulator_is_refused_and_writes_nothing(tmp_path, monkeypatch):
    log, model = _string_label_model(tmp_path)
    monkeypatch.setattr("mpen.rl.lqr.lqr_gain", lambda *a: None)  # as where the Riccati equation has none
    out = tmp_path / "policy"
    res = invoke("plan", "--data", log, "--model", model, "--out", out, "--method", "lqr",
                 *VALUES, "--fit-horizon", 1)  # fmt: skip
    assert_refused(res, "no stabilizing regulator", out, after_work=True)


def test_continuous_models_are_refused(tmp_path):
    cfg = MPENConfig(obs_dim=3, action_dim=1, past=3, future=3, state_dim=3)
    params = random_params(cfg, 0)
    norm = Normalizer(np.zeros(3), np.ones(3))
    cols = Columns(OBS, ("force",), "reward", "episode", "t", "terminal")
    save_model(tmp_path / "model", MPENModel(cfg, params, norm, None, meta={"columns": cols.to_dict()}))
    df = simulate_cartpole(4, 0, max_steps=40, seed=0)
    df["force"] = df["action"].astype(float) - 1.0
    write_dataset(tmp_path / "log.csv", df.drop(columns="action"))
    out = tmp_path / "policy"
    res = invoke("plan", "--data", tmp_path / "log.csv", "--model", tmp_path / "model", "--out", out,
                 "--method", "lqr")  # fmt: skip
    assert_refused(res, "--method lqr plans discrete actions only", out)


def test_regulated_columns_weights_and_setpoints():
    from mpen.stages.lqr import Settings, regulated

    cols = ["x", "x_dot", "theta"]
    idx, w, target = regulated(Settings(regulate="theta=10,x=1", setpoint="x=0.5"), cols)
    assert idx.tolist() == [2, 0] and w.tolist() == [10.0, 1.0] and target.tolist() == [0.0, 0.5]
    idx, w, target = regulated(Settings(), cols)  # every column, weight 1, set-point 0
    assert idx.tolist() == [0, 1, 2] and w.tolist() == [1.0] * 3 and target.tolist() == [0.0] * 3
    with pytest.raises(ValueError, match="--setpoint x_dot: the column is not regulated"):
        regulated(Settings(regulate="x=1", setpoint="x_dot=1"), cols)
    with pytest.raises(ValueError, match="--regulate names 'x' twice"):
        regulated(Settings(regulate="x=1,x=2"), cols)
    with pytest.raises(ValueError, match="not all 0"):
        regulated(Settings(regulate="x=0,theta=0"), cols)
