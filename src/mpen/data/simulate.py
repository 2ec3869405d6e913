"""Cart-pole datasets as files (end-to-end test, docs, `mpen simulate`), and running a policy on the plant.

Episodes are simulated with the float64 NumPy twin of the project's plant (:class:`mpen.envs.plant.
NumpyPlant`), in the row convention of :mod:`mpen.data.transitions`: row t holds the observation made at t,
the action applied at t, the reward of that transition (-1 on failure, else 0) and ``terminal`` (the
transition failed). An episode that reaches ``max_steps`` rows without failing is truncated.

Two behaviours: uniformly random actions, and an epsilon-greedy hand-made controller: "linear" sees the
full state, ``sign(1.0 x + 1.5 x_dot + 18 theta + 3 theta_dot)`` -> push right, else push left; "pd" sees
the observed angle only, ``sign(18 theta_t + 3 (theta_t - theta_{t-1}) / tau)`` (no cart position term: the
cart drifts, so it balances for a while and then fails, a mediocre plant controller).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from mpen.data.io import write_table
from mpen.envs import cartpole
from mpen.envs import distractors as dist
from mpen.envs.cartpole import N_ACTIONS, PARTIAL_INDICES, STATE_NAMES
from mpen.envs.plant import CartPolePlant, NumpyPlant

CONTROLLER_GAINS = np.array([1.0, 1.5, 18.0, 3.0])
PD_GAINS = (18.0, 3.0)  # the "pd" controller: angle and the angle's difference quotient
CONTROLLERS = ("linear", "pd")
LEFT, NONE, RIGHT = 0, 1, 2

#: extra(states (N, 4), rng) -> {column name: values (N,)}: observables added to the file (e.g. distractors).
ExtraColumns = Callable[[np.ndarray, np.random.Generator], Mapping[str, np.ndarray]]


def distractor_columns(d: int, seed: int = 0) -> ExtraColumns:
    """``extra`` for :func:`simulate_cartpole`: ``d`` distractor observables (:mod:`mpen.envs.distractors`,
    columns ``d_cp0_x, ..., d_osc0, d_ar0, d_ou0, ...``) from one continuous run over all rows in file order
    (they keep running across episodes), drawn from their own generator (``seed``): the cart-pole columns of
    the file are the same with and without them."""
    params = dist.make_params(d)

    def extra(states: np.ndarray, rng: np.random.Generator) -> dict[str, np.ndarray]:
        values = dist.simulate_numpy(len(states), params, seed=seed)
        return dict(zip(dist.column_names(params), values.T, strict=True))

    return extra


def controller_action(state: np.ndarray, target: float = 0.0) -> int:
    """The hand-made linear controller: push right when the gains' projection of the state is positive;
    ``target``: the cart position it steers to (0: the centre)."""
    error = np.asarray(state, np.float64) - np.array([target, 0.0, 0.0, 0.0])
    return RIGHT if float(CONTROLLER_GAINS @ error) > 0 else LEFT


def pd_action(angle: float, prev_angle: float) -> int:
    """The "pd" controller on the observed angle: push right when 18 angle + 3 (angle - previous angle) /
    tau is positive, else left."""
    u = PD_GAINS[0] * angle + PD_GAINS[1] * (angle - prev_angle) / cartpole.DEFAULT_PARAMS.tau
    return RIGHT if u > 0 else LEFT


def simulate_episode(
    rng: np.random.Generator,
    epsilon: float | None,
    max_steps: int,
    target: float = 0.0,
    controller: str = "linear",
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One episode: states (T, 4) before each action, actions (T,), terminal (T,). epsilon None: random;
    else epsilon-greedy of ``controller`` ("linear" steering to the cart position ``target``, or "pd", whose
    first step sees no change of angle)."""
    plant = NumpyPlant(CartPolePlant("full"))
    plant.reset_cart(rng)
    states, actions, terms = [], [], []
    prev_angle = float(plant.cart[2])
    for _ in range(max_steps):
        state = plant.cart
        if epsilon is None or rng.random() < epsilon:
            action = int(rng.integers(N_ACTIONS))
        elif controller == "pd":
            action = pd_action(float(state[2]), prev_angle)
        else:
            action = controller_action(state, target)
        prev_angle = float(state[2])
        _, term = plant.step(action)
        states.append(state)
        actions.append(action)
        terms.append(term)
        if term:
            break
    return np.array(states), np.array(actions, np.int64), np.array(terms, bool)


# size: the library's keyword arguments, one per option of mpen simulate
def simulate_cartpole(
    random_episodes: int,
    behaviour_episodes: int = 0,
    epsilon: float = 0.1,
    max_steps: int = 500,
    seed: int = 0,
    view: str = "partial",
    extra: ExtraColumns | None = None,
    target_spread: float = 0.0,
    progress: Callable[[int], None] | None = None,
    controller: str = "linear",
) -> pd.DataFrame:
    """A cart-pole log: ``random_episodes`` of random actions, then ``behaviour_episodes`` of the
    epsilon-greedy ``controller`` ("linear" or "pd", the module's docstring; ``target_spread`` > 0, linear
    only: each steering to its own cart position, uniform in [-target_spread, target_spread], so that the
    log also holds a balanced pole near the track's ends).
    Columns: episode, t, the observed state variables (x, x_dot, theta for ``view="partial"``; also
    theta_dot for ``"full"``), any ``extra`` columns, action (0 left, 1 none, 2 right), reward,
    terminal, behaviour ("random" or "controller"). Same seed, same file. ``progress(episodes done)`` is
    called after every episode.
    """
    if random_episodes < 0 or behaviour_episodes < 0 or random_episodes + behaviour_episodes < 1:
        raise ValueError("ask for at least one episode (random and behaviour counts must be >= 0)")
    if not 0.0 <= epsilon <= 1.0:
        raise ValueError(f"epsilon must be in [0, 1], got {epsilon}")
    if max_steps < 1:
        raise ValueError(f"max_steps must be >= 1, got {max_steps}")
    if view not in ("partial", "full"):
        raise ValueError(f"view must be 'partial' or 'full', got {view!r}")
    if controller not in CONTROLLERS:
        raise ValueError(f"controller must be one of {', '.join(CONTROLLERS)}, got {controller!r}")
    if not 0.0 <= target_spread < math.inf:
        raise ValueError(f"target_spread must be a finite value >= 0, got {target_spread}")
    rng = np.random.default_rng(seed)
    parts = []
    for i in range(random_episodes + behaviour_episodes):
        eps = None if i < random_episodes else epsilon
        # the target is drawn only when asked for, so that logs without one stay what they were
        steered = eps is not None and target_spread > 0
        target = float(rng.uniform(-target_spread, target_spread)) if steered else 0.0
        states, actions, terms = simulate_episode(rng, eps, max_steps, target, controller)
        parts.append((i, states, actions, terms, "random" if eps is None else "controller"))
        if progress is not None:
            progress(i + 1)
    states = np.concatenate([p[1] for p in parts])
    idx = list(PARTIAL_INDICES) if view == "partial" else list(range(4))
    cols: dict[str, Any] = {
        "episode": np.concatenate([np.full(len(p[2]), p[0]) for p in parts]),
        "t": np.concatenate([np.arange(len(p[2])) for p in parts]),
    }
    cols.update({STATE_NAMES[j]: states[:, j] for j in idx})
    if extra is not None:
        for name, values in extra(states, rng).items():
            if name in cols or name in ("action", "reward", "terminal", "behaviour"):
                raise ValueError(f"extra column {name!r} clashes with a standard column")
            values = np.asarray(values)
            if values.shape != (len(states),):
                raise ValueError(f"extra column {name!r} has shape {values.shape}, expected ({len(states)},)")
            cols[name] = values
    terminal = np.concatenate([p[3] for p in parts])
    cols["action"] = np.concatenate([p[2] for p in parts])
    cols["reward"] = np.where(terminal, -1.0, 0.0)
    cols["terminal"] = terminal
    cols["behaviour"] = np.concatenate([np.full(len(p[2]), p[4]) for p in parts])
    return pd.DataFrame(cols)


def write_dataset(
    path: str | Path,
    df: pd.DataFrame,
    extra_columns: Mapping[str, Any] | None = None,
    overwrite: bool = True,
) -> None:
    """Write a dataset by extension (CSV, Parquet, NPZ), atomically; ``extra_columns`` are appended;
    without ``overwrite`` an existing file is never replaced."""
    if extra_columns:
        df = df.copy()
        for name, values in extra_columns.items():
            if name in df.columns:
                raise ValueError(f"extra column {name!r} already exists")
            df[name] = np.asarray(values)
    write_table(path, df, overwrite=overwrite)


def balanced_steps(
    policy: Any,
    runs: int,
    cap: int,
    seed: int = 0,
    view: str = "partial",
    obs_columns: list[int] | None = None,
    distractors: int = 0,
) -> np.ndarray:
    """Run ``policy`` (``reset()``, ``act(observation) -> action``) from fresh starts; balanced steps per run.

    A run counts its transitions that did not fail, up to ``cap``. The policy sees the ``view`` of the state
    (or the state entries ``obs_columns``), followed by ``distractors`` distractor observables (restarted
    with every run, from their own generator).
    """
    plant = NumpyPlant(CartPolePlant(view, distractors), obs_columns)
    plant.seed_distractors(seed)
    rng = np.random.default_rng(seed)
    out = np.zeros(runs, np.int64)
    for r in range(runs):
        plant.reset_cart(rng)
        policy.reset()
        steps = 0
        plant.reset_distractors()
        while steps < cap:
            action = int(policy.act(plant.observe()))
            _, term = plant.step(action)
            if term:
                break
            steps += 1
        out[r] = steps
    return out


class RandomPolicy:
    """Uniformly random actions (the reference the planned policy must beat)."""

    def __init__(self, seed: int = 0):
        self.rng = np.random.default_rng(seed)

    def reset(self) -> None:
        pass

    def act(self, observation: Any, last_action: Any = None) -> int:
        return int(self.rng.integers(N_ACTIONS))


class ControllerPolicy:
    """The linear controller, for reference runs (it needs the full state: use ``view="full"``)."""

    def reset(self) -> None:
        pass

    def act(self, observation: Any, last_action: Any = None) -> int:
        return controller_action(np.asarray(observation))


def run_lengths(
    policy: Any, runs: int, cap: int, seed: int = 0, view: str = "partial", chunk: int = 1000
) -> np.ndarray:
    """Balanced steps per run of a deployable policy (:class:`mpen.deploy.policy.Policy`: ``net`` and
    ``choose``) from fresh starts, all runs stepped side by side: the batched twin of
    :func:`balanced_steps` without distractors (same start states for the same seed, the same recall and
    controller, vectorized over runs; ``chunk`` runs at a time). The policy's action labels must be the
    plant's actions 0, 1, 2 (as in the files of :func:`simulate_cartpole`)."""
    if runs < 1 or cap < 0:
        raise ValueError("runs must be at least 1 and cap at least 0")
    params = NumpyPlant(CartPolePlant(view)).params
    idx = list(PARTIAL_INDICES) if view == "partial" else list(range(4))
    rng = np.random.default_rng(seed)
    starts = rng.uniform(-params.reset_bound, params.reset_bound, size=(runs, 4))
    net = policy.net
    plant_action = np.asarray([int(v) for v in policy.action_labels])  # labels are the plant's actions
    out = np.zeros(runs, np.int64)
    for lo in range(0, runs, chunk):
        s = starts[lo : lo + chunk].copy()
        n = len(s)
        p = net.past + 1
        obs = np.zeros((n, p, net.obs_dim))
        prev = np.zeros((n, p, net.action_dim))
        valid = np.zeros((n, p))
        last = np.zeros((n, net.action_dim))
        alive = np.ones(n, bool)
        steps = np.zeros(n, np.int64)
        for t in range(cap + 1):
            if t == cap or not alive.any():
                break
            obs = np.concatenate([obs[:, 1:], net.normalize(s[:, idx])[:, None]], axis=1)
            prev = np.concatenate([prev[:, 1:], last[:, None]], axis=1)
            valid = np.concatenate([valid[:, 1:], np.ones((n, 1))], axis=1)
            action = policy.choose(obs, prev, valid, s[:, idx])
            last = np.eye(net.action_dim)[action]
            force = (plant_action[action] - 1) * params.force_mag
            nxt = np.stack(cartpole._euler_step(*s.T, force, params, np), axis=1)
            failed = cartpole._failed(nxt[:, 0], nxt[:, 2], params)
            steps += alive & ~failed
            alive &= ~failed
            s = nxt
        out[lo : lo + n] = steps
    return out


def discounted_return(steps: np.ndarray, gamma: float, cap: int) -> np.ndarray:
    """The discounted return of each run of :func:`run_lengths` for the reward -1 on failure: a run that
    failed after ``steps`` balanced steps (failing at transition T = steps + 1) returns -gamma^steps; a run
    that reached ``cap`` returns 0 (the rest, at most gamma^cap in magnitude, is left out)."""
    steps = np.asarray(steps, np.int64)
    return np.where(steps < cap, -(float(gamma) ** steps), 0.0)
