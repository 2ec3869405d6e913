"""Model-predictive control (``mpen plan --method mpc``): the NumPy rollout against the JAX network, the
choice against a brute-force float64 loop, the candidate plans, the policy directory (round trip, every
size checked against the weights, tampered files refused), the batched decisions (predict, off-policy log,
cart-pole rollouts) against acting step by step, and the planner's refusals."""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_policy import CONFIGS, LABELS, NORM, OBS, csv_data, make_model, random_params, run_policy

from mpen.data.io import Columns
from mpen.data.simulate import balanced_steps, run_lengths
from mpen.deploy.mpc import MPCController, candidate_plans
from mpen.deploy.policy import (
    CONFIG,
    WEIGHTS,
    PolicyFileError,
    PolicyInputError,
    _connector,
    load_policy,
    save_policy,
)
from mpen.models import mpen as net
from mpen.models.checkpoint import MPENModel
from mpen.offpolicy import policy_log
from mpen.pipeline import plan
from mpen.stages.mpc import Settings

__all__ = ["csv_data"]  # the fixture, shared with test_policy


def two_member_model(name: str, labels=LABELS) -> MPENModel:
    """A model with two forecast members (random networks of seeds 0 and 1; the model's own is seed 0)."""
    cfg = CONFIGS[name]
    each = [random_params(cfg, s) for s in (0, 1)]
    stacked = jax.tree.map(lambda *v: np.stack(v), *each)
    cols = Columns(OBS, ("action",), "reward", "episode", "t", "terminal")
    return MPENModel(
        cfg, each[0], NORM, list(labels), (0.5, 2.0), {"columns": cols.to_dict()}, forecast_members=stacked
    )


@pytest.fixture(scope="module", params=list(CONFIGS))
def mpc_planned(request, csv_data):
    model = two_member_model(request.param)
    settings = Settings(candidates="both", gamma=0.9, members=True, pessimism=0.5, rest_action="none")
    return model, plan(model, csv_data, "mpc", settings)


def test_candidate_plans():
    np.testing.assert_array_equal(candidate_plans("held", 3, 2, None), [[0, 0], [1, 1], [2, 2]])
    np.testing.assert_array_equal(candidate_plans("nudge", 3, 3, 1), [[0, 1, 1], [1, 1, 1], [2, 1, 1]])
    both = candidate_plans("both", 3, 3, 1)  # resting throughout appears once
    np.testing.assert_array_equal(both, [[0, 0, 0], [1, 1, 1], [2, 2, 2], [0, 1, 1], [2, 1, 1]])
    np.testing.assert_array_equal(candidate_plans("both", 3, 1, 1), [[0], [1], [2]])
    with pytest.raises(ValueError, match="nudge, held, both"):
        candidate_plans("random", 3, 2, 1)


def test_forecasts_equal_the_jax_network_and_the_choice_a_float64_loop(mpc_planned, csv_data):
    model, policy = mpc_planned
    mpc = policy.controller
    assert mpc.n_members == 2 and mpc.horizon == model.config.future + 1 and len(mpc.plans) == 5
    t = csv_data.transitions
    labels = [LABELS[a] for a in t.action]
    windows = list(policy._windows(t.obs[:40], labels[:40], np.r_[True, np.zeros(39, bool)], 64))
    obs, prev, valid = windows[0]
    got = mpc.forecasts(obs, prev, valid)  # (M, N, C, H), reward units
    inputs = jnp.asarray(mpc.action_inputs[mpc.plans], jnp.float32)  # (C, H, A)
    for m in range(2):
        params = jax.tree.map(lambda v, m=m: jnp.asarray(v[m]), model.forecast_members)
        s0 = jax.vmap(net.encode, in_axes=(None, 0, 0, 0))(
            params, *(jnp.asarray(x, jnp.float32) for x in windows[0])
        )
        want = jax.vmap(
            lambda s, params=params: jax.vmap(net.rollout_rewards, in_axes=(None, None, 0))(params, s, inputs)
        )(s0)
        np.testing.assert_allclose(got[m], np.asarray(want) * 2.0 + 0.5, rtol=1e-4, atol=1e-4)

    def loop_scores(o, p, v):  # one window, one network, one plan at a time, in float64
        sums = np.zeros((2, len(mpc.plans)))
        for m in range(2):
            w = jax.tree.map(lambda x, m=m: np.asarray(x[m], np.float64), model.forecast_members)
            h = np.zeros(w["past"]["out"]["b"].shape[0])
            for k in range(len(o)):
                h = _connector(w["past"], np.r_[h, o[k], p[k], v[k]])
            s = _connector(w["bridge"], h) if "bridge" in w else h
            u0 = _connector(w["expand"], s) if "expand" in w else s
            for c, plan_ in enumerate(mpc.plans):
                u = u0
                for k, a_idx in enumerate(plan_):
                    a = np.eye(3)[a_idx]
                    x = np.r_[u, a]
                    r = (
                        np.tanh(x @ w["reward"]["hid"]["w"] + w["reward"]["hid"]["b"])
                        @ w["reward"]["out"]["w"]
                    )
                    r = (
                        r
                        + w["reward"]["out"]["b"]
                        + (x @ w["reward"]["lin"]["w"] if "lin" in w["reward"] else 0)
                    )
                    sums[m, c] += 0.9**k * (2.0 * r[0] + 0.5)
                    u = _connector(w["present" if k == 0 else "future"], x)
        return sums.mean(0) - 0.5 * sums.std(0)

    for i in (0, 1, 7, 39):
        want = loop_scores(obs[i], prev[i], valid[i])
        np.testing.assert_allclose(
            mpc.scores(obs[i : i + 1], prev[i : i + 1], valid[i : i + 1])[0], want, rtol=1e-9
        )
    # acting: the first action of the best plan of the window the filter holds
    _, chosen = run_policy(policy, t, LABELS)
    best = mpc.plans[np.argmax(mpc.scores(obs, prev, valid), axis=1), 0]
    assert chosen[:40] == [LABELS[i] for i in best]


def test_the_online_decision_is_the_deployable_controllers(mpc_planned, csv_data):
    """The JAX decision of the ``mpen-mpc`` condition (one network) chooses what the deployable NumPy
    controller chooses on the same windows, and the agent's "mpc" controller is that decision."""
    from mpen.experiments import agent as ag
    from mpen.models.planning import plan_action, plan_inputs, plan_scores

    model, policy = mpc_planned
    plans = candidate_plans("both", 3, model.config.future + 1, 1)
    weights = 0.9 ** np.arange(plans.shape[1])
    own = jax.tree.map(lambda v: np.asarray(v[:1], np.float64), policy.controller.members)  # member 0 alone
    numpy_mpc = MPCController(own, plans, weights, np.eye(3), reward_scale=(0.5, 2.0))
    t = csv_data.transitions
    labels = [LABELS[a] for a in t.action]
    (obs, prev, valid), *_ = policy._windows(t.obs[:40], labels[:40], np.r_[True, np.zeros(39, bool)], 64)
    params = jax.tree.map(lambda v: jnp.asarray(v[0]), model.forecast_members)
    s0 = jax.vmap(net.encode, in_axes=(None, 0, 0, 0))(
        params, *(jnp.asarray(x, jnp.float32) for x in (obs, prev, valid))
    )
    inputs, w = jnp.asarray(plan_inputs(plans, 3)), jnp.asarray(weights, jnp.float32)
    scores = jax.vmap(plan_scores, in_axes=(None, 0, None, None))(params, s0, inputs, w)
    # network units: the controller's scores are scale * score + offset * sum(weights)
    want = numpy_mpc.scores(obs, prev, valid)
    np.testing.assert_allclose(2.0 * np.asarray(scores) + 0.5 * weights.sum(), want, rtol=1e-4, atol=1e-4)
    jax_plans = jnp.asarray(plans, jnp.int32)
    chosen = jax.vmap(plan_action, in_axes=(None, 0, None, None, None))(params, s0, jax_plans, inputs, w)
    np.testing.assert_array_equal(np.asarray(chosen), numpy_mpc.choose(obs, prev, valid))
    top2 = np.sort(want, axis=1)[:, -2:]
    assert np.all(top2[:, 1] - top2[:, 0] > 1e-3), "the best plan wins by more than float32's error"
    spec = ag.AgentSpec("partial", model.config.past, True, controller="mpc")
    agent = {"mpen": params, "plans": jax_plans, "plan_inputs": inputs, "plan_weights": w}
    via_agent = jax.vmap(lambda x: ag.greedy(spec, agent, x))(s0)
    np.testing.assert_array_equal(np.asarray(via_agent), np.asarray(chosen))


def test_round_trip_batched_decisions_and_refusals(tmp_path, mpc_planned, csv_data):
    from safetensors.numpy import load_file, save_file

    _, policy = mpc_planned
    save_policy(tmp_path / "p", policy)
    back = load_policy(tmp_path / "p")
    assert back.kind == "mpc" and back.meta["method"] == "mpc" and back.controller.pessimism == 0.5
    t = csv_data.transitions
    labels = [LABELS[a] for a in t.action]
    _, acted = run_policy(back, t, LABELS)
    _, original = run_policy(policy, t, LABELS)
    assert acted == original
    starts = np.zeros(t.n, bool)
    starts[t.episode_starts] = True
    assert back.predict(t.obs, actions=labels, episode_starts=starts).tolist() == acted
    assert [LABELS[i] for i in policy_log(back, csv_data)["start_action"]] == [
        acted[i] for i in t.episode_starts
    ]
    with pytest.raises(PolicyInputError, match="recall window"):
        back.action_for_state(np.zeros(back.net.state_dim))

    doc = json.loads((tmp_path / "p" / CONFIG).read_text())
    tensors = load_file(str(tmp_path / "p" / WEIGHTS))
    bad_docs = {
        "members count": lambda d: d["mpc"].__setitem__("members", 3),
        "horizon": lambda d: d["mpc"].__setitem__("horizon", 2),
        "actions count": lambda d: d["mpc"].__setitem__("actions", 4),
        "plans count": lambda d: d["mpc"].__setitem__("plans", True),
        "pessimism text": lambda d: d["mpc"].__setitem__("pessimism", "high"),
        "negative pessimism": lambda d: d["mpc"].__setitem__("pessimism", -1.0),
        "zero scale": lambda d: d["mpc"].__setitem__("reward_scale", [0.0, 0.0]),
        "no settings": lambda d: d.pop("mpc"),
        "observation input": lambda d: d.__setitem__("controller_input", "state+observation"),
    }
    bad_weights = {
        "plan index": lambda w: w["mpc.plans"].__setitem__((0, 0), 3),
        "float plans": lambda w: w.__setitem__("mpc.plans", w["mpc.plans"].astype(np.float64)),
        "negative weight": lambda w: w["mpc.weights"].__setitem__(0, -1.0),
        "weights length": lambda w: w.__setitem__("mpc.weights", np.ones(2)),
        "NaN member": lambda w: w["mpc.members.future.out.w"].__setitem__((0, 0, 0), np.nan),
        "missing member part": lambda w: w.pop("mpc.members.present.out.b"),
        "member of another width": lambda w: w.__setitem__("mpc.members.future.out.b", np.zeros((2, 9))),
        "extra tensor": lambda w: w.__setitem__("mpc.evil", np.zeros(1)),
        "members disagree": lambda w: w.__setitem__("mpc.members.reward.out.b", np.zeros((3, 1))),
    }
    for name, change in [*bad_docs.items(), *bad_weights.items()]:
        d, w = json.loads(json.dumps(doc)), {k: v.copy() for k, v in tensors.items()}
        change(d) if name in bad_docs else change(w)
        (tmp_path / name).mkdir()
        save_file(w, str(tmp_path / name / WEIGHTS))
        (tmp_path / name / CONFIG).write_text(json.dumps(d))
        with pytest.raises(PolicyFileError, match="incomplete or invalid"):
            load_policy(tmp_path / name)


def test_cartpole_rollouts_of_an_mpc_policy_match_acting_one_by_one(csv_data):
    from mpen.data.io import read_dataset
    from mpen.data.simulate import simulate_cartpole

    model = two_member_model("merged-linear", labels=[0, 1, 2])
    df = simulate_cartpole(3, 0, max_steps=20, seed=0)
    policy = plan(model, read_dataset(df, model_columns()), "mpc", Settings(candidates="held", horizon=3))
    assert policy.controller.n_members == 1  # without members: the model's own network
    np.testing.assert_array_equal(run_lengths(policy, 3, 40, seed=5), balanced_steps(policy, 3, 40, seed=5))


def model_columns() -> Columns:
    return Columns(OBS, ("action",), "reward", "episode", "t", "terminal")


def test_planner_refusals(csv_data):
    plain = make_model("merged-linear")
    members = two_member_model("merged-linear")
    cases = [  # the settings refuse their own bad values, the planner what does not fit the model
        (plain, {}, "need the rest action among the labels"),
        (plain, {"rest_action": "up"}, "not one of the model's labels"),
        (plain, {"candidates": "held", "members": True}, "mpc.members needs a model fitted with restarts"),
        (members, {"candidates": "held", "pessimism": 1.0}, "mpc.pessimism needs members"),
        (members, {"candidates": "many"}, "candidates must be one of"),
        (members, {"candidates": "held", "gamma": 0.0}, r"gamma must be in \(0, 1\]"),
        (members, {"candidates": "held", "horizon": -1}, "horizon must be in"),
    ]
    for model, given, match in cases:
        with pytest.raises(ValueError, match=match):
            plan(model, csv_data, "mpc", Settings(**given))
    with pytest.raises(ValueError, match="plans must hold action indices"):
        MPCController(members.forecast_members, np.array([[3]]), np.ones(1), np.eye(3))
    with pytest.raises(ValueError, match="network steps a decision"):
        MPCController(members.forecast_members, np.zeros((100_000, 11), np.int64), np.ones(11), np.eye(3))


def test_the_default_rest_action_of_numeric_labels_is_the_middle_one():
    """Without --rest-action, nudge rests on the numeric label in the middle of the labels' range (the
    action without force, as lqr centres numeric labels); labels without one still need it named."""
    from types import SimpleNamespace

    from mpen.stages.mpc import rest_index

    for labels, want in (([0, 1, 2], 1), ([-1, 0, 1], 1), ([2, 0, 1], 2), ([0.0, 5.0, 7.0, 20.0], None)):
        model = SimpleNamespace(action_labels=labels)
        if want is None:
            with pytest.raises(ValueError, match="need the rest action among the labels"):
                rest_index(model, None, None)
        else:
            assert rest_index(model, None, None) == want
    for labels in ([0, 1], ["left", "none", "right"]):
        with pytest.raises(ValueError, match="need the rest action among the labels"):
            rest_index(SimpleNamespace(action_labels=labels), None, None)
    assert rest_index(SimpleNamespace(action_labels=[0, 1, 2]), None, "2") == 2  # a named one wins
