"""The closed loop on a plant a user brings: a gymnasium environment (or anything with its ``reset`` and
``step``) from random data to a deployed policy, by the same steps as the library's commands.

    result = learn(gymnasium.make("mpen/CartPolePO-v0"), LearnConfig(method="lqr", plan={...}))
    save_policy("policy/", result.policy)

1. ``random`` transitions of uniformly random actions; an MPEN is fitted to them (:func:`mpen.pipeline.fit`,
   with the observation head: ``network``);
2. then in blocks of ``replan_every`` transitions: plan a policy on every transition so far
   (:func:`mpen.pipeline.plan`, ``method`` with its ``plan`` settings), act with it on the plant
   (epsilon-greedy), and append what happened; the network is fitted again, on all data, after
   ``retrain`` blocks (geometric: after the online transitions reach ``random``, 2 ``random``, 4 ...).

Every transition the plant makes counts (``transitions`` in the history: random and online). An episode
goes on across a re-plan: the new policy first reads the episode's last rows, so its recall window is what
the old one saw. With ``eval_runs`` > 0, each block's policy is also run greedily on a second instance of
the plant (``eval_env``) from fresh starts, capped at ``eval_cap`` steps: a test, not data.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pandas as pd

from mpen.deploy.limits import MAX_INTEGER_OPTION, MAX_LEARN_TRANSITIONS

RETRAIN = ("geometric", "never")


@dataclass(frozen=True)
class LearnConfig:
    """The closed loop's data, planner and schedule."""

    random: int = 2_000  # random-action transitions before the first plan (the network's first data)
    budget: int = 8_000  # online transitions after them
    replan_every: int = 1_000  # online transitions per block (one policy each)
    epsilon: float = 0.15  # random-action probability while acting
    method: str = "lqr"  # the planner (mpen plan --method)
    plan: Mapping[str, Any] = field(default_factory=dict)  # its settings (Settings fields)
    network: Mapping[str, Any] = field(
        default_factory=lambda: {"hidden_dim": 24, "observation_weight": 0.1}
    )  # MPENConfig fields of the fit
    max_epochs: int = 150  # epoch cap of every fit
    retrain: str = "geometric"  # fit the network again on all data: "geometric" or "never"
    eval_runs: int = 0  # greedy test runs per block on eval_env (0: none)
    eval_cap: int = 10_000  # steps of a test run at most
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("random", "replan_every", "max_epochs", "eval_cap"):
            if not 1 <= getattr(self, name) <= MAX_INTEGER_OPTION:
                raise ValueError(f"{name} must be at least 1, got {getattr(self, name)}")
        if not 0 <= self.budget <= MAX_INTEGER_OPTION or not 0 <= self.eval_runs <= 1_000:
            raise ValueError("budget must be at least 0 and eval_runs in 0..1000")
        if self.random + self.budget > MAX_LEARN_TRANSITIONS:
            raise ValueError(f"random + budget must be at most {MAX_LEARN_TRANSITIONS:,} transitions")
        if not 0.0 <= self.epsilon <= 1.0:
            raise ValueError(f"epsilon must be in [0, 1], got {self.epsilon}")
        if self.retrain not in RETRAIN:
            raise ValueError(f"retrain must be one of {', '.join(RETRAIN)}, got {self.retrain!r}")
        if not 0 <= self.seed <= MAX_INTEGER_OPTION:
            raise ValueError(f"seed must be in 0..{MAX_INTEGER_OPTION}, got {self.seed}")

    def retrain_points(self) -> list[int]:
        """The online transition counts after which the network is fitted again."""
        if self.retrain == "never":
            return []
        out, at = [], self.random
        while at <= self.budget:
            out.append(at)
            at *= 2
        return out


@dataclass
class LearnResult:
    """The last policy and model, every transition (``log``, the columns of a file `mpen fit` reads) and
    one row per block (``history``)."""

    policy: Any
    model: Any
    log: pd.DataFrame
    history: list[dict]


class PlantLog:
    """The plant's transitions as rows: episode, t, one column per observable, action, reward, terminal."""

    def __init__(self, obs_names: list[str], action_names: list[str], discrete: bool) -> None:
        self.obs_names, self.action_names, self.discrete = obs_names, action_names, discrete
        self.rows: list[tuple] = []
        self.episode = 0
        self.t = 0

    def add(self, obs: np.ndarray, action: Any, reward: float, terminal: bool) -> None:
        act = (action,) if self.discrete else tuple(np.asarray(action, np.float64).reshape(-1).tolist())
        self.rows.append(
            (self.episode, self.t, *np.asarray(obs, np.float64).tolist(), *act, reward, terminal)
        )
        self.t += 1

    def new_episode(self) -> None:
        if self.t:
            self.episode += 1
        self.t = 0

    def frame(self) -> pd.DataFrame:
        cols = ["episode", "t", *self.obs_names, *self.action_names, "reward", "terminal"]
        df = pd.DataFrame(self.rows, columns=cols)
        df["terminal"] = df["terminal"].astype(int)
        return df

    def tail(self, n: int) -> list[tuple]:
        """The current episode's last ``n`` rows (observation, action)."""
        z = len(self.obs_names)
        rows = self.rows[len(self.rows) - min(self.t, n) :]
        if self.discrete:
            return [(np.array(r[2 : 2 + z]), r[2 + z]) for r in rows]
        return [(np.array(r[2 : 2 + z]), np.array(r[2 + z : -2])) for r in rows]


def plant_spaces(env: Any) -> tuple[list[str], list[str], int | None]:
    """Observation column names, action column names and the number of discrete actions (None: continuous)."""
    import gymnasium

    obs_space, act_space = env.observation_space, env.action_space
    if not isinstance(obs_space, gymnasium.spaces.Box) or len(obs_space.shape) != 1:
        raise ValueError(f"the plant's observations must be a 1-D Box, got {obs_space}")
    names = getattr(env.unwrapped, "observation_names", None)
    z = obs_space.shape[0]
    obs_names = list(names) if names is not None and len(names) == z else [f"o{i}" for i in range(z)]
    if isinstance(act_space, gymnasium.spaces.Discrete):
        return obs_names, ["action"], int(act_space.n)
    if isinstance(act_space, gymnasium.spaces.Box) and len(act_space.shape) == 1:
        return obs_names, [f"a{i}" for i in range(act_space.shape[0])], None
    raise ValueError(f"the plant's actions must be Discrete or a 1-D Box, got {act_space}")


class Plant:
    """The plant's episodes as one stream: ``step(choose)`` acts once and logs it, starting a new episode
    after a failure or truncation."""

    def __init__(self, env: Any, log: PlantLog, seed: int) -> None:
        self.env, self.log = env, log
        self.obs, _ = env.reset(seed=seed)
        self.fresh = True  # the next step is an episode's first

    def step(self, action: Any) -> bool:
        """Apply ``action``; True when the episode ended with it."""
        obs, reward, terminated, truncated, _ = self.env.step(action)
        self.log.add(self.obs, action, float(reward), bool(terminated))
        self.fresh = False
        if terminated or truncated:
            self.log.new_episode()
            self.obs, _ = self.env.reset()
            self.fresh = True
            return True
        self.obs = obs
        return False


def run_greedy(policy: Any, env: Any, runs: int, cap: int, seed: int) -> list[int]:
    """Balanced steps of each of ``runs`` greedy episodes from ``env.reset(seed=seed + k)``: the steps that
    did not terminate, up to ``cap`` (a truncated step counts; as ``simulate.balanced_steps``)."""
    out = []
    for k in range(runs):
        obs, _ = env.reset(seed=seed + k)
        policy.reset()
        steps = 0
        while steps < cap:
            obs, _, terminated, truncated, _ = env.step(policy.act(obs))
            if terminated:
                break
            steps += 1
            if truncated:
                break
        out.append(steps)
    return out


def planner_settings(cfg: LearnConfig, obs_names: list[str], n_actions: int | None) -> Any:
    """The planner's settings (None: its defaults), checked against the plant's observations and actions
    before the plant makes a step (lqr: the regulated columns and the action values)."""
    from mpen.planners import resolve

    planner, fixed = resolve(cfg.method)
    settings = planner.settings(**{**fixed, **cfg.plan})
    if planner.name == "lqr":
        from mpen.stages.lqr import check

        labels = list(range(n_actions or 0))
        check(SimpleNamespace(discrete=n_actions is not None, action_labels=labels), settings, obs_names)
    return settings if cfg.plan else None


def learn(
    env: Any,
    cfg: LearnConfig | None = None,
    eval_env: Any = None,
    progress: Callable[[dict], None] | None = None,
    say: Callable[[str], None] | None = None,
    epoch: Callable[[int], None] | None = None,
) -> LearnResult:
    """The closed loop of this module's docstring on ``env``; ``progress(row)`` after every block, ``say``
    before every fit of the network, ``epoch(n)`` after each of its epochs (n from 0)."""
    from mpen.data.io import Columns, read_dataset
    from mpen.models.training import TrainConfig
    from mpen.pipeline import fit, plan

    cfg = cfg or LearnConfig()
    if cfg.eval_runs and eval_env is None:
        raise ValueError("eval_runs > 0 needs eval_env, a second instance of the plant")
    obs_names, action_names, n_actions = plant_spaces(env)
    rng = np.random.default_rng(cfg.seed)
    env.action_space.seed(int(rng.integers(2**31 - 1)))
    log = PlantLog(obs_names, action_names, n_actions is not None)
    plant = Plant(env, log, cfg.seed)
    columns = Columns(
        obs=tuple(obs_names),
        action=tuple(action_names),
        reward="reward",
        episode="episode",
        time="t",
        terminal="terminal",
        action_type="discrete" if n_actions is not None else "continuous",
    )
    training = TrainConfig(max_epochs=cfg.max_epochs)

    def dataset():
        return read_dataset(log.frame(), columns, name="the plant's log")

    def fit_model(data):
        if say:
            say(f"fitting the network on {len(log.rows):,} transitions")
        each = None if epoch is None else lambda n, best, active: epoch(n)
        return fit(data, dict(cfg.network), training, seed=cfg.seed, warn=say, progress=each)

    settings = planner_settings(cfg, obs_names, n_actions)
    for _ in range(cfg.random):
        plant.step(env.action_space.sample())
    data = dataset()  # the log read once per block, for the refit and the plan alike
    model = fit_model(data)
    history: list[dict] = []
    refits = set(cfg.retrain_points())
    online = 0
    while True:
        policy = plan(model, data, cfg.method, settings, seed=cfg.seed)
        row = {"transitions": len(log.rows), "online": online, "episodes": log.episode}
        if cfg.eval_runs:
            steps = run_greedy(policy, eval_env, cfg.eval_runs, cfg.eval_cap, (cfg.seed + 1_000_003) % 2**31)
            row |= {
                "eval_median": float(np.median(steps)),
                "eval_min": min(steps),
                "eval_solved": min(steps) >= cfg.eval_cap,
            }
        if online >= cfg.budget:
            history.append(row)
            if progress:
                progress(row)
            break
        block = min(cfg.replan_every, cfg.budget - online)
        lengths = _act(plant, policy, block, cfg.epsilon, rng, model.config.past)
        online += block
        row |= {
            "block_failures": int(sum(r[-1] for r in log.rows[len(log.rows) - block :])),
            "block_episodes_ended": len(lengths),
            "block_longest": max([*lengths, log.t]),  # an ended episode, or the one still running
        }
        history.append(row)
        if progress:
            progress(row)
        data = dataset()
        if any(online - block < r <= online for r in refits):
            model = fit_model(data)
    return LearnResult(policy, model, log.frame(), history)


def _act(
    plant: Plant, policy: Any, steps: int, epsilon: float, rng: np.random.Generator, past: int
) -> list[int]:
    """``steps`` epsilon-greedy steps of ``policy`` on the plant (the policy first reads the running
    episode's last rows); the lengths of the episodes that ended (failed or truncated)."""
    policy.reset()
    last = None
    for obs, action in plant.log.tail(past + 2):
        policy.act(obs, last)
        last = action
    if plant.fresh:
        policy.reset()
        last = None
    ended = []
    for _ in range(steps):
        greedy = policy.act(plant.obs, last)
        action = plant.env.action_space.sample() if rng.random() < epsilon else greedy
        length = plant.log.t + 1
        if plant.step(action):
            ended.append(length)
            policy.reset()
            last = None
        else:
            last = action
    return ended


OWN_FILES = ("learn.json", "log.csv", "history.csv", "history.png", "model", "policy")


def write_result(out: Path, result: LearnResult, info: Mapping[str, Any]) -> None:
    """Write ``out`` (absent or empty) at once: policy/ and model/ (the last ones), log.csv (every
    transition), history.csv and history.png (one row per block) and learn.json (``info``: the settings and
    where they ran)."""
    from mpen.deploy.files import write_dir_atomically
    from mpen.deploy.policy import save_policy
    from mpen.models.checkpoint import save_model
    from mpen.pipeline import training_files

    def write(tmp: Path) -> None:
        save_policy(tmp / "policy", result.policy)
        save_model(tmp / "model", result.model, training_files(result.model))
        result.log.to_csv(tmp / "log.csv", index=False)
        pd.DataFrame(result.history).to_csv(tmp / "history.csv", index=False)
        (tmp / "history.png").write_bytes(history_png(result.history))
        doc = {"format": "mpen-learn", **info, "history": result.history}
        (tmp / "learn.json").write_text(json.dumps(doc, indent=1, default=_plain))

    write_dir_atomically(Path(out), write)


def _plain(v: Any) -> Any:
    return v.item() if isinstance(v, np.generic) else str(v)


def history_png(history: list[dict]) -> bytes:
    """Per block against transitions in all: the longest episode while acting and, where measured, the
    greedy test runs' median."""
    import io

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    x = [r["transitions"] for r in history]
    fig, ax = plt.subplots(figsize=(6.4, 3.8))
    acting = [(t, r["block_longest"]) for t, r in zip(x, history, strict=True) if "block_longest" in r]
    if acting:
        ax.plot(*zip(*acting, strict=True), marker=".", label="longest episode while acting on the plan")
    tested = [(t, r["eval_median"]) for t, r in zip(x, history, strict=True) if "eval_median" in r]
    if tested:
        ax.plot(*zip(*tested, strict=True), marker=".", label="greedy test runs, median")
    ax.set(xlabel="plant transitions in all", ylabel="steps", yscale="log")
    ax.grid(alpha=0.3)
    if acting or tested:
        ax.legend(fontsize=8)
    else:  # no block has acted yet (budget 0) and none was tested
        ax.text(0.5, 0.5, "no plan has acted yet", transform=ax.transAxes, ha="center")
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    return buf.getvalue()
