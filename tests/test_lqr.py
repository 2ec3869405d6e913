"""The model-based floor: the least-squares linear model, the LQR gain against an independent Riccati
iteration, the discrete action rule in NumPy and JAX, the partial view's velocity features, and the two
conditions learning to balance on a small budget."""

from __future__ import annotations

import dataclasses
import json

import jax.numpy as jnp
import numpy as np
import pytest

from mpen.envs import cartpole
from mpen.experiments import agent as ag
from mpen.experiments.conditions import run_condition
from mpen.experiments.conditions.floor import FORCES, velocity_projection
from mpen.experiments.config import ExperimentConfig, override
from mpen.experiments.protocol import ProtocolConfig, random_rollouts
from mpen.experiments.runner.rundir import LATER_DEFAULTS, trial_settings
from mpen.rl import lqr


def test_fit_linear_model_recovers_a_linear_plant():
    rng = np.random.default_rng(0)
    a = np.array([[1.0, 0.02], [0.3, 0.99]])
    b = np.array([[0.0], [0.05]])
    x = rng.normal(size=(400, 2))
    f = rng.choice([-10.0, 0.0, 10.0], size=400)
    a_hat, b_hat = lqr.fit_linear_model(x, f, x @ a.T + f[:, None] @ b.T, ridge=1e-12)
    np.testing.assert_allclose(a_hat, a, atol=1e-8)
    np.testing.assert_allclose(b_hat, b, atol=1e-8)


def riccati_by_iteration(a, b, q, r, steps=20_000):
    """The LQR gain by iterating the Riccati difference equation to its fixed point (an independent route)."""
    p = q.copy()
    for _ in range(steps):
        k = np.linalg.solve(r + b.T @ p @ b, b.T @ p @ a)
        p = q + a.T @ p @ (a - b @ k)
    return k[0]


def test_lqr_gain_equals_the_riccati_iteration_and_stabilizes():
    a = np.array([[1.0, 0.02, 0, 0], [0, 1.0, -0.014, 0], [0, 0, 1.0, 0.02], [0, 0, 0.31, 1.0]])
    b = np.array([[0.0], [0.02], [0.0], [-0.03]])
    q, r = np.diag([1.0, 1.0, 10.0, 1.0]), 0.01
    k = lqr.lqr_gain(a, b, q, r)
    np.testing.assert_allclose(k, riccati_by_iteration(a, b, q, np.array([[r]])), rtol=1e-6)
    assert np.max(np.abs(np.linalg.eigvals(a - b @ k[None, :]))) < 1
    assert lqr.lqr_gain(np.eye(2) * 1.5, np.zeros((2, 1)), np.eye(2), r) is None  # not stabilizable


def test_action_rule_numpy_and_jax_agree():
    rng = np.random.default_rng(1)
    gain = rng.normal(size=4)
    for x in rng.normal(size=(200, 4)) * 0.3:
        want = lqr.action(gain, x, FORCES, 0.5)
        got = ag.linear_action(jnp.asarray(gain), jnp.asarray(FORCES), jnp.float32(0.5), jnp.asarray(x))
        assert int(got) == want
    assert lqr.action(gain, np.zeros(4), FORCES, 0.5) == 1  # no force inside the dead band


def test_velocity_features_of_the_partial_view():
    spec = ag.AgentSpec("partial", 1, False, controller="linear", stack=2)
    mean, proj = velocity_projection()
    agent = {"mean": np.zeros(3), "std": np.ones(3), "stack_mean": mean, "stack_proj": proj}
    rec = random_rollouts([4], 300)
    obs, action = rec["obs"][0], rec["action"][0]
    first = np.r_[True, rec["terminal"][0][:-1]]
    stacked = {k: jnp.asarray(v)[None] for k, v in agent.items()}
    x = np.asarray(ag.replay_features(spec, stacked, obs[None], action[None], first[None]))[0]
    tau = cartpole.DEFAULT_PARAMS.tau
    later = np.flatnonzero(~first)
    np.testing.assert_allclose(x[:, :3], obs, rtol=1e-6)
    np.testing.assert_allclose(x[later, 3], (obs[later, 2] - obs[later - 1, 2]) / tau, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(x[later, 4], FORCES[action[later - 1]])
    np.testing.assert_allclose(x[first, 4], 0.0)


def test_settings_and_run_identity():
    base = ExperimentConfig()
    assert LATER_DEFAULTS["lqr"] == json.loads(json.dumps(base.to_dict()["lqr"]))  # as run.json has it
    assert "lqr" not in trial_settings(base)  # run directories from before the floor existed resume
    cfg = override(base, "lqr.state_weights", "1,1,20,1")
    assert cfg.lqr.state_weights == (1.0, 1.0, 20.0, 1.0)
    with pytest.raises(ValueError, match=r"lqr\.deadband"):
        override(base, "lqr.deadband", "-1")


@pytest.mark.slow
@pytest.mark.parametrize("condition", ["full-lqr", "observed-lqr"])
def test_the_floor_balances_after_two_thousand_transitions(condition):
    """From 1,000 random transitions and 1,000 of its own, the linear model's regulator balances every run
    to the cap, with or without the pole's velocity observed."""
    protocol = ProtocolConfig(
        budget=3_000, random_steps=1_000, replan_every=1_000, eval_runs=3, eval_cap=5_000
    )
    cfg = dataclasses.replace(ExperimentConfig(), protocol=protocol, conditions=(condition,), trials=2)
    results = run_condition(condition, [11, 12], cfg)
    for r in results:
        assert r.solved_at is not None and r.solved_at <= 2_000, [p["balanced_min"] for p in r.curve]
        assert r.curve[-1]["balanced_min"] == 5_000
