"""The model-based floor: the least-squares linear model, the LQR gain against an independent Riccati
iteration, the discrete action rule in NumPy and JAX, the partial view's velocity features, and the two
conditions learning to balance on a small budget."""

from __future__ import annotations

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import TINY, TINY_PROTOCOL

from mpen.envs import cartpole
from mpen.experiments import agent as ag
from mpen.experiments.conditions import check_settings, run_condition
from mpen.experiments.conditions.floor import FORCES, velocity_projection
from mpen.experiments.config import ExperimentConfig, override
from mpen.experiments.presets import apply_preset
from mpen.experiments.protocol import ProtocolConfig, random_rollouts, raw_agents, stack_agents
from mpen.experiments.runner.rundir import LATER_DEFAULTS, trial_settings
from mpen.rl import lqr
from mpen.stages import lqr as lqr_stage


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
        got = lqr_stage.linear_action(
            jnp.asarray(gain), jnp.asarray(FORCES), jnp.float32(0.5), jnp.asarray(x)
        )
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


def affine_plant(rng, n=600):
    """Rows of a stable affine plant under random forces, with a read-out of its first two coordinates."""
    a = np.array([[0.95, 0.05, 0.0], [-0.1, 0.9, 0.02], [0.0, 0.03, 0.97]])
    b, c = np.array([0.0, 0.04, 0.01]), np.array([0.1, -0.05, 0.02])
    x, f = np.zeros((n + 1, 3)), rng.choice([-10.0, 0.0, 10.0], size=n)
    for t in range(n):
        x[t + 1] = a @ x[t] + b * f[t] + c
    return a, b, c, x, f


def test_affine_model_and_readout_recover_the_plant():
    rng = np.random.default_rng(2)
    a, b, c, x, f = affine_plant(rng)
    a_hat, b_hat, c_hat = lqr.fit_affine_model(x[:-1], f, x[1:], ridge=1e-12)
    np.testing.assert_allclose(a_hat, a, atol=1e-7)
    np.testing.assert_allclose(b_hat[:, 0], b, atol=1e-7)
    np.testing.assert_allclose(c_hat, c, atol=1e-7)
    out, out_bias = lqr.fit_readout(x, x[:, :2] @ np.array([[1.0, 2.0], [0.5, -1.0]]) + 3.0, ridge=1e-12)
    np.testing.assert_allclose(out[:, :2], [[1.0, 0.5], [2.0, -1.0]], atol=1e-6)
    np.testing.assert_allclose(out_bias, 3.0, atol=1e-6)


def test_output_error_refinement_finds_the_plant_from_a_wrong_start():
    """Rolled out from the learned state and compared with the observables, the refinement recovers an
    affine plant and its read-out from a perturbed start, up to the state's coordinates: the model's
    predictions of the observables are the plant's."""
    rng = np.random.default_rng(3)
    a, b, c, x, f = affine_plant(rng)
    y = x[:, :2] @ np.array([[1.0, 0.5], [2.0, -1.0]]) + np.array([3.0, -1.0])
    valid = np.ones(len(x), bool)
    valid[-1] = False
    model = (a + 0.02 * rng.normal(size=a.shape), b[:, None] * 1.3, c * 0.5)
    readout = lqr.fit_readout(x, y)
    (a_hat, b_hat, c_hat), (out, out_bias) = lqr.refine_output_error(
        x, np.r_[f, 0.0], y, valid, model, readout, horizon=8
    )
    s = x[:50].copy()
    for t in range(20):  # 20-step predictions of the observables from the true states
        s_true = x[t + 1 : t + 51]
        s = s @ a_hat.T + np.outer(f[t : t + 50], b_hat[:, 0]) + c_hat
        np.testing.assert_allclose(
            s @ out.T + out_bias,
            s_true[:, :2] @ np.array([[1.0, 0.5], [2.0, -1.0]]) + np.array([3.0, -1.0]),
            atol=1e-4,
        )
    assert lqr.rollout_starts(np.zeros(10, bool), 3, 100).size == 0  # no stretch to learn from
    assert len(lqr.rollout_starts(valid, 8, 100)) == 100  # at most that many, spread over the rows


def test_equilibrium_zeros_the_readout_of_an_affine_plant():
    a = np.array([[1.0, 0.02], [0.0, 0.98]])
    b, c = np.array([[0.0], [0.02]]), np.array([0.0, 0.01])
    out, out_bias = np.array([[1.0, 0.0]]), np.array([-0.3])  # the read-out is zero at x0 = 0.3
    x_star, f_star = lqr.equilibrium(a, b, c, out, out_bias, np.array([1.0]), 1e-6)
    np.testing.assert_allclose(a @ x_star + b[:, 0] * f_star + c, x_star, atol=1e-6)  # a steady state
    np.testing.assert_allclose(out @ x_star + out_bias, 0.0, atol=1e-4)
    np.testing.assert_allclose(f_star, -0.5, atol=1e-3)  # holds the drift c against the damping


@pytest.mark.parametrize("horizon", [1, 5])
def test_the_latent_regulator_acts_alike_in_any_linear_coordinates_of_the_state(horizon):
    """A learned state is the plant's state up to an unknown affine map: the regulator's force on the mapped
    state equals its force on the true state (cost on the observables, not on the coordinates)."""
    rec = random_rollouts([5], 2_000, "full")
    truth = rec["x"][0].astype(np.float64)
    records = {
        "x": truth,
        "x_next": rec["x_next"][0],
        "action": rec["action"][0],
        "terminal": rec["terminal"][0],
        "first": np.r_[True, rec["terminal"][0][:-1]],
        "obs": truth[:, :3],
    }
    cfg = lqr.LQRConfig(fit_horizon=horizon, ridge=1e-12)  # a ridge term acts unlike in other coordinates
    gain, bias = lqr.plan_latent(records, cfg, FORCES)
    rng = np.random.default_rng(4)
    m, shift = rng.normal(size=(4, 4)), rng.normal(size=4)
    mapped = {**records, "x": truth @ m.T + shift, "x_next": records["x_next"] @ m.T + shift}
    gain_m, bias_m = lqr.plan_latent(mapped, cfg, FORCES)
    force, force_m = -truth @ gain + bias, -mapped["x"] @ gain_m + bias_m
    tol = 1e-3 if horizon == 1 else 2e-2  # the refinement is an iterative fit, stopped at its tolerance
    np.testing.assert_allclose(force_m, force, rtol=tol, atol=tol * np.abs(force).max())
    true_gain = lqr.plan(records, dataclasses.replace(cfg, state_weights=(1.0, 1.0, 10.0, 1e-6)), FORCES)
    np.testing.assert_allclose(gain, true_gain, rtol=0.1, atol=1.5)  # the same regulator as on the truth


def test_bias_of_the_action_rule_numpy_and_jax():
    rng = np.random.default_rng(5)
    gain = rng.normal(size=4)
    for x, bias in zip(rng.normal(size=(100, 4)) * 0.3, rng.normal(size=100), strict=True):
        want = lqr.action(gain, x, FORCES, 0.5, bias)
        got = lqr_stage.linear_action(
            jnp.asarray(gain), jnp.asarray(FORCES), jnp.float32(0.5), jnp.asarray(x), jnp.float32(bias)
        )
        assert int(got) == want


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


def balanced_steps(gain, bias, runs=4, cap=3_000):
    """Greedy runs of the force ``-gain @ x + bias`` on the true state, from the task's starts."""
    spec = ag.AgentSpec("full", 0, False, controller="linear")
    agent = raw_agents(4, 1)[0] | {
        "gain": np.asarray(gain, np.float32),
        "bias": np.float32(bias),
        "forces": FORCES.astype(np.float32),
        "deadband": np.float32(0.5),
    }
    keys = jnp.stack([jax.random.split(jax.random.PRNGKey(9), runs)])
    return ag.evaluate(spec, stack_agents([agent]), keys, cap)[0]


def test_output_error_fit_balances_through_a_noisy_learned_state():
    """A learned state is the plant's state in unknown coordinates with an estimation error: here an affine
    map of the true state plus 10 % noise. Fitted to predict the observables (x, x_dot, angle) 5 steps
    ahead, the regulator built in those coordinates balances the plant from 2,000 random transitions (5
    steps instead of 10: a quarter of the refinement's time; 2 and 3 steps balance every run as well, the
    one-step fit none)."""
    rec = random_rollouts([6], 2_000, "full")
    truth = rec["x"][0].astype(np.float64)
    rng = np.random.default_rng(7)
    noisy = truth + 0.1 * truth.std(axis=0) * rng.normal(size=truth.shape)
    m, shift = rng.normal(size=(4, 4)), rng.normal(size=4)
    latent = noisy @ m.T + shift
    records = {
        "x": latent,
        "x_next": np.r_[latent[1:], latent[-1:]],
        "action": rec["action"][0],
        "terminal": rec["terminal"][0],
        "first": np.r_[True, rec["terminal"][0][:-1]],
        "obs": truth[:, :3],
    }
    gain, bias = lqr.plan_latent(records, lqr.LQRConfig(fit_horizon=5), FORCES)
    steps = balanced_steps(gain @ m, bias - gain @ shift)  # the same force, on the noiseless true state
    assert steps.min() == 3_000, steps
    gain, bias = lqr.plan_latent(records, lqr.LQRConfig(fit_horizon=1), FORCES)  # the one-step fit is biased
    assert balanced_steps(gain @ m, bias - gain @ shift).max() < 3_000  # by the noise of its regressors


def test_mpen_lqr_plans_first_on_the_networks_data_and_counts_it():
    """mpen-lqr's first plan comes before any online step (protocol.random_steps=0), on the network's own
    training transitions, which every curve point counts; a condition without such data is refused 0."""
    protocol = dataclasses.replace(TINY_PROTOCOL, random_steps=0, budget=400)
    cfg = dataclasses.replace(TINY, protocol=protocol, conditions=("mpen-lqr",), trials=2)
    check_settings(cfg)
    results = run_condition("mpen-lqr", [0, 1], cfg)  # the network of the other tiny MPEN conditions
    for r in results:
        assert [p["transitions"] for p in r.curve] == [0, 200, 400]
        assert [p["transitions_total"] for p in r.curve] == [600, 800, 1000]
        assert all(0 <= p["balanced_min"] <= p["balanced_mean"] <= protocol.eval_cap for p in r.curve)
    efficient = apply_preset(ExperimentConfig(), "efficient")
    check_settings(efficient)
    assert efficient.for_condition("mpen-lqr").protocol.random_steps == 0
    plain = override(efficient, "protocol.prior", "none")  # without the shared rows: nothing to plan on
    with pytest.raises(ValueError, match="random_steps=0"):
        check_settings(override(plain, "full-nfq:protocol.random_steps", "0"))
    with pytest.raises(ValueError, match="prior data"):
        run_condition("full-lqr", [3], override(cfg, "protocol.random_steps", "0"))
