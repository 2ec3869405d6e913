"""The closed loop on a gymnasium plant (mpen.learn): its log against a plain rollout of the same env, the
counting of transitions, the recall carried across a re-plan, and the settings' checks."""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest

from mpen.learn import LearnConfig, Plant, PlantLog, learn, run_greedy
from mpen.registration import register_envs

register_envs()
ENV = "mpen/CartPolePO-v0"
SMALL = {"past": 3, "future": 4, "state_dim": 3, "hidden_dim": 8, "observation_weight": 0.1}


def test_plant_log_is_the_env_rollout():
    """The log holds, per row, the observation before the action, the action, its reward and terminal, and
    a new episode after a failure: the same as stepping a second env by hand with the same seed."""
    env, ref = gymnasium.make(ENV), gymnasium.make(ENV)
    log = PlantLog(["x", "x_dot", "theta"], ["action"], discrete=True)
    plant = Plant(env, log, seed=3)
    actions = np.random.default_rng(0).integers(0, 3, 400)
    for a in actions:
        plant.step(int(a))
    df = log.frame()
    obs, _ = ref.reset(seed=3)
    episode = t = 0
    for i, a in enumerate(actions):
        row = df.iloc[i]
        assert (row["episode"], row["t"], row["action"]) == (episode, t, a)
        np.testing.assert_allclose(row[["x", "x_dot", "theta"]].to_numpy(float), obs, rtol=0, atol=0)
        obs, reward, terminated, _, _ = ref.step(int(a))
        assert row["reward"] == reward and row["terminal"] == int(terminated)
        t += 1
        if terminated:
            obs, _ = ref.reset()
            episode, t = episode + 1, 0
    assert episode >= 3  # random actions fail often: the test crossed episode boundaries


@pytest.fixture(scope="module")
def short_run():
    cfg = LearnConfig(
        random=300, budget=500, replan_every=200, method="table", network=SMALL, max_epochs=2, seed=5
    )
    rows: list[dict] = []
    res = learn(gymnasium.make(ENV), cfg, progress=rows.append)
    return cfg, res, rows


def test_learn_counts_every_transition(short_run):
    """random + budget rows in the log; one history row per plan, its ``transitions`` the log's length at
    that plan (the last block is shorter: 500 = 200 + 200 + 100)."""
    cfg, res, rows = short_run
    assert len(res.log) == cfg.random + cfg.budget
    assert [r["transitions"] for r in res.history] == [300, 500, 700, 800]
    assert [r["online"] for r in res.history] == [0, 200, 400, 500]
    assert rows == res.history
    blocks = [r for r in res.history if "block_failures" in r]
    online_failures = res.log.iloc[cfg.random :]["terminal"].sum()
    assert sum(r["block_failures"] for r in blocks) == online_failures > 0
    assert all(r["block_failures"] == r["block_episodes_ended"] for r in blocks)  # no time limit here
    assert res.policy.kind == "table"


def test_learn_same_seed_same_log(short_run):
    cfg, res, _ = short_run
    again = learn(gymnasium.make(ENV), cfg)
    assert again.log.equals(res.log)


def test_recall_carried_across_a_replan(short_run):
    """After a re-plan mid-episode, the new policy's state equals the state of that policy recalling the
    whole episode from its start (the replayed tail fills its window as the episode did)."""
    _, res, _ = short_run
    log, policy = res.log, res.policy
    past = res.model.config.past
    lengths = log.groupby("episode").size()
    ep = int(lengths[lengths > past + 6].index[0])
    rows = log[log["episode"] == ep]
    obs = rows[["x", "x_dot", "theta"]].to_numpy()
    acts = rows["action"].to_numpy()
    whole = policy.recall(obs, acts)
    cut = past + 5  # the re-plan happens before row `cut` is acted on
    fresh = PlantLog(["x", "x_dot", "theta"], ["action"], discrete=True)
    for o, a in zip(obs[:cut], acts[:cut], strict=True):
        fresh.add(o, int(a), 0.0, False)
    policy.reset()
    last = None
    for o, a in fresh.tail(past + 2):
        policy.act(o, last)
        last = a
    policy.act(obs[cut], last)
    np.testing.assert_allclose(policy.state, whole[cut], rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize(
    "bad",
    [
        {"random": 0},
        {"budget": -1},
        {"replan_every": 0},
        {"epsilon": 1.5},
        {"retrain": "sometimes"},
        {"random": 10_000_000, "budget": 1},
        {"eval_runs": 1001},
    ],
)
def test_learn_config_refuses(bad):
    with pytest.raises(ValueError):
        LearnConfig(**bad)


def test_retrain_points_are_geometric():
    assert LearnConfig(random=2000, budget=8000).retrain_points() == [2000, 4000, 8000]
    assert LearnConfig(random=2000, budget=8000, retrain="never").retrain_points() == []


class _EndsAt:
    """A plant that ends its episode at step ``k``: terminated (a failure) or truncated (a time limit)."""

    def __init__(self, k: int, truncate: bool):
        self.k, self.truncate, self.t = k, truncate, 0

    def reset(self, seed=None):
        self.t = 0
        return np.zeros(1), {}

    def step(self, action):
        self.t += 1
        end = self.t >= self.k
        return np.zeros(1), 0.0, end and not self.truncate, end and self.truncate, {}


class _Still:
    def reset(self):
        pass

    def act(self, obs, last=None):
        return 0


@pytest.mark.parametrize(
    ("k", "truncate", "cap", "balanced"), [(5, False, 10, 4), (5, True, 10, 5), (5, False, 3, 3)]
)
def test_run_greedy_counts_balanced_steps(k, truncate, cap, balanced):
    """The failing step is not a balanced one, a truncated step is (as simulate.balanced_steps counts)."""
    assert run_greedy(_Still(), _EndsAt(k, truncate), runs=2, cap=cap, seed=0) == [balanced, balanced]


def test_eval_runs_need_a_second_plant():
    with pytest.raises(ValueError, match="eval_env"):
        learn(gymnasium.make(ENV), LearnConfig(eval_runs=1))


SMALL_CLI = ["--past", "3", "--future", "4", "--state-dim", "3", "--hidden-dim", "8", "--max-epochs", "2"]


def test_cli_learn_writes_a_run_directory(tmp_path):
    """`mpen learn`: the policy and model directories load, the log has every transition, the history one
    row per plan, learn.json the settings; the policy acts on the env's observation."""
    from typer.testing import CliRunner

    from mpen.cli import app
    from mpen.deploy.policy import load_policy
    from mpen.models.checkpoint import load_model

    out = tmp_path / "run"
    args = ["learn", "--env", ENV, "--out", str(out), "--method", "fixed", "--random", "300"]
    args += ["--budget", "300", "--replan-every", "150", "--eval-runs", "1", "--eval-cap", "50", *SMALL_CLI]
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 0, res.output
    assert "fitting the network, epoch 1 of at most 2" in res.output  # progress during every fit
    assert sorted(p.name for p in out.iterdir()) == sorted(
        ["history.csv", "history.png", "learn.json", "log.csv", "model", "policy"]
    )
    import json

    import pandas as pd

    doc = json.loads((out / "learn.json").read_text())
    assert doc["env"] == ENV and doc["transitions"] == 600 and doc["settings"]["method"] == "fixed"
    assert len(pd.read_csv(out / "log.csv")) == 600
    hist = pd.read_csv(out / "history.csv")
    assert hist["transitions"].tolist() == [300, 450, 600] and hist["eval_median"].notna().all()
    policy, model = load_policy(out / "policy"), load_model(out / "model")
    assert policy.obs_names == ["x", "x_dot", "theta"] and model.config.past == 3
    obs, _ = gymnasium.make(ENV).reset(seed=0)
    assert policy.act(obs) in (0, 1, 2)


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--env", "NoSuchEnv-v9"], "--env NoSuchEnv-v9"),
        (["--env", ENV, "--method", "fixed", "--regulate", "x=1"], "lqr option"),
        (["--env", ENV, "--env-kwargs", "[1, 2]"], "JSON object"),
        (["--env", ENV, "--env-kwargs", '{"distractors": -1}'], "--env"),
        (["--env", ENV, "--method", "nosuch"], "nosuch"),
        (["--env", ENV, "--regulate", "x=-1"], "regulate"),
        (["--env", ENV, "--epsilon", "2"], "epsilon"),
    ],
)
def test_cli_learn_refuses_in_one_line(tmp_path, extra, message):
    from typer.testing import CliRunner

    from mpen.cli import app

    out = tmp_path / "run"
    res = CliRunner().invoke(app, ["learn", "--out", str(out), *extra, *SMALL_CLI])
    assert res.exit_code == 2, res.output
    assert message in res.output and len(res.output.strip().splitlines()) == 1, res.output
    assert not out.exists() and list(tmp_path.iterdir()) == []


def test_cli_learn_refuses_a_non_empty_out(tmp_path):
    from typer.testing import CliRunner

    from mpen.cli import app

    (tmp_path / "keep.txt").write_text("mine")
    res = CliRunner().invoke(app, ["learn", "--env", ENV, "--out", str(tmp_path), *SMALL_CLI])
    assert res.exit_code == 2 and "not an empty directory" in res.output
    assert [p.name for p in tmp_path.iterdir()] == ["keep.txt"]


def test_cli_learn_sets_the_planners_and_the_networks_fields(tmp_path):
    """--set plan.KEY / METHOD.KEY / network.KEY: recorded in learn.json and used (the model's config)."""
    import json

    from typer.testing import CliRunner

    from mpen.cli import app
    from mpen.models.checkpoint import load_model

    out = tmp_path / "run"
    args = ["learn", "--env", ENV, "--out", str(out), "--method", "fixed", "--random", "200", "--budget", "0"]
    args += [*SMALL_CLI, "--set", "plan.min_count=3", "--set", "fixed.failure_prior=0.1"]
    args += ["--set", "network.mlp_hidden=6", "--set", "network.past=2"]  # after --past 3
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 0, res.output
    settings = json.loads((out / "learn.json").read_text())["settings"]
    assert settings["plan"] == {"min_count": 3, "failure_prior": 0.1}
    assert settings["network"]["mlp_hidden"] == 6 and settings["network"]["past"] == 2
    assert load_model(out / "model").config.past == 2


def test_cli_learn_preset_sets_the_planners_fields_under_the_options(tmp_path):
    """--preset NAME: the stage keys of mpen plan's (and reproduce's) preset, under --set."""
    import json

    from typer.testing import CliRunner

    from mpen.cli import app

    out = tmp_path / "run"
    args = ["learn", "--env", ENV, "--out", str(out), "--method", "fixed", "--random", "200", "--budget", "0"]
    args += [*SMALL_CLI, "--preset", "recommended", "--set", "plan.gamma=0.9"]
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 0, res.output
    info = json.loads((out / "learn.json").read_text())
    assert info["settings"]["plan"] == {"gamma": 0.9, "failure_prior": 0.2}
    assert info["preset"] == "recommended"


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--set", "gamma=0.9"], "use plan.KEY"),
        (["--set", "plan.min_cont=3"], "did you mean 'plan.min_count'"),
        (["--set", "plan.min_count=0"], "min_count must be >= 1"),
        (["--set", "network.obs_dim=3"], "the plant sets the network's sizes"),
        (["--set", "network.past=x"], "setting 'network.past' expects an int"),
    ],
)
def test_cli_learn_refuses_bad_settings_in_one_line(tmp_path, extra, message):
    from typer.testing import CliRunner

    from mpen.cli import app

    out = tmp_path / "run"
    args = ["learn", "--env", ENV, "--out", str(out), "--method", "fixed", *extra, *SMALL_CLI]
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 2, res.output
    assert message in res.output and len(res.output.strip().splitlines()) == 1, res.output
    assert not out.exists() and list(tmp_path.iterdir()) == []
